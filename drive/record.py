"""Recording: one CSV row per tick, written as it goes, and the raw bus in a python-can log.

Rows are flushed every ``flush_every`` ticks and on close, so an abort or Ctrl-C loses at most
the rows not yet flushed by the OS, never the file."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import IO, Any

import can

from firmware_py.step import Command, Feedback, Setpoint

FEEDBACK_COLS = ("motor_angle", "motor_speed", "iq", "load_angle", "phase_current", "drive_fault")
COMMAND_COLS = ("iq_ref", "mode", "tau_d_hat", "tau_m", "theta_l", "omega_l", "ref_pos",
                "ref_vel", "ref_acc", "tau_ff_fric", "tau_ff_grav", "position_error",
                "collision", "speed_limited", "saturated", "reaction", "fault")
TRUTH_COLS = ("true_load_angle", "true_motor_torque", "true_tau_d", "true_tau_d_peak",
              "true_contact_force", "true_contact")
COLUMNS = ("tick", "t", "sp_position", *FEEDBACK_COLS,
           *(f"cmd_{c}" for c in COMMAND_COLS), *TRUTH_COLS)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


class SignalRecorder:
    """signals.csv; the truth of a tick is filled in when its frames arrive."""

    def __init__(self, path: Path, flush_every: int = 200) -> None:
        self._f: IO[str] = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        self._w = csv.writer(self._f)
        self._w.writerow(COLUMNS)
        self._pending: list[Any] | None = None
        self._pending_tick = -1
        self._flush_every = flush_every
        self.rows = 0

    def tick(self, tick: int, t: float, fb: Feedback, sp: Setpoint, cmd: Command) -> None:
        """Stage the row of ``tick`` (written once the next tick starts, or on close)."""
        self._write_pending()
        row: list[Any] = [tick, t, sp.position]
        row.extend(getattr(fb, c) for c in FEEDBACK_COLS)
        row.extend(getattr(cmd, c) for c in COMMAND_COLS)
        row.extend([math.nan] * len(TRUTH_COLS))
        self._pending = row
        self._pending_tick = tick & 0xFF

    def truth(self, tick8: int, values: dict[str, float]) -> None:
        """Attach HIL truth (decoded HilTruth / HilTruthState signals) to the staged row."""
        if self._pending is None or tick8 != self._pending_tick:
            return
        base = len(COLUMNS) - len(TRUTH_COLS)
        for i, name in enumerate(TRUTH_COLS):
            if name in values:
                self._pending[base + i] = values[name]

    def _write_pending(self) -> None:
        if self._pending is not None:
            self._w.writerow([_fmt(v) for v in self._pending])
            self._pending = None
            self.rows += 1
            if self.rows % self._flush_every == 0:
                self._f.flush()

    def close(self) -> None:
        self._write_pending()
        self._f.close()


class BusRecorder:
    """The raw frames the controller sent and received, via python-can's Logger (.log)."""

    def __init__(self, path: Path) -> None:
        self._logger = can.Logger(str(path))
        self._t0: float | None = None

    def __call__(self, msg: can.Message, t: float) -> None:
        """Log ``msg`` stamped with simulated time ``t`` (so lockstep logs are repeatable)."""
        stamped = can.Message(timestamp=t, arbitration_id=msg.arbitration_id, data=msg.data,
                              is_extended_id=msg.is_extended_id, is_rx=msg.is_rx,
                              is_remote_frame=msg.is_remote_frame, dlc=msg.dlc,
                              channel="can0")
        self._logger.on_message_received(stamped)

    def close(self) -> None:
        self._logger.stop()
