"""Shared machinery of ``jointsense characterise``: the rig, safety limits, raw-data log.

A :class:`Rig` runs a host-side control law once per drive tick. By default it drives the HIL
in process, lockstep (each tick: HIL feedback, law, set point, HIL integration); on a named
bus it drives a real drive, paced by the drive's own feedback. Everything above the bus is the
same code. Every sub-subcommand is a plan of segments; each segment's raw rows go to a CSV as
they are produced, and ``--resume`` continues after the last complete segment.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
from tqdm import tqdm

from drive.bus import add_bus_arguments, bus_config, describe, open_bus, virtual_pair
from drive.cli import START_TIMEOUT_MOST_S, out_dir, seconds
from drive.client import DriveClient
from drive.errors import BusError, ConfigError, UsageError
from drive.report import headless_pyplot, jsonable
from firmware_py.config import Cogging, ControllerConfig, Model, load_config
from firmware_py.errors import JointsenseError
from firmware_py.friction import (
    CoggingFeedforward,
    FrictionFeedforward,
    feedforward_from_config,
)
from firmware_py.step import Feedback
from hil.params import PlantParams, load_plant
from hil.server import HilDrive

COLUMNS = ("seg", "t", "phase", "w_target", "motor_angle", "motor_speed", "load_angle",
           "iq_cmd", "iq", "load_torque", "pi", "end")
FLUSH_EVERY = 500  # rows
MAX_PLAN_VALUE = 1e6  # of any number in a plan (s, rad/s, deg, N m, counts)
MAX_SEGMENTS = 10000  # segments of one plan
MAX_LOAD_SPEED = 100.0  # rad/s, --max-speed at most (limits.load_speed's own bound)
TWO_PI = 2.0 * math.pi


class LimitExceeded(JointsenseError):
    """A safety limit tripped; the actuator has been brought to a safe stop."""


class Implausible(JointsenseError):
    """A result that cannot be right (negative, too uncertain, a poor fit, out of range)."""


def check_plausible(name: str, value: float, stderr: float | None = None, *,
                    lo: float = 0.0, hi: float = math.inf, rel_se: float = 0.1,
                    r2: float | None = None, r2_min: float = 0.9) -> float:
    """``value`` if plausible, else Implausible with a one-line reason.

    Implausible: not finite, outside (lo, hi] (physical range; lo = 0 refuses negative and
    zero), a standard error above ``rel_se`` of the value, or a fit with R^2 below ``r2_min``."""
    if not math.isfinite(value):
        raise Implausible(f"{name}: not a finite number ({value})")
    if not lo < value <= hi:
        raise Implausible(f"{name} = {value:.4g} is outside the physical range "
                          f"({lo:.3g}, {hi:.3g}]")
    if stderr is not None and not (math.isfinite(stderr) and stderr <= rel_se * abs(value)):
        raise Implausible(f"{name} = {value:.4g}: standard error {stderr:.2g} is above "
                          f"{100 * rel_se:.0f} % of the value")
    if r2 is not None and not r2 >= r2_min:
        raise Implausible(f"{name}: the fit does not explain the data (R^2 {r2:.3f} < "
                          f"{r2_min:g})")
    return value


def check_finite_args(args: argparse.Namespace) -> None:
    """Refuse a non-finite number in any flag (nan and inf parse as floats)."""
    for key, v in vars(args).items():
        vals = v if isinstance(v, list | tuple) else [v]
        if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
            raise UsageError(f"--{key.replace('_', '-')}: must be a finite number, got "
                             + " ".join(f"{x:g}" for x in vals))


def plan_value(value: Any, flag: str, integer: bool = False, most: float = MAX_PLAN_VALUE
               ) -> Any:
    """``value`` if it has the type ``flag`` parses to (an int for an int flag, else a finite
    number, as a float) and is at most ``most`` in magnitude, else UsageError: a plan stored
    in a CSV is checked as the flags are."""
    shown = json.dumps(value)
    if type(value) is int and not integer and abs(value) <= 2**53:
        value = float(value)
    if type(value) is not (int if integer else float) or not (integer or math.isfinite(value)):
        raise UsageError(f"{flag}: must be {'an integer' if integer else 'a finite number'}, "
                         f"got {shown}")
    if abs(value) > most:
        raise UsageError(f"{flag}: must be at most {most:g}, got {shown}")
    return value


def out_file(path: Path, flag: str) -> Path:
    """A file written at the end of a run, checked before it starts: not a folder, and in a
    folder that can be created and written to."""
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder, not a file")
    try:
        out_dir(path.parent)
    except BusError as exc:
        raise UsageError(f"{flag} {path}: {exc}") from None
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise UsageError(f"{flag} {path}: cannot be written")
    return path


def cogging_torque(cog: Cogging, theta_m: Any, omega_m: Any = 0.0) -> Any:
    """Cogging torque the motor supplies at ``theta_m`` and ``omega_m`` (scalars or arrays):
    the step's own ``CoggingFeedforward``."""
    return np.vectorize(CoggingFeedforward(cog).torque, otypes=[float])(theta_m, omega_m)


