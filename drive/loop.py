"""The controller side of the 1 kHz loop: wait for feedback, run the step, send the command.

The loop never reads a clock to decide anything: each tick is triggered by a feedback frame
from the drive (or the HIL), which owns the clock. HIL truth frames are routed to the
recorder only; the controller never sees them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import can

from drive.client import DriveClient
from drive.errors import BusError, ConfigError
from drive.protocol import NodeProtocol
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
    """One axis: DriveClient + Controller step + recording."""

    def __init__(self, bus: can.BusABC, cfg: ControllerConfig, scenario: Scenario,
                 out_dir: Path | None = None) -> None:
        self.bus = bus
        self.cfg = cfg
        self.scenario = scenario
        ctl = cfg.controller
        self.client = DriveClient(bus, cfg.loop.node_id, cfg.loop.use_load_encoder,
                                  ctl.kind != "impedance" and ctl.torque_source == "sensor")
        lo, hi = self.client.proto.signal_range("Setpoint", "IqRef")
        if not (lo <= -cfg.limits.current and cfg.limits.current <= hi):
            raise ConfigError(f"limits.current {cfg.limits.current} A is beyond the "
                              f"Setpoint frame's range {hi} A")
        self.controller = Controller(cfg)
        self.x = self.controller.initial_state()
        self.cmd = Command()
        self.sp = Setpoint()
        self.stats = LoopStats()
        self.k = -1  # unwrapped tick
        self.dt = cfg.dt
        proto = NodeProtocol(cfg.loop.node_id)
        self._truth = {proto.ids["HilTruth"]: proto.message("HilTruth"),
                       proto.ids["HilTruthState"]: proto.message("HilTruthState")}
        self.signals = SignalRecorder(out_dir / "signals.csv") if out_dir else None
        self.buslog = BusRecorder(out_dir / "bus.log") if out_dir else None

    @property
    def t(self) -> float:
        return max(self.k, 0) * self.dt

    def _log(self, msg: can.Message) -> None:
        if self.buslog is not None:
            self.buslog(msg, self.t)

    def hello(self) -> None:
        """Ask the drive to enable, with the configured watchdog."""
        self._log(self.client.send_control("enable", self.cfg.loop.watchdog_ms))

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
        self.controller.step(self.x, fb, self.sp, self.cmd)
        self._log(self.client.send_setpoint(self.cmd.iq_ref, fb.tick))
        if self.k % self.cfg.loop.telemetry_every == 0:
            self._log(self.client.send_telemetry(self.cmd, fb.tick))
        if self.cmd.collision and self.stats.first_collision_tick < 0:
            self.stats.first_collision_tick = self.k
        self.stats.ticks += 1
        if self.signals is not None:
            self.signals.tick(self.k, self.t, fb, self.sp, self.cmd)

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
