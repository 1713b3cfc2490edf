"""In-process lockstep runner: HIL and controller on one in-process bus, N >= 1 axes.

This runner owns the clock: it alternates HIL feedback, controller step and HIL integration,
one tick at a time, so a run is bit-identical every time."""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import can

from drive import interrupt
from drive.bus import LOCKSTEP_SPIN_S, open_bus, set_spin, virtual_pair
from drive.errors import ConfigError, Terminated
from drive.loop import ControlLoop
from drive.profiles import profile_class
from drive.record import spilled_table
from drive.schedule import collector_paused
from firmware_py.config import ControllerConfig, SystemConfig
from hil.params import PlantParams
from hil.server import HilDrive, HilGroup

POST_FAULT_TICKS = 50  # ticks still recorded after a fault: the safe state being reached
DRAIN_S = 0.05  # s a lockstep controller waits for the last tick's truth from another process


@dataclass
class RunResult:
    """What a run measured; ``trace`` is the true tau_d at the HIL's internal rate (one per
    drive for a group)."""

    loop: ControlLoop
    hil: HilDrive | HilGroup
    wall_s: float
    sim_s: float
    trace: Any

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def axis_plants(plant: PlantParams | Sequence[PlantParams],
                system: SystemConfig) -> tuple[PlantParams, ...]:
    """One HIL plant per axis, emulating that axis's drive profile (``plant`` alone: the same
    plant on every axis); refused when an axis's limits do not fit its drive."""
    plants = (plant,) * system.n if isinstance(plant, PlantParams) else tuple(plant)
    if len(plants) != system.n:
        raise ConfigError(f"{len(plants)} plants for {system.n} axes")
    out = []
    for name, cfg, p in zip(system.names, system.axes, plants, strict=True):
        where = f"axis '{name}': " if system.n > 1 else ""
        p = replace(p, drive=replace(p.drive, profile=cfg.drive.profile))
        if cfg.limits.current > p.motor.current_limit:
            raise ConfigError(f"{where}limits.current {cfg.limits.current:g} A is above the "
                              f"drive's own limit {p.motor.current_limit:g} A "
                              "(motor.current_limit)")
        if abs(cfg.loop.rate_hz - p.simulation.loop_hz) > 1e-9:
            raise ConfigError(f"{where}loop.rate_hz {cfg.loop.rate_hz:g} differs from the "
                              f"drive's simulation.loop_hz {p.simulation.loop_hz:g}")
        out.append(p)
    return tuple(out)


def make_hil(bus: can.BusABC, plants: Sequence[PlantParams], system: SystemConfig,
             trace: bool = False) -> HilDrive | HilGroup:
    """The HIL of independent joints: one drive, or a group of one drive per axis."""
    drives = [HilDrive(bus, p, c.loop.node_id, trace=trace)
              for p, c in zip(plants, system.axes, strict=True)]
    return drives[0] if len(drives) == 1 else HilGroup(bus, drives)


def run_in_process(plant: PlantParams | Sequence[PlantParams],
                   cfg: ControllerConfig | SystemConfig, scenario: Any,
                   out_dir: Path | None = None, trace: bool = False,
                   hil: Callable[[can.BusABC], HilGroup] | None = None,
                   scratch: bool = False) -> RunResult:
    """Run ``scenario`` in lockstep; records go to ``out_dir`` when given (``scratch``: only
    the signals, spilled for ``run_signals``). ``plant``: one per axis (or one for all);
    ``hil`` builds a coupled HIL (an arm) on the HIL's bus instead."""
    system = cfg if isinstance(cfg, SystemConfig) else SystemConfig(base=cfg)
    plants = axis_plants(plant, system)
    n_ticks = round(scenario.duration_s * plants[0].simulation.loop_hz)
    ctl_bus, hil_bus = virtual_pair()
    ticks = 0
    try:
        sim = hil(hil_bus) if hil is not None else make_hil(hil_bus, plants, system, trace)
        loop = ControlLoop(ctl_bus, system, scenario, out_dir, scratch=scratch)
        loop.set_check_rates(False)  # lockstep: the wall clock means nothing
        truth = getattr(sim, "truth", None) if loop.signals is not None else None
        t0 = time.perf_counter()
        with collector_paused(collect=False):  # lockstep: no pause to keep out of a tick
            try:
                loop.hello()
                sim.poll(0.0)
                for ticks in range(1, n_ticks + 1):  # noqa: B007 - ticks is the count run
                    sim.publish()
                    if sim.expects_command:
                        if not loop.service(0.0):
                            loop.missed()
                        elif truth is not None and loop.signals is not None:
                            loop.signals.extra_truth(truth())  # an arm's force, this row
                    sim.poll(0.0)
                    sim.advance()
                    if loop.faulted and loop.k - loop.stats.fault_tick >= POST_FAULT_TICKS:
                        break
                loop.drain()
            except KeyboardInterrupt as exc:
                loop.stopped = interrupt.stop_name(exc)
            finally:
                with contextlib.suppress(can.CanError):
                    loop.goodbye()
                loop.close()
                wall = time.perf_counter() - t0
    finally:
        ctl_bus.shutdown()
        hil_bus.shutdown()
    return RunResult(loop=loop, hil=sim, wall_s=wall, sim_s=ticks / plants[0].simulation.loop_hz,
                     trace=sim.trace)