@dataclass(frozen=True)
class RigLimits:
    """Hard limits checked at every tick (load side)."""

    current: float  # A, |iq| command
    load_speed: float  # rad/s
    angle_min: float  # rad
    angle_max: float  # rad


@dataclass
class Tick:
    """One tick's measurement, in the units the laws use."""

    t: float
    motor_angle: float
    motor_speed: float  # rad/s at the motor
    load_angle: float
    load_speed: float  # rad/s at the link (motor speed / ratio)
    iq: float


class RawLog:
    """Incremental CSV of raw rows, one plan per file (its JSON on the first comment line)."""

    def __init__(self, path: Path, sub: str, plan: dict[str, Any], done: set[int],
                 rows: list[list[str]]) -> None:
        self.path, self.sub, self.plan, self.done = path, sub, plan, done
        path.parent.mkdir(parents=True, exist_ok=True)
        # the kept rows go to a new file that replaces the old one only once complete, so a
        # crash while resuming cannot lose the interrupted run
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            f.write(f"# jointsense characterise {sub} plan={json.dumps(plan)}\n")
            w = csv.writer(f)
            w.writerow(COLUMNS)
            w.writerows(rows)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        self._f = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115 (kept open)
        self._w = csv.writer(self._f)
        self._pending = 0

    @classmethod
    def create(cls, path: Path, sub: str, plan: dict[str, Any]) -> RawLog:
        return cls(path, sub, plan, set(), [])

    @classmethod
    def resume(cls, path: Path, sub: str) -> RawLog:
        """Reopen an interrupted sweep: keep its complete segments, drop a partial last one."""
        plan, rows = read_csv_rows(path, sub)
        return cls(path, sub, plan, {int(float(r[0])) for r in rows if r[-1] == "1"}, rows)

    def row(self, values: Sequence[float]) -> None:
        self._w.writerow([f"{v:.9g}" for v in values] + ["0"])
        self._pending += 1
        if self._pending >= FLUSH_EVERY:
            self.flush()

    def end_segment(self, seg: int) -> None:
        self._w.writerow([seg] + [""] * (len(COLUMNS) - 2) + ["1"])
        self.done.add(seg)
        self.flush()

    def flush(self) -> None:
        self._f.flush()
        self._pending = 0

    def close(self) -> None:
        self._f.close()


