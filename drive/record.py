"""Recording: one CSV row per tick, and the raw bus in a python-can log.

While the loop runs, nothing is formatted: rows are binary doubles (an ``array('d')``) and
frames packed headers, spilled in blocks to ``signals.bin`` and ``bus.bin`` beside the final
files (a few microseconds a block, where formatting a block cost a tick's slack). ``close``,
which the loop runs on every exit (Ctrl-C, SIGTERM, a fault), writes ``signals.csv`` and
``bus.log`` from them and removes them, so nothing stepped is lost; a process killed outright
leaves them (``signals.bin``: float64 rows of the CSV header's width), and the next recorder
opened on the same path formats them first, into ``signals.killed-<time>.csv`` and
``bus.killed-<time>.log`` (``<time>`` the spill's last write). Integer and flag columns are
written as integers, the others with ``repr`` (exact round trip), NaN as an empty field."""

from __future__ import annotations

import math
import operator
import struct
import time
from array import array
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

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
_FEEDBACK_OF, _COMMAND_OF = operator.attrgetter(*FEEDBACK_COLS), operator.attrgetter(*COMMAND_COLS)
_EOL = "\r\n"  # the csv module's line ending, as the file always had
BLOCK_VALUES = 50 * len(COLUMNS)  # values spilled per block: 50 rows of one axis
FORMAT_ROWS = 2000  # rows read back and formatted at a time on close


