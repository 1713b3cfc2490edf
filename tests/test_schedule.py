"""The tick scheduler's deadline arithmetic on a fake clock, and the real-time request."""

from __future__ import annotations

import argparse
import gc
import itertools
import os
import random
import weakref

import pytest

from drive.errors import UsageError
from drive.schedule import TickScheduler, apply_realtime, collector_paused, set_realtime


class FakeClock:
    """Time advances 20 us per reading and by what sleep asks plus a seeded oversleep."""

    def __init__(self, oversleep_s: float = 0.0, seed: int = 1) -> None:
        self.t = 1234.5678  # an offset like perf_counter's
        self.over = oversleep_s
        self.rng = random.Random(seed)

    def clock(self) -> float:
        self.t += 2e-5
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s + (self.rng.uniform(0.0, self.over) if self.over else 0.0)


def test_no_drift_over_a_million_ticks() -> None:
    fake = FakeClock(oversleep_s=1.5e-4)  # oversleep below the spin margin
    period = 1e-3
    sched = TickScheduler(period, clock=fake.clock, sleep=fake.sleep, spin_s=2e-4)
    sched.start()
    t0 = fake.t
    worst = 0.0
    for _ in range(1_000_000):
        worst = max(worst, sched.wait())
    # the millionth deadline is exactly t0 + 1e6 periods, and every wake-up was on time
    assert sched.deadline(1_000_000) == pytest.approx(t0 + 1000.0, abs=1e-9)
    assert fake.t - (t0 + 1000.0) < 2.1e-5
    assert worst < 2.1e-5
    st = sched.stats()
    assert st["on_time_pct"] == 100.0 and st["missed"] == 0 and st["ticks"] == 1_000_000


def test_a_stall_skips_the_deadlines_it_overran_and_keeps_the_grid() -> None:
    fake = FakeClock()
    period = 1e-3
    sched = TickScheduler(period, clock=fake.clock, sleep=fake.sleep)
    sched.start()
    t0 = fake.t
    wakes = []
    for k in range(1, 101):
        if k in (10, 50):
            fake.t += 2.5e-3  # a stall: this wake-up is 1.5 ms late, past the next deadline
        if k == 70:
            fake.t += 1.4e-3  # a shorter one: late, but the next deadline still to come
        late = sched.wait()
        wakes.append(fake.t)
        assert late >= 0.0
        if k in (10, 50):
            assert late > 1e-3
        elif k == 70:
            assert 3e-4 < late < 1e-3
        else:  # no burst after a stall: the next wake-up is on the grid
            assert late < 2.1e-5
    # the grid is kept: wake-up 100 is grid point 102 (two deadlines skipped)
    assert fake.t == pytest.approx(t0 + 0.102, abs=2.1e-5)
    assert min(b - a for a, b in itertools.pairwise(wakes)) > 0.4 * period
    st = sched.stats()
    assert st["missed"] == 2 and st["late"] == 3 and st["ticks"] == 100
    assert st["on_time_pct"] == pytest.approx(97.0)
    assert st["late_max_us"] > 1000.0 and st["late_p50_us"] < 21.0


def test_a_slipping_clock_gives_a_full_period_after_a_late_wake_up() -> None:
    """The HIL's clock: after a wake-up 0.7 or 2.4 periods late, the next deadline is a whole
    period after that wake-up; on-time ticks keep the grid."""
    fake = FakeClock()
    period = 1e-3
    sched = TickScheduler(period, clock=fake.clock, sleep=fake.sleep, slip=True)
    sched.start()
    for k in range(1, 21):
        if k in (5, 12):
            fake.t += 1.7e-3 if k == 5 else 3.4e-3  # wake-ups 0.7 and 2.4 periods late
        late = sched.wait()
        woke = fake.t
        if k in (5, 12):
            assert late > 6e-4
            assert sched.deadline() - woke == pytest.approx(period, abs=2.1e-5)
        else:
            assert late < 2.1e-5
    st = sched.stats()
    assert st["late"] == 2 and st["missed"] == 2 and st["ticks"] == 20


@pytest.mark.parametrize("bad", [0.0, -1e-3, float("nan"), float("inf")])
def test_bad_periods_are_refused(bad) -> None:
    with pytest.raises(UsageError, match="period"):
        TickScheduler(bad)


def test_realtime_request_refuses_bad_values_and_explains_refusals(monkeypatch) -> None:
    with pytest.raises(UsageError, match=r"--rt-priority must be in 1\.\.99"):
        set_realtime(0, None)
    with pytest.raises(UsageError, match="--cpus"):
        set_realtime(None, {999})

    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    msg = set_realtime(10, {0})
    assert "SCHED_FIFO not allowed here" in msg and "CPU affinity not allowed" in msg
    assert set_realtime(None, None) == "normal scheduler"


def test_apply_realtime_says_what_was_granted_only_when_asked(monkeypatch, capsys) -> None:
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: None)
    apply_realtime(argparse.Namespace(rt_priority=None, cpus=None), "jointsense run")
    assert capsys.readouterr().out == ""
    apply_realtime(argparse.Namespace(rt_priority=None, cpus={0}), "jointsense hil")
    assert capsys.readouterr().out == "jointsense hil: pinned to CPU 0\n"


def test_the_collector_is_paused_for_a_run_and_restored_after_it() -> None:
    garbage = []
    with collector_paused():
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        cycle: list = []
        cycle.append(cycle)  # a cycle made inside the run waits for the collection after it
        garbage.append(weakref.ref(_Node(cycle)))
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert garbage[0]() is None
    with pytest.raises(RuntimeError), collector_paused():
        raise RuntimeError("a run that fails")
    assert gc.isenabled()


class _Node:
    def __init__(self, other: list) -> None:
        self.me = self
        self.other = other
