"""The controller side of the 1 kHz loop: wait for feedback, run the step, send the command.

The loop never reads a clock to decide anything: each tick is triggered by a feedback frame
from the drive (or the HIL), which owns the clock. HIL truth frames are routed to the
recorder only; the controller never sees them. No frame raises out of the receive path: what
cannot be decoded is counted. A fault (refused frames, implausible feedback, a drive that is
not enabled or reports a fault, lost feedback, a non-finite command) sends ``disable`` at once,
is recorded with its reason, and ends the stepping: the run is then a faulted run.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools

from drive import interrupt
from drive.client import DriveClient
from drive.errors import BusError, ConfigError, ProtocolError
from drive.guard import FeedbackGuard, GuardState
from drive.profiles import for_profile
from drive.protocol import codec, database, truth_ids
from drive.record import BusRecorder, SignalRecorder
from drive.scenario import Scenario
from firmware_py.config import ControllerConfig
from firmware_py.step import FAULT, Command, Feedback, Setpoint, make_controller


@dataclass
class LoopStats:
    ticks: int = 0
    lost_ticks: int = 0  # gaps in the drive's tick counter
    first_collision_tick: int = -1
    peak_contact_force: float = 0.0  # N, from the HIL truth frames
    true_load_angle: float = float("nan")  # rad, last HIL truth
    undecodable: int = 0  # datagrams or frames no decoder could take (foreign, short, garbage)
    foreign: int = 0  # frames on IDs that are neither the drive's nor the HIL's
    missing_ticks: int = 0  # consecutive drive ticks without complete feedback (in-process)
    fault_tick: int = -1


@dataclass(frozen=True)
class FaultRecord:
    tick: int
    t: float
    reason: str


class ControlLoop:
    """One axis: DriveClient (over the configured drive profile) + Controller step + recording.

    ``scheduler`` paces the set points on the host's clock (profiles whose drive answers each
    command instead of sending feedback on its own clock); lockstep runs pass None."""

    def __init__(self, bus: can.BusABC, cfg: ControllerConfig, scenario: Scenario,
                 out_dir: Path | None = None, scheduler: Any = None) -> None:
        cfg = for_profile(cfg)
        self.bus = bus
        self.cfg = cfg
        self.scenario = scenario
        self.client = DriveClient(bus, cfg)
        self.scheduler = scheduler
        self._hb_at_hello = 0
        self._iq_sent = 0.0
        self._t_fb = 0.0  # host clock: when the last feedback came
        top = self.client.profile.current_range()
        if cfg.limits.current > top:
            raise ConfigError(f"limits.current {cfg.limits.current} A is beyond the "
                              f"{cfg.drive.profile} command frame's range {top:g} A")
        self.controller = make_controller(cfg)
        self.guard = FeedbackGuard(cfg, self.client.profile.use_aux)
        self.guard_state = GuardState()
        self.faults: list[FaultRecord] = []
        self.stopped = ""  # "SIGINT" or "SIGTERM" when the run was stopped from outside
        self.loss_ticks = max(2, round(cfg.loop.feedback_timeout_ms * cfg.loop.rate_hz / 1e3))
        self.x = self.controller.initial_state()
        # one step on throwaway state before any clock runs: first-call costs (tables, caches)
        # are paid here, not in the drive's first watchdog period
        self.controller.step(self.controller.initial_state(), Feedback(), Setpoint(), Command())
        self.cmd = Command()
        self.sp = Setpoint()
        self.stats = LoopStats()
        self.k = -1  # unwrapped tick
        self.dt = cfg.dt
        self._truth = {fid: database().get_message_by_name(name)
                       for name, fid in truth_ids(cfg.loop.node_id).items()}
        self.signals = SignalRecorder(out_dir / "signals.csv") if out_dir else None
        self.buslog = BusRecorder(out_dir / "bus.log") if out_dir else None

    @property
    def t(self) -> float:
        return max(self.k, 0) * self.dt

    def _log(self, msg: can.Message) -> None:
        if self.buslog is not None:
            self.buslog(msg, self.t)

    def _log_all(self, frames: list[can.Message]) -> None:
        for msg in frames:
            self._log(msg)

    def hello(self) -> None:
        """Configure the drive and ask it to enable (with the configured watchdog)."""
        self._hb_at_hello = self.client.profile.status.heartbeats
        self._log_all(self.client.send_control("start"))
        self._log_all(self.client.send_control("enable"))

    def goodbye(self) -> None:
        """Take torque off."""
        self._log_all(self.client.send_control("disable"))

    def handshake(self, timeout: float, resend: float = 0.05) -> None:
        """Say hello until the first feedback arrives (the HIL may start later)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.hello()
            if self.service(resend):
                return
        raise BusError(f"no complete feedback from drive node {self.cfg.loop.node_id} within "
                       f"{timeout} s ({self.client.waiting_for()})")

    @property
    def faulted(self) -> bool:
        return bool(self.faults)

    def fault(self, reason: str, late_ticks: int = 0) -> None:
        """Record a fault and take torque off at once (only the first one stops the drive);
        ``late_ticks`` are the drive ticks since the last complete feedback."""
        k = self.k + late_ticks
        self.faults.append(FaultRecord(k, max(k, 0) * self.dt, reason))
        if len(self.faults) == 1:
            self.stats.fault_tick = k
            self.cmd.iq_ref = 0.0
            with contextlib.suppress(can.CanError):
                self.goodbye()

    def on_frame(self, msg: can.Message) -> bool:
        """Route one received frame; True when a tick's feedback is complete. Never raises on
        a frame's content."""
        fid = msg.arbitration_id
        if fid in self.client.tx_ids:  # our own echo
            return False
        self._log(msg)
        prof = self.client.profile
        if self.client.accepts(fid):
            try:
                done = self.client.feed(msg)
            except ProtocolError as exc:  # the profile's own verdict (rates, state)
                if not self.faulted:
                    self.fault(str(exc), 1 + self.stats.missing_ticks)  # at the tick arriving
                return False
            except (ValueError, KeyError, IndexError, cantools.database.DecodeError):
                self.stats.undecodable += 1
                return False
            if prof.fault_reason and not self.faulted:
                self.fault(prof.fault_reason, 1 + self.stats.missing_ticks)
            return done
        truth = self._truth.get(fid)
        if truth is None:
            self.stats.foreign += 1  # neither our drive's nor the HIL's: counted, not used
        elif len(msg.data) == truth.length:
            sig = codec(truth).decode(bytes(msg.data))
            if truth.name == "HilTruth":
                self.stats.peak_contact_force = max(self.stats.peak_contact_force,
                                                    float(sig["ContactForce"]))
            else:
                self.stats.true_load_angle = float(sig["LoadAngle"])
            if self.signals is not None:
                self.signals.truth(int(sig["Tick"]), _truth_columns(truth.name, sig))
        return False

    def service(self, timeout: float) -> bool:
        """Receive until a tick's feedback is complete, then step and reply; False on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            left = max(0.0, deadline - time.monotonic())
            try:
                msg = self.bus.recv(timeout=left)
            except can.CanOperationError:  # e.g. a foreign datagram on the multicast port
                self.stats.undecodable += 1
                continue
            if msg is None:
                return False
            if self.on_frame(msg):
                break
        with interrupt.atomic():
            self._tick()
        return True

    def missed(self) -> None:
        """A drive tick passed without complete feedback (in-process runner)."""
        self.stats.missing_ticks += 1
        if self.stats.missing_ticks >= self.loss_ticks and not self.faulted:
            self.fault(self.lost_reason(self.stats.missing_ticks / self.cfg.loop.rate_hz),
                       self.stats.missing_ticks)

    def lost_reason(self, seconds: float) -> str:
        return (f"feedback lost: {self.client.profile.name} node "
                f"{self.client.profile.node_id} sent no complete feedback for "
                f"{1e3 * seconds:.0f} ms ({self.client.waiting_for()})")

    def _tick(self) -> None:
        fb = self.client.fb
        gap = 1
        if self.k < 0:
            self.k = fb.tick
            if self.scheduler is not None:
                self._t_fb = self.scheduler.now()
        else:
            step = (fb.tick - self.k) & 0xFF
            if self.scheduler is not None:  # the host's clock: ticks from the time between
                now = self.scheduler.now()  # replies (the drive integrates on its own clock)
                step = max(1, round((now - self._t_fb) / self.dt))
                self._t_fb = now
            self.stats.lost_ticks += max(0, step - 1)
            gap = step if step else 256
            self.k += gap
        self.stats.missing_ticks = 0
        self.scenario.setpoint(self.t, self.sp)
        if not self.faulted:
            enabled = self.client.profile.status.state != "disabled"
            why = (self._check_drive_state()
                   or self.guard.check(self.guard_state, fb, self._iq_sent, enabled, gap,
                                       self.scheduler is None))
            if fb.drive_fault and not why:
                st = self.client.profile.status
                why = f"the drive reports a fault ({st.error_text or st.errors or 'fault bit'})"
            if why:
                self.fault(why)
        if not self.faulted:
            self.controller.step(self.x, fb, self.sp, self.cmd)
            if not math.isfinite(self.cmd.iq_ref):
                self.fault("the step's current command is not finite: safe stop")
        if not self.faulted:
            if self.scheduler is not None:
                self.scheduler.wait()
            self._log_all(self.client.send_setpoint(self.cmd.iq_ref))
            self._iq_sent = self.cmd.iq_ref
            if self.k % self.cfg.loop.telemetry_every == 0:
                self._log_all(self.client.send_telemetry(self.cmd))
        else:
            self.cmd.iq_ref = 0.0
            self.cmd.mode = FAULT
        if self.cmd.collision and self.stats.first_collision_tick < 0:
            self.stats.first_collision_tick = self.k
        self.stats.ticks += 1
        if self.signals is not None:
            self.signals.tick(self.k, self.t, fb, self.sp, self.cmd)

    def _check_drive_state(self) -> str:
        """After two reports of its state since hello, the drive must be enabled."""
        st = self.client.profile.status
        if st.heartbeats - self._hb_at_hello < 2 or st.state == "enabled":
            return ""
        errors = f" with errors {st.error_text or st.errors}" if st.errors else ""
        return (f"{self.client.profile.name} drive node {self.client.profile.node_id} is "
                f"{st.state}{errors}: expected enabled (closed-loop torque control)")

    def drain(self) -> None:
        """Take the frames still queued (the last tick's truth) without stepping."""
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanOperationError:
                self.stats.undecodable += 1
                continue
            if msg is None:
                return
            self.on_frame(msg)

    def close(self) -> None:
        """Flush and close every record (safe to call twice)."""
        if self.signals is not None:
            self.signals.close()
            self.signals = None
        if self.buslog is not None:
            self.buslog.close()
            self.buslog = None


def _truth_columns(name: str, sig: dict) -> dict[str, float]:
    if name == "HilTruth":
        return {"true_tau_d": float(sig["ExternalTorque"]),
                "true_tau_d_peak": float(sig["ExternalTorquePeak"]),
                "true_contact_force": float(sig["ContactForce"]),
                "true_contact": float(sig["ContactActive"])}
    return {"true_load_angle": float(sig["LoadAngle"]),
            "true_motor_torque": float(sig["MotorTorque"])}
