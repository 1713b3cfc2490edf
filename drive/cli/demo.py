"""``jointsense demo``: move to 30 deg, hold, a hand strikes the link, release; report."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from drive import interrupt
from drive.bus import add_bus_arguments, bus_argv, bus_config, describe
from drive.cli import out_dir
from drive.errors import BusError, UsageError
from drive.loop import ControlLoop
from drive.profiles import add_drive_arguments, drive_overrides
from drive.report import EXIT_CODES, Plotter, print_report, summarise, write_report
from drive.scenario import arm_demo, demo
from drive.schedule import (
    add_realtime_arguments,
    check_realtime,
    realtime_flags,
    set_realtime,
    split_cpus,
)
from drive.sim import run_controller_on_bus, run_in_process
from firmware_py.config import ControllerConfig, SystemConfig, load_system, system_from_mapping
from firmware_py.controllers import sensors_missing
from firmware_py.errors import ConfigError
from firmware_py.tomlconf import as_dict, dumps
from hil.params import PlantParams, load_plant
from hil.presets import ARM_PRESETS, PRESETS, arm_preset, preset
from hil.server import HilDrive, HilGroup, arm_group

REALTIME_TAIL_S = 0.2  # s the HIL outlasts the controller in real time
# a run beside a HIL process: loop, wall s, missed, clock, watchdog trips, HIL timing
ProcessRun = tuple[ControlLoop, float, int, str, int, dict | None]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the 5 s demo: move, hold, hand impact, release",
                       description=__doc__)
    add_bus_arguments(p)
    add_drive_arguments(p)
    p.add_argument("--out", type=Path, default=Path("jointsense-out"),
                   help="output folder (default ./jointsense-out)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--plant", metavar="FILE", help="HIL plant parameters (TOML)")
    src.add_argument("--preset", choices=sorted(PRESETS) + sorted(ARM_PRESETS),
                     help="a seed paper's joint (or arm: rdht2) and its controller (see "
                          "hil/presets.py)")
    p.add_argument("--config", metavar="FILE",
                   help="controller parameters (TOML); default built in or the preset's")
    p.add_argument("--realtime", action="store_true",
                   help="with a named bus: the HIL ticks on the wall clock")
    add_realtime_arguments(p)
    p.set_defaults(func=main)


def with_drive(args: argparse.Namespace, cfg: ControllerConfig,
               plant: PlantParams) -> tuple[ControllerConfig, PlantParams]:
    """The controller's drive profile from the flags, and the HIL emulating that same drive."""
    d = drive_overrides(args, cfg.drive, ("0.5", "0.6"))
    emu = replace(plant.drive, profile=d.profile, actuator=d.actuator, gear=d.gear,
                  host_id=d.host_id, firmware=plant.drive.firmware if d.firmware == "auto"
                  else d.firmware)
    # the HIL's ODrive has its watchdog set (the step a user does on a real drive)
    d = replace(d, watchdog_confirmed=d.watchdog_confirmed or emu.watchdog)
    return replace(cfg, drive=d), replace(plant, drive=emu)


def main(args: argparse.Namespace) -> int:
    if args.preset in ARM_PRESETS:
        return arm_main(args)
    chosen = preset(args.preset) if args.preset else None
    system = (SystemConfig(base=chosen.controller_config()) if chosen and not args.config
              else load_system(args.config))
    if system.opspace_kind:
        raise ConfigError("controller.kind = 'opspace' drives an arm: run it with an arm "
                          "preset (--preset rdht2)")
    scenario = demo()
    base_plant = scenario.plant_params(chosen.plant_params() if chosen
                                       else load_plant(args.plant))
    cfgs, plants = [], []
    for c in system.axes:
        c, p = with_drive(args, c, base_plant)
        missing = sensors_missing(c, p.torque_sensor.present, p.link.load_encoder)
        if missing:
            raise ConfigError(missing)
        cfgs.append(c)
        plants.append(p)
    system = replace(system, axes=tuple(cfgs))
    out, config, (rt, start) = outputs_and_bus(args)
    timing = None
    with Plotter(ahead=not args.realtime) as plotter:
        if config is None:
            start()
            result = run_in_process(plants, system, scenario, out)
            loop, wall, clock = result.loop, result.wall_s, "lockstep"
            missed, trips = hil_counts(result.hil)
        else:
            loop, wall, missed, clock, trips, timing = run_with_hil_process(
                config, plants, system, scenario, out, args.realtime, rt, start)
        return finish(out, loop, scenario, wall, missed, describe(config), clock, trips,
                      timing, plotter)


