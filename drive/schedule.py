"""Ticks on a host-owned clock: sleep, then spin to the deadline; SCHED_FIFO and affinity.

Deadline k is ``t0 + k * period`` computed from the tick count, never by adding periods, so the
schedule does not drift however long it runs; a late tick does not shift the ones after it.
Used where the host owns the clock (the HIL's real-time mode, a drive profile that expects the
host to pace it).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import math
import os
import time
from array import array
from collections.abc import Callable, Iterator, Sequence
from typing import TextIO

from drive.errors import UsageError

# a real-time run starts with this many lockstep ticks: both sides' first ticks run cold code
# (measured across processes: the HIL's first publish 1.7 ms, its eighth 0.19 ms)
WARMUP_TICKS = 50


class TickScheduler:
    """Wake at ``t0 + k * period_s`` for k = 1, 2, ...; counts late and missed ticks.

    A tick is late when it wakes more than ``tolerance_s`` (default a tenth of the period)
    after its deadline. A wake-up a whole period or more late (a stall) has overrun the
    deadlines in between: they are missed and skipped, so the next wake-up is the next grid
    point to come, not a burst of catch-up ticks that no peer could answer in time. With
    ``slip``, a late wake-up moves the grid instead: the next deadline is a full period after
    it (a drive's clock, whose peer answers within the period from the drive's feedback)."""

    def __init__(self, period_s: float, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep, spin_s: float = 2e-4,
                 tolerance_s: float | None = None, slip: bool = False) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise UsageError(f"tick period must be a finite number > 0 s, not {period_s}")
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise UsageError(f"spin time must be a finite number >= 0 s, not {spin_s}")
        tol = 0.1 * period_s if tolerance_s is None else tolerance_s
        if not (math.isfinite(tol) and tol >= 0):
            raise UsageError(f"lateness tolerance must be a finite number >= 0 s, not {tol}")
        self.period = period_s
        self.slip = slip
        self.spin = spin_s
        self.tolerance = tol
        self._clock = clock
        self._sleep = sleep
        self._t0 = 0.0
        self.ticks = 0
        self.late = 0
        self.missed = 0
        self._lateness = array("d")

    def start(self) -> None:
        """Tick 0 is now; the statistics restart."""
        self._t0 = self._clock()
        self.ticks = self.late = self.missed = 0
        self._lateness = array("d")

    def deadline(self, k: int | None = None) -> float:
        """Clock time of tick k (default: the next one)."""
        return self._t0 + (self.ticks + 1 if k is None else k) * self.period

    def now(self) -> float:
        """The scheduler's clock."""
        return self._clock()

    def remaining(self) -> float:
        """Seconds until the next deadline (negative once it has passed)."""
        return self.deadline() - self._clock()

    def wait(self) -> float:
        """Block until the next deadline; the lateness of the wake-up in s (>= 0)."""
        deadline = self.deadline()
        clock = self._clock
        left = deadline - clock()
        if left > self.spin:
            self._sleep(left - self.spin)
        now = clock()
        while now < deadline:  # the last spin_s by spinning
            now = clock()
        lateness = now - deadline
        self._lateness.append(lateness)
        if lateness > self.tolerance:
            self.late += 1
        skipped = int(lateness // self.period)  # grid points the stall overran
        self.missed += skipped
        self.ticks += 1 + skipped
        if self.slip and lateness > self.tolerance:  # the next deadline a period from now
            self._t0 += lateness - skipped * self.period
        return lateness

    def stats(self) -> dict[str, float]:
        """on_time_pct, late_p50_us, late_p99_us, late_max_us, missed (skipped deadlines), and
        ticks (wake-ups) and late."""
        n = len(self._lateness)
        if n == 0:
            return {"ticks": 0, "on_time_pct": math.nan, "late_p50_us": math.nan,
                    "late_p99_us": math.nan, "late_max_us": math.nan, "late": 0, "missed": 0}
        s = sorted(self._lateness)
        return {"ticks": n, "on_time_pct": 100.0 * (n - self.late) / n,
                "late_p50_us": 1e6 * quantile(s, 0.50), "late_p99_us": 1e6 * quantile(s, 0.99),
                "late_max_us": 1e6 * s[-1], "late": self.late, "missed": self.missed}


def quantile(sorted_values: Sequence[float], q: float) -> float:
    """Linear-interpolated quantile of sorted values (numpy's default method)."""
    pos = q * (len(sorted_values) - 1)
    k = int(pos)
    if k + 1 >= len(sorted_values):
        return sorted_values[-1]
    return sorted_values[k] + (sorted_values[k + 1] - sorted_values[k]) * (pos - k)


@contextlib.contextmanager
def collector_paused(collect: bool = True) -> Iterator[None]:
    """Python's cyclic garbage collector off for a run of ticks, and what exists before it
    frozen out of every later collection. Its pauses land inside ticks (measured here across
    processes at 2 kHz: generation 0 and 1 up to 5 ms, generation 2 68 ms); the loop's own
    garbage is acyclic and freed by reference counting. A full collection runs before and
    after; ``collect=False`` (lockstep, where no pause can land in a tick) skips both, 40 ms
    each in a campaign worker."""
    was = gc.isenabled()
    if collect:
        gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was:
            gc.enable()
        if collect:
            gc.collect()


def cpu_list(cpus: set[int]) -> str:
    """``cpus`` as ``--cpus`` takes them: ``0,1``."""
    return ",".join(map(str, sorted(cpus)))


def realtime_flags(priority: int | None, cpus: set[int] | None) -> list[str]:
    """``--rt-priority`` and ``--cpus`` for another jointsense process (none for None)."""
    return ([] if priority is None else ["--rt-priority", str(priority)]) + \
        ([] if cpus is None else ["--cpus", cpu_list(cpus)])


def split_cpus() -> tuple[set[int], set[int]] | None:
    """(controller's, HIL's) CPUs for a controller and a HIL that both spin or wake at every
    tick: the first and the last; None on a single CPU."""
    n = os.cpu_count() or 1
    return ({0}, {n - 1}) if n > 1 else None


def check_realtime(priority: int | None, cpus: set[int] | None) -> None:
    """A UsageError for a SCHED_FIFO priority or a CPU list this machine cannot have."""
    have = os.cpu_count() or 1
    if cpus is not None and (not cpus or any(c < 0 or c >= have for c in cpus)):
        raise UsageError(f"--cpus must name CPUs in 0..{have - 1}")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if priority is not None and not lo <= priority <= hi:
        raise UsageError(f"--rt-priority must be in {lo}..{hi}")


def set_realtime(priority: int | None, cpus: set[int] | None) -> str:
    """Ask for SCHED_FIFO at ``priority`` and CPU affinity ``cpus`` for this process.

    A bad value is a UsageError (``check_realtime``); what the system does not allow is
    reported in the returned message and the process carries on with the normal scheduler.
    Apply it once the process is built: building under SCHED_FIFO spends the kernel's
    real-time budget, and the throttle that follows stalls the first ticks."""
    check_realtime(priority, cpus)
    notes = []
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
            notes.append(f"pinned to CPU {cpu_list(cpus)}")
        except OSError as exc:
            notes.append(f"CPU affinity not allowed here ({exc.strerror}); running on any CPU")
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            notes.append(f"SCHED_FIFO priority {priority}")
        except OSError as exc:
            notes.append(f"SCHED_FIFO not allowed here ({exc.strerror}: needs root, "
                         "CAP_SYS_NICE or an rtprio limit); running with the normal scheduler")
    return "; ".join(notes) if notes else "normal scheduler"


def _cpu_set(text: str) -> set[int]:
    try:
        cpus = [int(c) for c in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of CPU numbers: {text!r}") from None
    if any(c < 0 for c in cpus) or len(set(cpus)) != len(cpus):
        raise argparse.ArgumentTypeError(f"not a list of distinct CPU numbers: {text!r}")
    return set(cpus)


def add_realtime_arguments(parser: argparse.ArgumentParser) -> None:
    """``--rt-priority N`` (SCHED_FIFO) and ``--cpus LIST`` (affinity)."""
    parser.add_argument("--rt-priority", type=int, metavar="N",
                        help="run with SCHED_FIFO priority N (where the system allows it)")
    parser.add_argument("--cpus", type=_cpu_set, metavar="LIST",
                        help="pin to these CPUs, e.g. 1 or 0,1 (where the system allows it)")


def apply_realtime(args: argparse.Namespace, who: str, file: TextIO | None = None) -> None:
    """Apply ``--rt-priority``/``--cpus`` where asked, and print what was granted or why not
    (``who: ...``, on ``file``, standard output by default)."""
    if args.rt_priority is not None or args.cpus is not None:
        print(f"{who}: {set_realtime(args.rt_priority, args.cpus)}", file=file)
