"""The controller side of the 1 kHz loop: wait for feedback, run the step, send the command.

The loop never reads a clock to decide anything: each tick is triggered by a feedback frame
from the drive (or the HIL), which owns the clock. HIL truth frames are routed to the
recorder only; the controller never sees them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from drive.client import DriveClient
from drive.errors import BusError, ConfigError, DriveStateError
from drive.profiles import for_profile
from drive.protocol import database, truth_ids
from drive.record import BusRecorder, SignalRecorder
from drive.scenario import Scenario
from firmware_py.config import ControllerConfig
from firmware_py.step import Command, Controller, Setpoint


@dataclass
class LoopStats:
    ticks: int = 0
    lost_ticks: int = 0  # gaps in the drive's tick counter
    first_collision_tick: int = -1
    peak_contact_force: float = 0.0  # N, from the HIL truth frames
    true_load_angle: float = float("nan")  # rad, last HIL truth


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
        top = self.client.profile.current_range()
        if cfg.limits.current > top:
            raise ConfigError(f"limits.current {cfg.limits.current} A is beyond the "
                              f"{cfg.drive.profile} command frame's range {top:g} A")
        self.controller = Controller(cfg)
        self.x = self.controller.initial_state()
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

    def on_frame(self, msg: can.Message) -> bool:
        """Route one received frame; True when a tick's feedback is complete."""
        fid = msg.arbitration_id
        if fid in self.client.tx_ids:  # our own echo
            return False
        self._log(msg)
        if self.client.accepts(fid):
            return self.client.feed(msg)
        truth = self._truth.get(fid)
        if truth is not None:
            sig = truth.decode(msg.data, decode_choices=False)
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
            msg = self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            if msg is None:
                return False
            if self.on_frame(msg):
                break
        self._tick()
        return True

    def _tick(self) -> None:
        fb = self.client.fb
        if self.k < 0:
            self.k = fb.tick
        else:
            step = (fb.tick - self.k) & 0xFF
            self.stats.lost_ticks += max(0, step - 1)
            self.k += step if step else 256
        self.scenario.setpoint(self.t, self.sp)
        self._check_drive_state()
        self.controller.step(self.x, fb, self.sp, self.cmd)
        if self.scheduler is not None:
            self.scheduler.wait()
        self._log_all(self.client.send_setpoint(self.cmd.iq_ref))
        if self.k % self.cfg.loop.telemetry_every == 0:
            self._log_all(self.client.send_telemetry(self.cmd))
        if self.cmd.collision and self.stats.first_collision_tick < 0:
            self.stats.first_collision_tick = self.k
        self.stats.ticks += 1
        if self.signals is not None:
            self.signals.tick(self.k, self.t, fb, self.sp, self.cmd)

    def _check_drive_state(self) -> None:
        """After two reports of its state since hello, the drive must be enabled."""
        st = self.client.profile.status
        if st.heartbeats - self._hb_at_hello < 2 or st.state == "enabled":
            return
        errors = f" with errors {st.error_text or st.errors}" if st.errors else ""
        raise DriveStateError(f"{self.client.profile.name} drive node "
                              f"{self.client.profile.node_id} is {st.state}{errors}: expected "
                              "enabled (closed-loop torque control)")

    def drain(self) -> None:
        """Take the frames still queued (the last tick's truth) without stepping."""
        while (msg := self.bus.recv(timeout=0.0)) is not None:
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