def arm_main(args: argparse.Namespace) -> int:
    """The arm demo (``arm_demo``): a Cartesian circle, a hand pushes the end effector."""
    pr = arm_preset(args.preset)
    scenario = arm_demo()
    system = load_system(args.config) if args.config else system_from_mapping(pr.config)
    if not system.opspace_kind or system.n != 2:
        raise ConfigError(f"--preset {args.preset} needs two [[axis]] tables and "
                          "controller.kind = 'opspace'")
    params = pr.arm_params(scenario.plant)
    axes = [with_drive(args, c, p) for c, p in zip(system.axes, params.joints, strict=True)]
    for c, p in axes:
        missing = sensors_missing(c, p.torque_sensor.present, p.link.load_encoder)
        if missing:
            raise ConfigError(missing)
    system = replace(system, axes=tuple(c for c, _ in axes))
    params = replace(params, joints=tuple(p for _, p in axes))
    nodes = [c.loop.node_id for c in system.axes]
    out, config, (rt, start) = outputs_and_bus(args)
    timing = None
    with Plotter(ahead=not args.realtime) as plotter:
        if config is None:
            start()
            result = run_in_process(params.joints, system, scenario, out,
                                    hil=lambda bus: arm_group(bus, params, nodes))
            loop, wall, clock = result.loop, result.wall_s, "lockstep"
            missed, trips = hil_counts(result.hil)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                plant_file = Path(tmp) / "arm.toml"
                plant_file.write_text(dumps(as_dict(params)))
                hil_s = scenario.duration_s + (REALTIME_TAIL_S if args.realtime else 0.0)
                cmd = hil_command(config, plant_file, hil_s, args.realtime, nodes,
                                  ["--arm", *rt])
                loop, wall, missed, clock, trips, timing = _with_process(
                    cmd, config, system, scenario, out, args.realtime, start)
        return finish(out, loop, scenario, wall, missed, describe(config), clock, trips,
                      timing, plotter)


def outputs_and_bus(args: argparse.Namespace
                    ) -> tuple[Path, dict | None, tuple[list[str], Callable[[], None]]]:
    """The output folder, the named bus (None: in-process), and the HIL process's real-time
    flags with the controller's own (``realtime_split``)."""
    out = out_dir(args.out)
    config = bus_config(args)
    if config is not None and config.get("interface") == "virtual":
        raise UsageError("-i virtual is a bus within one process, and the demo's HIL is "
                         "another: omit -i for the in-process demo, or name a bus between "
                         "processes (udp_multicast, socketcan)")
    if config is None and args.realtime:
        raise UsageError("--realtime needs a named bus: the in-process demo runs in lockstep")
    return out, config, realtime_split(args)


def realtime_split(args: argparse.Namespace) -> tuple[list[str], Callable[[], None]]:
    """``--rt-priority``/``--cpus``: the HIL process's flags, and what applies the
    controller's (run it once the controller is built, after the HIL process has started: a
    process that builds or starts a child under SCHED_FIFO spends the kernel's real-time
    budget, and the throttle that follows stalled the run's first ticks by some 30 ms). With
    a priority and no ``--cpus``, on two CPUs or more, the controller takes the first CPU and
    the HIL the last (both spin or wake at every tick)."""
    if args.rt_priority is None and args.cpus is None:
        return [], lambda: None
    cpus = hil_cpus = args.cpus
    if cpus is None and (split := split_cpus()) is not None:
        cpus, hil_cpus = split
    check_realtime(args.rt_priority, cpus)  # a bad value is refused before anything starts

    def start() -> None:
        print(f"jointsense demo: controller: {set_realtime(args.rt_priority, cpus)}")

    return realtime_flags(args.rt_priority, hil_cpus), start


def hil_counts(hil: HilDrive | HilGroup) -> tuple[int, int]:
    """(missed commands, watchdog trips) of an in-process HIL, over every drive."""
    drives = hil.drives if isinstance(hil, HilGroup) else (hil,)
    return (sum(d.status.missed for d in drives), sum(d.status.watchdog_trips for d in drives))