def columns(names: tuple[str, ...] = ("",), extra: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The CSV header: per axis the ``AXIS_COLS`` prefixed ``<name>_`` (no prefix for one
    unnamed axis), then the ``extra`` columns."""
    return ("tick", "t", *(f"{p}_{c}" if p else c for p in names for c in AXIS_COLS), *extra)


def _header(csv_path: Path) -> list[str]:
    """The column names: the CSV's first line, read alone."""
    with open(csv_path, newline="") as f:
        return f.readline().rstrip(_EOL).split(",")


def spilled_rows(csv_path: Path) -> int:
    """Rows a running recorder has spilled so far (0 before it has started)."""
    spill = csv_path.with_suffix(".bin")
    try:
        return spill.stat().st_size // (8 * len(_header(csv_path)))
    except OSError:
        return 0


def spilled_table(csv_path: Path) -> Any:
    """The rows spilled beside ``csv_path`` (a scratch recorder's, or a run killed outright)
    as a numpy record array named by the CSV header; a torn last row is left out."""
    import numpy as np

    names = _header(csv_path)
    raw = np.fromfile(csv_path.with_suffix(".bin"), dtype=np.float64)
    rows = raw[:raw.size - raw.size % len(names)].reshape(-1, len(names))
    return np.rec.fromarrays(rows.T, names=names)


def _int_columns(names: Sequence[str]) -> frozenset[int]:
    """The columns written as integers: ``INT_COLUMNS``, bare or behind an axis prefix."""
    return frozenset(i for i, c in enumerate(names)
                     if any(c == k or c.endswith("_" + k) for k in INT_COLUMNS))


def _format_spill(spill_path: Path, n: int, ints: frozenset[int], f: IO[str]) -> None:
    """Write every whole row of ``n`` doubles spilled at ``spill_path`` to ``f`` as CSV lines
    (a torn last row, as a killed run can leave, is left out)."""
    row = 8 * n
    with open(spill_path, "rb") as spill:
        while True:
            raw = spill.read(FORMAT_ROWS * row)  # whole rows, but at a torn end
            buf = array("d", raw[:len(raw) - len(raw) % row])
            if not buf:
                break
            cols = [list(map(str, map(int, buf[i::n]))) if i in ints
                    else list(map(repr, buf[i::n])) for i in range(n)]
            # a NaN is an empty field ("nan" is no other float's repr, nor in one)
            f.write(_EOL.join(map(",".join, zip(*cols, strict=True))).replace("nan", "")
                    + _EOL)


def _killed_path(spill: Path, suffix: str) -> Path:
    """Where a killed run's records go: ``<stem>.killed-<time of the spill's last write>``,
    never over an earlier one."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(spill.stat().st_mtime))
    out, k = spill.with_name(f"{spill.stem}.killed-{stamp}{suffix}"), 1
    while out.exists():
        k += 1
        out = spill.with_name(f"{spill.stem}.killed-{stamp}-{k}{suffix}")
    return out


def _recover_signals(path: Path) -> Path | None:
    """A killed run's ``signals.bin`` beside ``path`` formatted under its own header, before a
    new run writes over ``path``; without a readable header the spill is only renamed."""
    spill = path.with_suffix(".bin")
    if not spill.exists():
        return None
    try:
        names = _header(path)
    except (OSError, UnicodeDecodeError):
        names = []
    if len(names) < 2:
        return spill.rename(_killed_path(spill, ".bin"))
    out = _killed_path(spill, ".csv")
    with open(out, "w", newline="") as f:
        f.write(",".join(names) + _EOL)
        _format_spill(spill, len(names), _int_columns(names), f)
    spill.unlink()
    return out


class SignalRecorder:
    """signals.csv; the truth of a tick is filled in when its frames arrive.

    ``names``: one prefix per axis (``("",)``: one axis, today's columns); ``extra``: columns
    the loop gives at each tick, ``extra_truth``: columns the runner fills like the truth.
    ``csv=False`` (scratch records, read back with ``spilled_table``): close leaves the
    header and ``signals.bin`` and formats nothing."""

    def __init__(self, path: Path, names: tuple[str, ...] = ("",),
                 extra: tuple[str, ...] = (), extra_truth: tuple[str, ...] = (),
                 csv: bool = True) -> None:
        self._csv = csv
        cols = columns(names, extra + extra_truth)
        self.recovered = _recover_signals(path) if csv else None  # a killed run's rows
        self._spill_path = path.with_suffix(".bin")
        self._f: IO[str] = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        self._f.write(",".join(cols) + _EOL)
        self._f.flush()
        self._spill: IO[bytes] = open(self._spill_path, "wb")  # noqa: SIM115 - closed in close()
        self._n = len(cols)
        block = len(AXIS_COLS)
        self._ints = _int_columns(cols)
        self._truth_at = tuple(2 + (j + 1) * block - len(TRUTH_COLS) for j in range(len(names)))
        self._extra_truth = {c: self._n - len(extra_truth) + i for i, c in enumerate(extra_truth)}
        self._no_truth = array("d", [math.nan] * len(TRUTH_COLS))
        self._no_extra_truth = array("d", [math.nan] * len(extra_truth))
        self._buf = array("d")
        self._buffered = 0
        self._pending_tick = -1
        self._early: list[tuple[int, dict[str, float], int]] = []
        self._flush_every = max(1, round(BLOCK_VALUES / self._n))
        self.rows = 0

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
            buf.extend(_FEEDBACK_OF(fb))
            buf.extend(_COMMAND_OF(cmds[j]))
            buf.extend(self._no_truth)
        if extra is not None:
            buf.extend(extra)
        buf.extend(self._no_extra_truth)
        self._buffered += 1
        self._pending_tick = tick8 = tick & 0xFF
        if self._early:  # truth of this tick that came before its row (an axis before the last)
            for t8, cols, values, axis in self._early:
                if t8 == tick8:
                    self._attach(cols, values, axis)
            self._early.clear()

    def truth(self, tick8: int, cols: tuple[int, ...], values: Sequence[float],
              axis: int = 0) -> None:
        """Attach HIL truth of ``axis`` (``values`` of the ``TRUTH_COLS`` indexed by ``cols``)
        to the staged row, or to the next row when it is that row's truth."""
        if not self._buffered or tick8 != self._pending_tick:
            self._early.append((tick8, cols, values, axis))
            return
        self._attach(cols, values, axis)

    def _attach(self, cols: tuple[int, ...], values: Sequence[float], axis: int) -> None:
        buf, base = self._buf, len(self._buf) - self._n + self._truth_at[axis]
        for i, v in zip(cols, values, strict=True):
            buf[base + i] = v

    def extra_truth(self, values: dict[str, float]) -> None:
        """Attach the runner's truth of the staged row (the ``extra_truth`` columns)."""
        if not self._buffered:
            return
        base = len(self._buf) - self._n
        for name, v in values.items():
            self._buf[base + self._extra_truth[name]] = v
    def _write(self) -> None:
        """Spill the buffered rows (raw doubles) to the binary file."""
        if not self._buffered:
            return
        self._buf.tofile(self._spill)
        self._spill.flush()
        self.rows += self._buffered
        self._buffered = 0
        self._pending_tick = -1
        del self._buf[:]

    def close(self) -> None:
        """Spill the last rows, then format every row into the CSV (safe to call twice)."""
        if self._spill.closed:
            return
        self._write()
        self._spill.close()
        if not self._csv:
            self._f.close()
            return
        _format_spill(self._spill_path, self._n, self._ints, self._f)
        self._f.close()
        self._spill_path.unlink()


_FRAME = struct.Struct("<dIBB")  # time, arbitration id, flags, data length; then the data
_EXTENDED, _RX, _REMOTE, _FD, _ERROR = 1, 2, 4, 8, 16


class BusRecorder:
    """The raw frames the controller sent and received, written on close to a python-can
    log (.log) through python-can's Logger; meanwhile packed and spilled to ``.bin``."""

    def __init__(self, path: Path, block_bytes: int = 1 << 16) -> None:
        self._path = path
        self._spill_path = path.with_suffix(".bin")
        self.recovered = None  # a killed run's frames, written as a log first
        if self._spill_path.exists():
            self.recovered = _killed_path(self._spill_path, path.suffix)
            _write_log(self.recovered, self._spill_path)
        self._spill: IO[bytes] = open(self._spill_path, "wb")  # noqa: SIM115 - closed in close()
        self._buf = bytearray()
        self._block = block_bytes
        path.touch()

    def __call__(self, msg: can.Message, t: float) -> None:
        """Keep ``msg`` stamped with simulated time ``t`` (so lockstep logs are repeatable)."""
        data = bytes(msg.data)
        flags = (msg.is_extended_id * _EXTENDED | msg.is_rx * _RX | msg.is_remote_frame * _REMOTE
                 | msg.is_fd * _FD | msg.is_error_frame * _ERROR)
        self._buf += _FRAME.pack(t, msg.arbitration_id, flags, len(data))
        self._buf += data
        if len(self._buf) >= self._block:
            self._flush()

    def _flush(self) -> None:
        self._spill.write(self._buf)
        self._spill.flush()
        self._buf.clear()

    def close(self) -> None:
        """Write the log from the spilled frames (safe to call twice)."""
        if self._spill.closed:
            return
        self._flush()
        self._spill.close()
        _write_log(self._path, self._spill_path)


def _spilled_frames(raw: bytes) -> Iterator[can.Message]:
    """The frames packed in a bus spill; a torn last frame is left out."""
    at, size = 0, _FRAME.size
    while at + size <= len(raw):
        t, fid, flags, n = _FRAME.unpack_from(raw, at)
        at += size
        if at + n > len(raw):
            return
        yield can.Message(timestamp=t, arbitration_id=fid, data=raw[at:at + n],
                          is_extended_id=bool(flags & _EXTENDED), is_rx=bool(flags & _RX),
                          is_remote_frame=bool(flags & _REMOTE), is_fd=bool(flags & _FD),
                          is_error_frame=bool(flags & _ERROR), dlc=n, channel="can0")
        at += n


def _write_log(path: Path, spill_path: Path) -> None:
    """The python-can log at ``path`` from the frames spilled at ``spill_path``, then the spill
    removed."""
    logger = can.Logger(str(path))
    try:
        for msg in _spilled_frames(spill_path.read_bytes()):
            logger.on_message_received(msg)
    finally:
        logger.stop()
    spill_path.unlink()
