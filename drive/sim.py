"""In-process lockstep runner: HIL and controller on one python-can ``virtual`` bus.

This runner owns the clock: it alternates HIL feedback, controller step and HIL integration,
one tick at a time, so a run is bit-identical every time."""

from __future__ import annotations

import contextlib
import time
from array import array
from dataclasses import dataclass, replace
from pathlib import Path

import can

from drive.bus import open_bus, virtual_pair
from drive.errors import ConfigError, Terminated
from drive.loop import ControlLoop
from drive.profiles import profile_class
from drive.scenario import Scenario
from firmware_py.config import ControllerConfig
from hil.params import PlantParams
from hil.server import HilDrive

POST_FAULT_TICKS = 50  # ticks still recorded after a fault: the safe state being reached


@dataclass
class RunResult:
    """What a run measured; ``trace`` is the true tau_d at the HIL's internal rate."""

    loop: ControlLoop
    hil: HilDrive
    wall_s: float
    sim_s: float
    trace: array | None

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def run_in_process(plant: PlantParams, cfg: ControllerConfig, scenario: Scenario,
                   out_dir: Path | None = None, trace: bool = False) -> RunResult:
    """Run ``scenario`` in lockstep; records go to ``out_dir`` when given."""
    n_ticks = round(scenario.duration_s * plant.simulation.loop_hz)
    plant = replace(plant, drive=replace(plant.drive, profile=cfg.drive.profile))
    if cfg.limits.current > plant.motor.current_limit:
        raise ConfigError(f"limits.current {cfg.limits.current:g} A is above the drive's own "
                          f"limit {plant.motor.current_limit:g} A (motor.current_limit)")
    if abs(cfg.loop.rate_hz - plant.simulation.loop_hz) > 1e-9:
        raise ConfigError(f"loop.rate_hz {cfg.loop.rate_hz:g} differs from the drive's "
                          f"simulation.loop_hz {plant.simulation.loop_hz:g}")
    ctl_bus, hil_bus = virtual_pair()
    ticks = 0
    try:
        hil = HilDrive(hil_bus, plant, cfg.loop.node_id, trace=trace)
        loop = ControlLoop(ctl_bus, cfg, scenario, out_dir)
        loop.set_check_rates(False)  # lockstep: the wall clock means nothing
        t0 = time.perf_counter()
        try:
            loop.hello()
            hil.poll(0.0)
            for ticks in range(1, n_ticks + 1):  # noqa: B007 - ticks is the count run
                hil.publish()
                if hil.expects_command and not loop.service(0.0):
                    loop.missed()
                hil.poll(0.0)
                hil.advance()
                if loop.faulted and loop.k - loop.stats.fault_tick >= POST_FAULT_TICKS:
                    break
            loop.drain()
        except KeyboardInterrupt as exc:
            loop.stopped = stop_name(exc)
        finally:
            with contextlib.suppress(can.CanError):
                loop.goodbye()
            loop.close()
        wall = time.perf_counter() - t0
    finally:
        ctl_bus.shutdown()
        hil_bus.shutdown()
    return RunResult(loop=loop, hil=hil, wall_s=wall, sim_s=ticks / plant.simulation.loop_hz,
                     trace=hil.trace)


def run_controller_on_bus(bus_config: dict, cfg: ControllerConfig, scenario: Scenario,
                          out_dir: Path | None, start_timeout: float = 10.0,
                          tick_timeout: float = 1.0,
                          lockstep: bool = False) -> tuple[ControlLoop, float]:
    """The controller side alone on a named bus (a separate HIL or a real drive).

    The drive owns the clock, or, for a host-clocked profile (mit) on a real bus, the loop's
    tick scheduler does; ``lockstep`` says the peer is a lockstep HIL. The loop ends after
    ``scenario.duration_s`` of ticks; feedback that stops for ``loop.feedback_timeout_ms``
    (``tick_timeout`` in lockstep, where the wall clock is not the drive's) is a fault, and
    a fault ends it ``POST_FAULT_TICKS`` later. Torque goes off and records are closed on
    every exit, Ctrl-C and SIGTERM included."""
    n_ticks = round(scenario.duration_s * cfg.loop.rate_hz)
    bus = open_bus(bus_config)
    wall = 0.0
    try:
        scheduler = None
        if not lockstep and profile_class(cfg.drive.profile).clock == "host":
            from drive.schedule import TickScheduler

            scheduler = TickScheduler(1.0 / cfg.loop.rate_hz)
        loop = ControlLoop(bus, cfg, scenario, out_dir, scheduler=scheduler)
        loop.set_check_rates(not lockstep)
        timeout = tick_timeout if lockstep else loop.cfg.loop.feedback_timeout_ms / 1e3
        t0 = time.perf_counter()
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
            loop.drain()
        except KeyboardInterrupt as exc:
            loop.stopped = stop_name(exc)
        finally:
            wall = time.perf_counter() - t0
            with contextlib.suppress(can.CanError):
                loop.goodbye()  # torque off on every exit
            loop.close()
    finally:
        bus.shutdown()
    return loop, wall


def stop_name(exc: BaseException) -> str:
    """SIGTERM or SIGINT, from the interrupt that stopped a run."""
    return "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"
