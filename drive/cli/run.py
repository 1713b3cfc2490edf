"""``jointsense run``: the controller alone on a named bus, against a HIL or a real drive."""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

from drive.bus import add_bus_arguments, bus_config, describe
from drive.cli import START_TIMEOUT_MOST_S, out_dir, seconds
from drive.cli.demo import finish
from drive.errors import UsageError
from drive.profiles import add_drive_arguments, drive_overrides
from drive.scenario import SCENARIOS, ArmScenario, Scenario, arm_demo, hold
from drive.schedule import add_realtime_arguments, apply_realtime, check_realtime
from drive.sim import run_controller_on_bus
from firmware_py.config import SystemConfig, load_system
from firmware_py.controllers.opspace import OpSpaceConfig, reach


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the controller loop on a bus", description=__doc__)
    add_bus_arguments(p)
    add_drive_arguments(p)
    p.add_argument("--lockstep", action="store_true",
                   help="the drive is a lockstep HIL: a host-clocked profile (mit) then sends "
                        "each command as soon as it is computed instead of on the wall clock")
    p.add_argument("--config", metavar="FILE", help="controller parameters (TOML)")
    p.add_argument("--out", type=Path, default=Path("jointsense-out"), help="output folder")
    p.add_argument("--scenario", choices=sorted(SCENARIOS), help="a named scenario")
    p.add_argument("--position", type=float,
                   help="hold scenario: target link angle in deg (default 30)")
    p.add_argument("--xy", type=float, nargs=2, metavar=("X", "Y"),
                   help="an arm (controller.kind = 'opspace'): hold the end effector at X Y "
                        "in m (or --scenario demo, the arm demo's circle)")
    p.add_argument("--duration", type=float, default=5.0,
                   help="hold scenario: seconds (default 5); a named scenario has its own")
    p.add_argument("--start-timeout", type=float, default=1.0,
                   help="seconds to wait for the drive's first feedback (default 1)")
    add_realtime_arguments(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    system = load_system(args.config)
    system = replace(system, axes=tuple(
        replace(c, drive=drive_overrides(args, c.drive, ("0.5", "0.6"))) for c in system.axes))
    seconds(args.duration, "--duration")
    seconds(args.start_timeout, "--start-timeout", most=START_TIMEOUT_MOST_S)
    scenario = arm_scenario(args, system) if system.opspace_kind else joint_scenario(args)
    config = bus_config(args)
    if config is None:
        raise UsageError("name a bus (-i socketcan -c can0, or python-can's environment/config)")
    out = out_dir(args.out)
    check_realtime(args.rt_priority, args.cpus)
    loop, wall = run_controller_on_bus(  # real-time scheduling once the loop is built
        config, system, scenario, out, args.start_timeout, lockstep=args.lockstep,
        on_start=lambda: apply_realtime(args, "jointsense run"))
    missed = trips = 0
    for a in loop.axes:
        st = a.client.profile.status
        missed += st.missed_commands  # as the drive counted them in this session
        trips += 1 if st.errors & 1 and a.client.profile.name == "jointsense" else 0
    return finish(out, loop, scenario, wall, missed, describe(config), "drive clock", trips)


def joint_scenario(args: argparse.Namespace) -> Scenario:
    """A joint's set points: the named scenario, or a hold at ``--position`` (30 deg)."""
    if args.xy is not None:
        raise UsageError("--xy is an arm's end-effector point (controller.kind = 'opspace'); "
                         "a joint holds --position DEG")
    position = 30.0 if args.position is None else args.position
    if not math.isfinite(position):
        raise UsageError("--position must be a finite angle in deg")
    return SCENARIOS[args.scenario]() if args.scenario else hold(args.duration, position)


def arm_scenario(args: argparse.Namespace, system: SystemConfig) -> ArmScenario:
    """An arm's Cartesian set points: the arm demo's circle (``--scenario demo``) or a hold of
    the end effector at ``--xy``; refused where the arm cannot reach them (never clamped)."""
    if args.position is not None:
        raise UsageError("--position is a joint's angle; an arm holds its end effector at "
                         "--xy X Y (m)")
    if args.scenario and args.xy is not None:
        raise UsageError("--xy holds a point; --scenario demo traces the arm demo's circle: "
                         "give one of them")
    if not args.scenario and args.xy is None:
        raise UsageError("controller.kind = 'opspace' takes Cartesian set points: give --xy X Y "
                         "(m) to hold the end effector there, or --scenario demo")
    scenario = arm_demo() if args.scenario else ArmScenario(
        name="hold", duration_s=args.duration, centre=(args.xy[0], args.xy[1]))
    lo, hi = reach(OpSpaceConfig.from_table(system.opspace).geometry)
    r = math.hypot(*scenario.centre)
    if not (math.isfinite(r) and lo <= r - scenario.radius and r + scenario.radius <= hi):
        what = "--xy {:g} {:g}".format(*args.xy) if args.xy else "the arm demo's circle"
        raise UsageError(f"{what}: this arm reaches {lo:.3g} to {hi:.3g} m from its base")
    return scenario