def read_csv_rows(path: Path, sub: str) -> tuple[dict[str, Any], list[list[str]]]:
    """Plan and the complete segments' rows of a characterise CSV (a partly written last
    segment is left out); unreadable, foreign or damaged is a ConfigError naming the line."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            first = f.readline()
            prefix = f"# jointsense characterise {sub} plan="
            if not first.startswith(prefix):
                raise ConfigError(f"{path}: not a 'characterise {sub}' CSV")
            plan = json.loads(first[len(prefix):])
            reader = csv.reader(f)
            if next(reader, []) != list(COLUMNS):
                raise ConfigError(f"{path}: unexpected columns (not a characterise CSV)")
            rows = [(reader.line_num + 1, r) for r in reader if len(r) == len(COLUMNS)]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})"
                          ) from None
    except json.JSONDecodeError:
        raise ConfigError(f"{path} line 1: damaged plan line") from None
    if not isinstance(plan, dict):
        raise ConfigError(f"{path} line 1: damaged plan line (not a JSON object)")
    segs = [(r, _segment(path, line, r)) for line, r in rows if r[-1] in ("0", "1")]
    done = {seg for r, seg in segs if r[-1] == "1"}
    return plan, [r for r, seg in segs if seg in done]


def _segment(path: Path, line: int, row: list[str]) -> int:
    """The segment number of a data row whose every cell is a finite number (the rig logs
    nothing else), or of an end row."""
    for name, x in zip(COLUMNS, row if row[-1] == "0" else row[:1], strict=False):
        try:
            finite_cell = math.isfinite(float(x))
        except ValueError:
            finite_cell = False
        if not finite_cell:
            raise ConfigError(f"{path} line {line}: damaged row ({name} {x!r} is not a "
                              "finite number)")
    seg = float(row[0])
    if not (seg >= 0 and seg.is_integer()):
        raise ConfigError(f"{path} line {line}: damaged row (segment {row[0]!r})")
    return int(seg)


def load_data(path: Path, sub: str) -> dict[str, np.ndarray]:
    """The complete segments' rows of a CSV as float columns."""
    _, rows = read_csv_rows(path, sub)
    data = np.array([[float(x) for x in r] for r in rows if r[-1] == "0"], dtype=float)
    data = data.reshape(-1, len(COLUMNS))
    return {name: data[:, k] for k, name in enumerate(COLUMNS)}


def segments(data: dict[str, np.ndarray]) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """The rows of each segment, in segment order."""
    for seg in np.unique(data["seg"]):
        m = data["seg"] == seg
        yield int(seg), {k: v[m] for k, v in data.items()}