def run_signals(plant: PlantParams | Sequence[PlantParams],
                cfg: ControllerConfig | SystemConfig, scenario: Any, trace: bool = False,
                hil: Callable[[can.BusABC], HilGroup] | None = None) -> tuple[RunResult, Any]:
    """A lockstep run whose signals a tool reads and throws away: (the result, the signals
    as a numpy record array with ``signals.csv``'s columns); no CSV or bus log is written.
    A run stopped by Ctrl-C or SIGTERM raises it again (``unless_stopped``)."""
    with tempfile.TemporaryDirectory(prefix="jointsense-run-") as d:
        res = run_in_process(plant, cfg, scenario, Path(d), trace=trace, hil=hil, scratch=True)
        return unless_stopped(res), spilled_table(Path(d) / "signals.csv")


def unless_stopped(res: RunResult) -> RunResult:
    """``res``, or the interrupt that stopped the run raised again. A run ends cleanly at
    Ctrl-C or SIGTERM, records kept; a tool that makes many runs must then stop too, not
    judge the stopped run and go on to the next one."""
    if res.loop.stopped:
        raise Terminated() if res.loop.stopped == "SIGTERM" else KeyboardInterrupt()
    return res


def run_controller_on_bus(bus_config: dict, cfg: ControllerConfig | SystemConfig,
                          scenario: Any,
                          out_dir: Path | None, start_timeout: float = 10.0,
                          tick_timeout: float = 1.0,
                          lockstep: bool = False,
                          on_start: Callable[[], None] | None = None
                          ) -> tuple[ControlLoop, float]:
    """The controller side alone on a named bus (a separate HIL or a real drive).

    The drive owns the clock, or, for a host-clocked profile (mit) on a real bus, the loop's
    tick scheduler does; ``lockstep`` says the peer is a lockstep HIL. The loop ends after
    ``scenario.duration_s`` of ticks; feedback that stops for ``loop.feedback_timeout_ms``
    (``tick_timeout`` in lockstep, where the wall clock is not the drive's) is a fault, and
    a fault ends it ``POST_FAULT_TICKS`` later. Torque goes off and records are closed on
    every exit, Ctrl-C and SIGTERM included. ``on_start`` runs once the loop is built, before
    the handshake (a real-time priority is applied there, not during the build)."""
    system = cfg if isinstance(cfg, SystemConfig) else SystemConfig(base=cfg)
    n_ticks = round(scenario.duration_s * system.rate_hz)
    bus = open_bus(bus_config)
    if lockstep:
        set_spin(bus, LOCKSTEP_SPIN_S)  # the HIL answers within its tick's integration
    wall = 0.0
    try:
        scheduler = None
        if not lockstep and any(profile_class(c.drive.profile).clock == "host"
                                for c in system.axes):
            from drive.schedule import TickScheduler

            scheduler = TickScheduler(1.0 / system.rate_hz)
        loop = ControlLoop(bus, system, scenario, out_dir, scheduler=scheduler)
        loop.set_check_rates(not lockstep)
        if on_start is not None:
            on_start()
        timeout = tick_timeout if lockstep else min(
            c.loop.feedback_timeout_ms for c in system.axes) / 1e3
        t0 = time.perf_counter()
        with collector_paused():
            try:
                loop.handshake(start_timeout)
                if scheduler is not None:
                    scheduler.start()
                t0 = time.perf_counter()
                while loop.stats.ticks + loop.stats.lost_ticks < n_ticks:  # the drive's ticks
                    if not loop.service(timeout):
                        if not loop.faulted:
                            loop.lost(timeout)
                        break
                    if loop.faulted and loop.k - loop.stats.fault_tick >= POST_FAULT_TICKS:
                        break
                wall = time.perf_counter() - t0
                loop.drain(DRAIN_S if lockstep else 0.0)  # the last tick's truth, when it lags
            except KeyboardInterrupt as exc:
                loop.stopped = interrupt.stop_name(exc)
            finally:
                wall = wall or time.perf_counter() - t0
                with contextlib.suppress(can.CanError):
                    loop.goodbye()  # torque off on every exit
                loop.close()
    finally:
        bus.shutdown()
    return loop, wall
