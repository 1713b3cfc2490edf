"""Recording: one CSV row per tick, and the raw bus in a python-can log.

Rows are kept as binary doubles (an ``array('d')``) and formatted in blocks of ``flush_every``
rows (50 rows of one axis; with more axes, as many values per block), then flushed; the last
block on close, which the loop runs on every exit (Ctrl-C, a fault), so nothing stepped is
lost. Integer and flag columns are written as integers, the others with ``repr`` (exact round
trip), NaN as an empty field."""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import can

from firmware_py.step import Command, Feedback, Setpoint

FEEDBACK_COLS = ("motor_angle", "motor_speed", "iq", "load_angle", "phase_current", "drive_fault")
COMMAND_COLS = ("iq_ref", "mode", "tau_d_hat", "tau_m", "theta_l", "omega_l", "ref_pos",
                "ref_vel", "ref_acc", "tau_ff_fric", "tau_ff_grav", "position_error",
                "threshold", "collision", "speed_limited", "saturated", "reaction", "fault")
TRUTH_COLS = ("true_load_angle", "true_motor_torque", "true_tau_d", "true_tau_d_peak",
              "true_contact_force", "true_contact")
AXIS_COLS = ("sp_position", *FEEDBACK_COLS, *(f"cmd_{c}" for c in COMMAND_COLS), *TRUTH_COLS)
COLUMNS = ("tick", "t", *AXIS_COLS)  # one axis
# the arm's own signals (opspace): Cartesian set point, end effector, its reference, the
# estimated external force, the smallest singular value of J and whether damping acted
ARM_COLS = ("sp_x", "sp_y", "px", "py", "px_ref", "py_ref", "fx_hat", "fy_hat", "sigma_min",
            "dls_active")
ARM_TRUTH_COLS = ("true_fx", "true_fy")
INT_COLUMNS = frozenset(("tick", "drive_fault", "cmd_mode", "cmd_collision",
                         "cmd_speed_limited", "cmd_saturated", "cmd_reaction", "cmd_fault",
                         "dls_active"))
_EOL = "\r\n"  # the csv module's line ending, as the file always had
BLOCK_VALUES = 50 * len(COLUMNS)  # values formatted per block: 50 rows of one axis
# on the wall clock a block is formatted between two ticks: 10 rows of one axis take about
# 0.2 ms, well inside a 1 kHz tick's slack with two axes
REALTIME_BLOCK_VALUES = 10 * len(COLUMNS)


def columns(names: tuple[str, ...] = ("",), extra: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The CSV header: per axis the ``AXIS_COLS`` prefixed ``<name>_`` (no prefix for one
    unnamed axis), then the ``extra`` columns."""
    return ("tick", "t", *(f"{p}_{c}" if p else c for p in names for c in AXIS_COLS), *extra)


class SignalRecorder:
    """signals.csv; the truth of a tick is filled in when its frames arrive.

    ``names``: one prefix per axis (``("",)``: one axis, today's columns); ``extra``: columns
    the loop gives at each tick, ``extra_truth``: columns the runner fills like the truth."""

    def __init__(self, path: Path, names: tuple[str, ...] = ("",),
                 extra: tuple[str, ...] = (), extra_truth: tuple[str, ...] = (),
                 flush_every: int = 0) -> None:
        cols = columns(names, extra + extra_truth)
        self._f: IO[str] = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        self._f.write(",".join(cols) + _EOL)
        self._n = len(cols)
        block = len(AXIS_COLS)
        per_axis = [i for i, c in enumerate(AXIS_COLS) if c in INT_COLUMNS]
        tail = range(2 + len(names) * block, self._n)
        self._ints = frozenset([0, *(2 + j * block + i for j in range(len(names))
                                     for i in per_axis),
                                *(i for i in tail if cols[i] in INT_COLUMNS)])
        self._truth_at = tuple(2 + (j + 1) * block - len(TRUTH_COLS) for j in range(len(names)))
        self._extra_truth = {c: self._n - len(extra_truth) + i for i, c in enumerate(extra_truth)}
        self._no_truth = array("d", [math.nan] * len(TRUTH_COLS))
        self._no_extra_truth = array("d", [math.nan] * len(extra_truth))
        self._buf = array("d")
        self._buffered = 0
        self._pending_tick = -1
        self._early: list[tuple[int, dict[str, float], int]] = []
        # a block of 50 one-axis rows formats within a tick's slack; wider rows, fewer of them
        self._flush_every = flush_every or self.rows_for(BLOCK_VALUES)
        self.rows = 0

    def rows_for(self, values: int) -> int:
        """Rows of this file's width in a block of about ``values`` values."""
        return max(1, round(values / self._n))

    def set_block(self, values: int) -> None:
        """Format and flush blocks of about ``values`` values (smaller: shorter stalls)."""
        self._flush_every = self.rows_for(values)

    def tick(self, tick: int, t: float, fbs: Sequence[Feedback], sps: Sequence[Setpoint] | None,
             cmds: Sequence[Command], extra: Sequence[float] | None = None) -> None:
        """Stage the row of ``tick`` (``sps`` None: no per-joint set point, as on an arm); it
        takes truth until the next tick starts."""
        if self._buffered >= self._flush_every:
            self._write()
        buf = self._buf
        buf.append(tick)
        buf.append(t)
        for j, fb in enumerate(fbs):
            buf.append(sps[j].position if sps is not None else math.nan)
            buf.extend([getattr(fb, c) for c in FEEDBACK_COLS])
            buf.extend([getattr(cmds[j], c) for c in COMMAND_COLS])
            buf.extend(self._no_truth)
        if extra is not None:
            buf.extend(extra)
        buf.extend(self._no_extra_truth)
        self._buffered += 1
        self._pending_tick = tick8 = tick & 0xFF
        if self._early:  # truth of this tick that came before its row (an axis before the last)
            for t8, values, axis in self._early:
                if t8 == tick8:
                    self._attach(values, axis)
            self._early.clear()

    def truth(self, tick8: int, values: dict[str, float], axis: int = 0) -> None:
        """Attach HIL truth (decoded HilTruth / HilTruthState signals of ``axis``) to the
        staged row, or to the next row when it is that row's truth."""
        if not self._buffered or tick8 != self._pending_tick:
            self._early.append((tick8, values, axis))
            return
        self._attach(values, axis)

    def _attach(self, values: dict[str, float], axis: int) -> None:
        base = len(self._buf) - self._n + self._truth_at[axis]
        for i, name in enumerate(TRUTH_COLS):
            if name in values:
                self._buf[base + i] = values[name]

    def extra_truth(self, values: dict[str, float]) -> None:
        """Attach the runner's truth of the staged row (the ``extra_truth`` columns)."""
        if not self._buffered:
            return
        base = len(self._buf) - self._n
        for name, v in values.items():
            self._buf[base + self._extra_truth[name]] = v
    def _write(self) -> None:
        """Format the buffered rows, write and flush them."""
        if not self._buffered:
            return
        n, buf = self._n, self._buf
        cols = [[str(int(v)) for v in buf[i::n]] if i in self._ints
                else [repr(v) if v == v else "" for v in buf[i::n]] for i in range(n)]
        self._f.write(_EOL.join(map(",".join, zip(*cols, strict=True))) + _EOL)
        self._f.flush()
        self.rows += self._buffered
        self._buffered = 0
        self._pending_tick = -1
        del buf[:]

    def close(self) -> None:
        self._write()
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