class Rig:
    """One axis under a host-side law: the in-process HIL (``bus_cfg`` None) or a real drive."""

    def __init__(self, bus_cfg: dict[str, Any] | None, plant: PlantParams,
                 cfg: ControllerConfig, limits: RigLimits, start_timeout: float = 2.0) -> None:
        self.model: Model = cfg.model
        self.cogging = cfg.cogging
        self.limits = limits
        self.dt = cfg.dt
        self.start_timeout = start_timeout
        self.hil: HilDrive | None = None
        self._hil_bus: can.BusABC | None = None
        if bus_cfg is None:
            self.bus, self._hil_bus = virtual_pair()
            self.hil = HilDrive(self._hil_bus, plant, cfg.loop.node_id)
        else:
            self.bus = open_bus(bus_cfg)
        self.client = DriveClient(self.bus, cfg)
        self.speed_field = self.client.profile.speed_range() * 0.999  # saturated from here on
        self.log: RawLog | None = None
        self.seg = 0
        self.phase = 0
        self.w_target = 0.0
        self.pi = 0.0
        self.load_torque = 0.0
        self.iq_cmd = 0.0
        self.ticks = 0
        self.now = Tick(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._stopping = False

    # --- bus and clock ---------------------------------------------------------------------

    def _feedback(self, timeout: float) -> Feedback:
        """Advance the HIL (in process) and wait for the next tick's complete feedback."""
        if self.hil is not None:
            self.hil.poll(0.0)
            self.hil.advance()
            self.hil.publish()
            timeout = 0.0
        deadline = time.monotonic() + timeout
        while True:
            msg = self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            if msg is None:
                where = "in the HIL's tick" if self.hil is not None else f"within {timeout:g} s"
                raise BusError(f"no complete feedback from drive node "
                               f"{self.client.profile.node_id} {where} "
                               f"({self.client.waiting_for()})")
            if self.client.feed(msg):
                return self.client.fb

    def _measure(self, fb: Feedback) -> Tick:
        ratio = self.model.ratio
        la = fb.load_angle if math.isfinite(fb.load_angle) else fb.motor_angle / ratio
        self.now = Tick(self.ticks * self.dt, fb.motor_angle, fb.motor_speed, la,
                        fb.motor_speed / ratio, fb.iq)
        return self.now

    def start(self) -> Tick:
        """Ask the drive to clear faults and enable with its watchdog, return the first
        measurement. The requests go with the first set point (``DriveProfile.due``), so a
        fault still latched is seen in the feedback after it (``step``)."""
        self.client.send_control("start")
        self.client.send_control("clear_errors")
        self.client.send_control("enable")
        return self._measure(self._feedback(self.start_timeout))

    def step(self, iq: float, load_torque: float = 0.0) -> Tick:
        """Send ``iq`` (A) for this tick, check the limits, return the next tick's measurement.

        ``load_torque`` (N m at the link) drives the HIL's load actuator (HIL only)."""
        lim = self.limits
        if not (math.isfinite(iq) and math.isfinite(load_torque)):
            if not self._stopping:  # a law's nan or inf is a safe stop, never a command
                raise LimitExceeded(f"the control law gave a non-finite command ({iq} A, "
                                    f"{load_torque} N m)")
            iq, load_torque = 0.0, 0.0
        if not self._stopping and abs(iq) > lim.current:
            raise LimitExceeded(f"current command {iq:.3g} A exceeds the limit {lim.current:g} A "
                                "(is the link blocked, or the config's inertia, model.j_m, "
                                "well below the joint's?)")
        iq = max(-lim.current, min(lim.current, iq))
        if load_torque and self.hil is None:
            raise UsageError("a load-side torque needs the HIL's load actuator (no bus named)")
        if self.hil is not None:
            self.hil.u.load_torque = load_torque
        self.iq_cmd, self.load_torque = iq, load_torque
        self.client.send_setpoint(iq)
        now = self._measure(self._feedback(1.0))
        self.ticks += 1
        if self.log is not None and not self._stopping:
            self.log.row((self.seg, now.t, self.phase, self.w_target, now.motor_angle,
                          now.motor_speed, now.load_angle, iq, now.iq, load_torque, self.pi))
        if self._stopping:
            return now
        if self.client.fb.drive_fault:
            raise BusError("the drive reports a fault (watchdog or checksum)")
        if abs(now.motor_speed) >= self.speed_field:
            raise LimitExceeded(f"motor speed {now.motor_speed:.4g} rad/s is at the feedback "
                                "frame's limit (saturated)")
        if abs(now.load_speed) > lim.load_speed:
            raise LimitExceeded(f"link speed {now.load_speed:.3g} rad/s exceeds the limit "
                                f"{lim.load_speed:g} rad/s")
        if not lim.angle_min <= now.load_angle <= lim.angle_max:
            raise LimitExceeded(f"link angle {math.degrees(now.load_angle):.1f} deg is outside "
                                f"[{math.degrees(lim.angle_min):.0f}, "
                                f"{math.degrees(lim.angle_max):.0f}] deg")
        return now

    # --- nominal model ---------------------------------------------------------------------

    def gravity_motor(self, theta_l: float) -> float:
        """Nominal gravity torque at the motor (``nominal_gravity`` / i)."""
        return float(nominal_gravity(self.model, theta_l)) / self.model.ratio

    def cogging_motor(self) -> float:
        """The configured cogging torque at the motor now (0 without a [cogging] table)."""
        if not self.cogging.active:
            return 0.0
        return float(cogging_torque(self.cogging, self.now.motor_angle, self.now.motor_speed))

    def iq_for(self, tau_motor: float) -> float:
        return tau_motor / self.model.kt

    # --- safe stop -------------------------------------------------------------------------

    def safe_stop(self, ramp_s: float = 0.2) -> None:
        """Brake to rest with the speed loop (gravity held), then ramp the current to zero."""
        self._stopping = True
        try:
            brake(self, SpeedPI(self.model, self.dt), 4.0)
            start = self.iq_cmd
            steps = max(1, round(ramp_s / self.dt))
            for k in range(steps):
                self.step(start * (1.0 - (k + 1) / steps))
        finally:
            self._stopping = False

    def close(self) -> None:
        """Disable the drive and release the buses."""
        try:
            self.client.send_control("disable")
        finally:
            self.bus.shutdown()
            if self._hil_bus is not None:
                self._hil_bus.shutdown()

    @contextmanager
    def session(self) -> Iterator[Rig]:
        """Enabled drive; a safe stop on any error or Ctrl-C, then disable (the buses are
        released on every exit, a failed start included)."""
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        try:
            yield self
        except (KeyboardInterrupt, JointsenseError):
            if self.log is not None:
                self.log.flush()
            with suppress(BusError):  # a bus that is gone cannot be commanded any more
                self.safe_stop()
            raise
        else:
            self.safe_stop()
        finally:
            self.close()


class SpeedPI:
    """PI speed loop on the link speed, torque out at the motor (N m).

    Gains from the nominal load-side inertia J: kp = J w_c, ki = kp w_c / 4 (w_c = 2 pi f)."""

    def __init__(self, model: Model, dt: float, bandwidth_hz: float = 8.0) -> None:
        wc = 2.0 * math.pi * bandwidth_hz
        self.kp = model.j * wc / model.ratio
        self.ki = self.kp * wc / 4.0
        self.dt = dt
        self.integral = 0.0

    def update(self, v_ref: float, v: float) -> float:
        e = v_ref - v
        self.integral += self.ki * e * self.dt
        return self.kp * e + self.integral


class PositionPID:
    """Motor-side position loop (cogging, backlash), torque out at the motor (N m).

    Gains from the nominal motor-side inertia J/i^2 for bandwidth f, damping 0.7, ki = kp w/5."""

    def __init__(self, model: Model, dt: float, bandwidth_hz: float = 25.0) -> None:
        w = 2.0 * math.pi * bandwidth_hz
        jm = model.j / model.ratio**2
        self.kp, self.kd = jm * w * w, 2.0 * 0.7 * jm * w
        self.ki = self.kp * w / 5.0
        self.dt = dt
        self.integral = 0.0

    def update(self, th_ref: float, w_ref: float, th: float, w: float) -> float:
        e = th_ref - th
        self.integral += self.ki * e * self.dt
        return self.kp * e + self.kd * (w_ref - w) + self.integral


# --- plans, progress, CLI plumbing ---------------------------------------------------------------


@dataclass
class Context:
    """What a sub-subcommand needs: parsed args, configs, the output folder and the log path."""

    args: argparse.Namespace
    cfg: ControllerConfig
    plant: PlantParams
    bus_cfg: dict[str, Any] | None
    out: Path
    sub: str
    wall_s: float = 0.0
    sim_s: float = 0.0
    files: dict[str, str] = field(default_factory=dict)

    @property
    def on_hil(self) -> bool:
        return self.bus_cfg is None

    def csv_path(self) -> Path:
        return Path(self.args.resume) if self.args.resume else self.out / f"{self.sub}.csv"


def add_subcommand(subs: argparse._SubParsersAction, name: str, help_: str,
                   doc: str | None) -> argparse.ArgumentParser:
    """The parser of ``characterise NAME``: its module docstring as the description, and the
    arguments every run shares."""
    p = subs.add_parser(name, help=help_, description=doc,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(p)
    return p


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """Bus, configuration, limits and output flags shared by every sub-subcommand."""
    add_bus_arguments(p)
    p.add_argument("--plant", metavar="FILE", help="HIL plant parameters (TOML; HIL only)")
    p.add_argument("--config", metavar="FILE", help="controller parameters (TOML): the "
                   "nominal model, node id, current limit")
    p.add_argument("--out", type=Path, default=Path("jointsense-out/characterise"),
                   help="output folder (default jointsense-out/characterise)")
    p.add_argument("--resume", metavar="CSV", help="continue the interrupted sweep in CSV")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG plot")
    p.add_argument("--max-current", type=float, help="A (default: the config's limits.current)")
    p.add_argument("--max-speed", type=float, default=3.5,
                   help="link speed limit, rad/s (default 3.5)")
    p.add_argument("--angle-range", type=float, nargs=2, default=(-90.0, 90.0),
                   metavar=("MIN", "MAX"), help="link angle limits, deg (default -90 90)")
    p.add_argument("--start-timeout", type=float, default=2.0,
                   help="seconds to wait for the drive's first feedback (default 2)")


def context(args: argparse.Namespace, sub: str) -> Context:
    """Load and check the shared inputs (one-line errors for bad values)."""
    check_finite_args(args)
    cfg = load_config(args.config)
    bus_cfg = bus_config(args)
    if bus_cfg is not None and args.plant:
        raise UsageError("--plant describes the HIL; it cannot be used with a named bus")
    plant = load_plant(args.plant)
    lo, hi = args.angle_range
    if not -360.0 <= lo < hi <= 360.0:
        raise UsageError(f"--angle-range: need -360 <= MIN < MAX <= 360 deg, got {lo:g} {hi:g}")
    seconds(args.start_timeout, "--start-timeout", most=START_TIMEOUT_MOST_S)
    if not 0 < args.max_speed <= MAX_LOAD_SPEED:
        raise UsageError(f"--max-speed must be in (0, {MAX_LOAD_SPEED:g}] rad/s")
    if args.max_current is not None and not 0 < args.max_current <= cfg.limits.current:
        raise UsageError(f"--max-current must be in (0, {cfg.limits.current:g}] A (the "
                         "config's limits.current)")
    if args.resume is not None and not Path(args.resume).is_file():
        raise ConfigError(f"--resume {args.resume!r}: no such file")
    return Context(args, cfg, plant, bus_cfg, out_dir(args.out), sub)


def rig_current(ctx: Context) -> float:
    """The rig's current limit, A: --max-current, else the config's limits.current."""
    return ctx.args.max_current or ctx.cfg.limits.current


def rig_for(ctx: Context) -> Rig:
    a = ctx.args
    limits = RigLimits(current=rig_current(ctx), load_speed=a.max_speed,
                       angle_min=math.radians(a.angle_range[0]),
                       angle_max=math.radians(a.angle_range[1]))
    return Rig(ctx.bus_cfg, ctx.plant, ctx.cfg, limits, a.start_timeout)


SegmentFn = Callable[[Rig, dict[str, Any], int], None]
CheckFn = Callable[[Context, dict[str, Any]], None]


def check_motor(ctx: Context, torque: float, speed: float, torque_flag: str = "--torque"
                ) -> None:
    """A plan's motor-side torque (N m) within what the config's current limit gives, and
    its motor speed within --max-speed at the motor: refused before anything moves."""
    m, lim = ctx.cfg.model, ctx.cfg.limits
    peak, top = m.kt * lim.current, ctx.args.max_speed * m.ratio
    if torque > peak:
        raise UsageError(f"{torque_flag}: {torque:g} N m at the motor is above the "
                         f"{peak:.4g} N m of limits.current (model.kt x limits.current)")
    if speed > top:
        raise UsageError(f"--speed: {speed:g} rad/s at the motor is above --max-speed "
                         f"({top:.4g} rad/s at the motor)")


def check_segments(n: int) -> None:
    """A plan's segment count, at most MAX_SEGMENTS (a plan of 10^9 sweeps is a typo)."""
    if n > MAX_SEGMENTS:
        raise UsageError(f"the plan has {n} segments, at most {MAX_SEGMENTS} (lower --cycles "
                         "or --reps)")


def run_plan(ctx: Context, plan: dict[str, Any], n_segments: Callable[[dict[str, Any]], int],
             run_segment: SegmentFn, check: CheckFn) -> tuple[Path, dict[str, Any]]:
    """Run every not-yet-done segment of ``plan`` with a progress bar; returns (CSV, plan).

    ``check`` is the flags' checks of a plan (UsageError). With ``--resume`` the plan stored
    in the CSV wins over the command-line grid: it passes the same checks first."""
    check(ctx, plan)
    check_segments(n_segments(plan))
    path = ctx.csv_path()
    if ctx.args.resume:  # check the stored plan before the file is touched
        stored, rows = read_csv_rows(path, ctx.sub)
        if set(stored) != set(plan):
            raise ConfigError(f"{path}: its plan does not fit 'characterise {ctx.sub}' "
                              f"(keys {sorted(stored)})")
        try:
            check(ctx, stored)
            check_segments(n_segments(stored))
        except UsageError as exc:
            raise ConfigError(f"{path} line 1: stored plan refused: {exc}") from None
        extra = {int(float(r[0])) for r in rows} - set(range(n_segments(stored)))
        if extra:
            raise ConfigError(f"{path}: segment {min(extra)} is not in its plan")
    try:
        log = (RawLog.resume(path, ctx.sub) if ctx.args.resume
               else RawLog.create(path, ctx.sub, plan))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write ({exc.strerror or exc})") from None
    plan = log.plan
    total = n_segments(plan)
    todo = [k for k in range(total) if k not in log.done]
    t0 = time.perf_counter()
    rig = rig_for(ctx)
    rig.log = log
    try:
        with rig.session(), tqdm(total=total, initial=total - len(todo), unit="seg",
                                 desc=f"characterise {ctx.sub}", disable=None,
                                 leave=False) as bar:
            for k in todo:
                rig.seg, rig.phase, rig.w_target, rig.pi = k, 0, 0.0, 0.0
                run_segment(rig, plan, k)
                log.end_segment(k)
                bar.update(1)
    finally:
        log.close()
        ctx.wall_s += time.perf_counter() - t0
        ctx.sim_s += rig.ticks * rig.dt
    ctx.files["csv"] = str(path)
    return path, plan


ACCEL_SHARE = 0.3  # of the current limit, the most a stroke's acceleration may take


def accel_most(model: Model, current: float) -> float:
    """The link acceleration, rad/s^2, that ACCEL_SHARE of ``current`` gives the model's
    inertia (a high ratio's reflected rotor): the most a stroke asks for."""
    return ACCEL_SHARE * model.kt * current * model.ratio / model.j


def stroke(rig: Rig, pi: SpeedPI, target: float, speed: float, accel: float,
           cruise_s: float = math.inf, ff: Callable[[float], float] | None = None) -> None:
    """Trapezoidal speed-controlled move of the link to ``target`` rad.

    The speed reference rises at ``accel``, cruises at ``speed`` and brakes on the distance
    left (v = sqrt(2 a d)); after ``cruise_s`` at full speed it brakes early. While cruising,
    ``rig.w_target`` holds the motor-side plateau speed (0 otherwise), which is what
    ``steady_plateaus`` keys on. ``ff(v_ref)`` may add a motor-side feedforward torque.
    The tools' own moves (``accel`` 4 for a return) are capped at ``accel_most``; a flag's
    acceleration is checked against it before anything moves."""
    ratio = rig.model.ratio
    accel = min(accel, accel_most(rig.model, rig.limits.current))
    d = 1.0 if target > rig.now.load_angle else -1.0
    v = 0.0
    cruised = 0.0
    while d * (target - rig.now.load_angle) > 0.002:
        if cruised >= cruise_s:
            target = rig.now.load_angle + d * v * v / (2.0 * accel)
            cruise_s = math.inf
        left = max(d * (target - rig.now.load_angle), 0.0)
        v_new = min(speed, v + accel * rig.dt, math.sqrt(2.0 * accel * left))
        cruising = v_new >= speed and v >= speed
        rig.w_target = d * speed * ratio if cruising else 0.0
        cruised += rig.dt if cruising else 0.0
        a_ref = d * (v_new - v) / rig.dt
        v = v_new
        speed_tick(rig, pi, d * v, a_ref, ff(d * v) if ff else 0.0)
    rig.w_target = 0.0
    hold(rig, pi, 0.2)


def brake(rig: Rig, pi: SpeedPI, accel: float, settle_s: float = 0.2) -> None:
    """Speed reference from the measured link speed down to rest at ``accel``, then hold."""
    v = rig.now.load_speed
    d = 1.0 if v > 0 else -1.0
    for _ in range(math.ceil(abs(v) / (accel * rig.dt))):
        v = d * max(0.0, d * v - accel * rig.dt)
        speed_tick(rig, pi, v, -d * accel)
    hold(rig, pi, settle_s)


def hold(rig: Rig, pi: SpeedPI, seconds: float, v_ref: float = 0.0) -> None:
    """Speed loop at a constant reference for ``seconds``."""
    for _ in range(round(seconds / rig.dt)):
        speed_tick(rig, pi, v_ref, 0.0)


def speed_tick(rig: Rig, pi: SpeedPI, v_ref: float, a_ref: float, ff: float = 0.0) -> Tick:
    """One tick of the speed loop: inertia, gravity and friction feedforward plus PI."""
    now = rig.now
    m = rig.model
    corr = pi.update(v_ref, now.load_speed)
    rig.pi = corr
    tau = (m.j * a_ref / m.ratio + rig.gravity_motor(now.load_angle)
           + rig.cogging_motor() + ff + corr)
    return rig.step(rig.iq_for(tau))


def identified_friction(cfg: ControllerConfig) -> FrictionFeedforward:
    """The configured friction as a curve (the friction and stiction steps' fit when
    commissioning), without the feedforward's dead zone: what a fit subtracts."""
    return feedforward_from_config(dataclasses.replace(cfg.friction, dead_zone=0.0))


def nominal_gravity(model: Model, theta_l: Any) -> Any:
    """The model's gravity torque at the link, m g l_c cos(theta_L + offset) (seed 000 eq.
    2.3), for an angle or an array of them."""
    return model.gravity_gain * np.cos(theta_l + model.gravity_offset)


def torque_motor(rig_model: Model, d: dict[str, np.ndarray], cog: Cogging | None = None
                 ) -> np.ndarray:
    """Measured motor torque minus nominal gravity (and ``cog``'s cogging), N m at the motor."""
    g = nominal_gravity(rig_model, d["load_angle"]) / rig_model.ratio
    tau = rig_model.kt * d["iq"] - g
    if cog is None or not cog.active:
        return tau
    return tau - cogging_torque(cog, d["motor_angle"], d["motor_speed"])


def pct(fitted: float, true: float) -> float | None:
    return 100.0 * (fitted - true) / true if true else None


def compare(fitted: dict[str, float], truth: dict[str, float]) -> dict[str, float | None]:
    """Error in % of each fitted value with a true counterpart."""
    return {k: pct(fitted[k], v) for k, v in truth.items() if k in fitted}


def report(ctx: Context, results: dict[str, Any], truth: dict[str, float] | None,
           text: Sequence[str]) -> int:
    """Print the results (text or JSON, with the HIL's truth and the error in %)."""
    if ctx.args.json:
        out: dict[str, Any] = {"subcommand": ctx.sub, "bus": describe(ctx.bus_cfg),
                               "results": results}
        if ctx.on_hil and truth is not None:
            flat = {k: v for k, v in results.items() if isinstance(v, int | float)}
            out["truth"] = truth
            out["error_pct"] = compare(flat, truth)
        out["wall_s"] = round(ctx.wall_s, 3)
        out["sim_s"] = round(ctx.sim_s, 3)
        out["files"] = ctx.files
        print(json.dumps(jsonable(out), indent=2, allow_nan=False))
        return 0
    for line in text:
        print(line)
    if ctx.on_hil and truth is not None:
        flat = {k: v for k, v in results.items() if isinstance(v, int | float)}
        for k, e in compare(flat, truth).items():
            if e is not None:
                print(f"  {k}: fitted {flat[k]:.6g}, HIL true {truth[k]:.6g} ({e:+.2f} %)")
    print(f"wall {ctx.wall_s:.1f} s for {ctx.sim_s:.1f} s of drive time; files: "
          + ", ".join(ctx.files.values()))
    return 0


def plot(ctx: Context, name: str, draw: Callable[[Any], None]) -> None:
    """Write ``name``.png in the output folder with ``draw(figure)`` (Agg backend)."""
    if ctx.args.no_plot:
        return
    plt = headless_pyplot()

    fig = plt.figure(figsize=(9, 6))
    try:
        draw(fig)
        fig.tight_layout()
        path = ctx.out / f"{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=100)
    finally:
        plt.close(fig)
    ctx.files["plot"] = str(path)