def finish(out: Path, loop: ControlLoop, scenario: Any, wall: float, missed: int, bus: str,
           clock: str, trips: int, timing: dict | None = None,
           plotter: Plotter | None = None) -> int:
    """Write the report and the plots (one per axis), print the summary; the exit code. A
    Ctrl-C or SIGTERM meanwhile waits until all of it is out, then stops (exit 130 or 143)."""
    try:
        with interrupt.atomic():
            report = summarise(loop, scenario, wall, missed, bus, clock, watchdog_trips=trips,
                               timing=timing)
            write_report(out, report)
            jobs = [(out / "signals.csv",
                     out / ("plot.png" if loop.n == 1 else f"plot_{a.name}.png"),
                     a.cfg.model.ratio, "" if loop.n == 1 else f"{a.name}_")
                    for a in loop.axes] if loop.stats.ticks else []
            plots = [job[1].name for job in (plotter or Plotter(ahead=False)).plot(jobs)]
            print_report(report)
            print(f"wrote {out}/" + ", ".join(["signals.csv", "bus.log", "report.json",
                                               *plots]), flush=True)
    except KeyboardInterrupt as exc:
        name = interrupt.stop_name(exc)
        print(f"stopped by {name} once the records, the report and the plots were out",
              file=sys.stderr)
        return EXIT_CODES[name]
    return int(report["exit_code"])


def hil_command(config: dict, plant_file: Path, duration: float, realtime: bool,
                nodes: Sequence[int], extra: list[str] | None = None) -> list[str]:
    """The ``jointsense hil`` command line for the same bus."""
    cmd = [sys.executable, "-m", "drive.cli", "hil", *bus_argv(config),
           "--plant", str(plant_file), "--duration", str(duration)]
    cmd += (["--node", str(nodes[0])] if len(nodes) == 1
            else ["--nodes", ",".join(map(str, nodes))])
    return cmd + (["--realtime"] if realtime else []) + (extra or [])


def run_with_hil_process(config: dict, plants: Sequence[PlantParams], system: SystemConfig,
                         scenario: Any, out: Path, realtime: bool,
                         extra: list[str] | None = None,
                         start: Callable[[], None] | None = None) -> ProcessRun:
    """Start ``jointsense hil`` as a separate process on the bus, then run the controller.

    The HIL process serves one plant on every node; a run the controller ended early (a
    fault, SIGINT, SIGTERM) stops the HIL too."""
    if any(p != plants[0] for p in plants):
        raise UsageError("across processes every axis's plant and drive profile must be the "
                         "same (the HIL process serves one plant on every node)")
    with tempfile.TemporaryDirectory() as tmp:
        plant_file = Path(tmp) / "plant.toml"
        plant_file.write_text(dumps(as_dict(plants[0])))
        hil_s = scenario.duration_s + (REALTIME_TAIL_S if realtime else 0.0)
        cmd = hil_command(config, plant_file, hil_s, realtime,
                          [c.loop.node_id for c in system.axes], extra)
        return _with_process(cmd, config, system, scenario, out, realtime, start)


def _with_process(cmd: list[str], config: dict, system: SystemConfig, scenario: Any,
                  out: Path, realtime: bool,
                  start: Callable[[], None] | None = None) -> ProcessRun:
    """Run the controller on the bus while the HIL process ``cmd`` serves it; ``start``
    runs once the controller is built (``realtime_split``)."""
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    err: str | None = None
    try:
        loop, wall = run_controller_on_bus(config, system, scenario, out, lockstep=not realtime,
                                           on_start=start)
        if not (loop.faulted or loop.stopped):
            _, err = proc.communicate(timeout=30)
    finally:
        if err is None:  # the run ended early: the HIL's figures so far are kept
            if proc.poll() is None:
                proc.terminate()
            try:
                _, err = proc.communicate(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                _, err = proc.communicate()
    err = err or ""
    last = err.strip().splitlines()[-1] if err.strip() else ""
    if not (loop.faulted or loop.stopped) and proc.returncode != 0:
        raise BusError(f"the HIL process failed: {last or f'exit {proc.returncode}'}")
    try:
        stats = json.loads(last) if last.startswith("{") else {}
    except ValueError:
        stats = {}
    clock = "real time" if realtime else "lockstep"
    return (loop, wall, int(stats.get("missed", 0)), f"{clock}, HIL in a separate process",
            int(stats.get("watchdog_trips", 0)), stats.get("timing"))
