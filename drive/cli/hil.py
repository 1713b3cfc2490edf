"""``jointsense hil``: the drive-and-drivetrain simulator as its own process on a bus."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

from drive.bus import add_bus_arguments, bus_config, describe, open_bus
from drive.cli import START_TIMEOUT_MOST_S, seconds
from drive.errors import UsageError
from drive.profiles import add_drive_arguments, drive_overrides
from drive.report import EXIT_CODES
from drive.scenario import SCENARIOS, arm_demo
from drive.schedule import add_realtime_arguments, apply_realtime, check_realtime
from firmware_py.tomlconf import as_dict, dumps, from_mapping, load_toml
from hil.faults import parse
from hil.params import load_plant
from hil.presets import ARM_PRESETS, PRESETS, arm_preset, preset
from hil.server import HilDrive, HilGroup, arm_group, serve


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hil", help="run the HIL (drive + gearbox + link + human) on a bus",
                       description=__doc__)
    add_bus_arguments(p)
    add_drive_arguments(p, hil=True)
    p.add_argument("--inject", action="append", default=[], metavar="SPEC",
                   help="inject a fault: TYPE@START[:DURATION][,value=V][,rate=R][,seed=S]"
                        "[,node=N] "
                        "(repeatable; types in hil/faults.py)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--plant", metavar="FILE", help="plant parameters (TOML); default built in")
    src.add_argument("--preset", choices=sorted(PRESETS) + sorted(ARM_PRESETS),
                     help="a seed paper's joint, or arm (rdht2: two nodes, see hil/presets.py)")
    p.add_argument("--scenario", choices=sorted(SCENARIOS),
                   help="apply a scenario's plant set-up (e.g. the demo's hand)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds to serve (default: until SIGINT or SIGTERM, as a "
                        "powered drive); lockstep, the wall-clock ticks between one run's "
                        "goodbye and the next run's hello count")
    p.add_argument("--realtime", action="store_true", help="wall-clock ticks instead of lockstep")
    p.add_argument("--hold-output", action="store_true",
                   help="hold the link still, as a clamp on the bench does (the backlash step "
                        "of commissioning: jointsense commission --output-clamped)")
    p.add_argument("--node", type=int, default=1, help="drive node id (default 1)")
    p.add_argument("--nodes", metavar="N,N,...",
                   help="serve several drive nodes on the bus, each its own drive with the "
                        "same plant (independent joints), e.g. 1,2")
    add_realtime_arguments(p)
    p.add_argument("--start-timeout", type=float, default=30.0,
                   help="lockstep: seconds to wait for a controller (default 30)")
    p.add_argument("--arm", action="store_true",
                   help="--plant FILE is an arm's parameters (hil.arm.ArmParams, e.g. from "
                        "--preset rdht2 --print-plant): one drive per joint")
    p.add_argument("--print-plant", action="store_true",
                   help="print the effective plant parameters as TOML and exit")
    p.add_argument("--print-config", action="store_true",
                   help="with a preset: print the controller configuration that fits it "
                        "(TOML) and exit")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    if args.arm or args.preset in ARM_PRESETS:
        return arm_main(args)
    if args.print_config:
        if not args.preset:
            raise UsageError("--print-config needs --preset")
        sys.stdout.write(dumps(as_dict(preset(args.preset).controller_config())))
        return 0
    plant = preset(args.preset).plant_params() if args.preset else load_plant(args.plant)
    plant = replace(plant, drive=drive_overrides(args, plant.drive, ("0.5", "0.6")))
    if args.inject:
        plant = replace(plant, faults=plant.faults + tuple(parse(s) for s in args.inject))
    if args.scenario:
        plant = SCENARIOS[args.scenario]().plant_params(plant)
    if args.print_plant:
        sys.stdout.write(dumps(as_dict(plant)))
        return 0
    config = _bus(args)
    nodes = parse_nodes(args.nodes) if args.nodes is not None else [args.node]
    _check_fault_nodes(plant.faults, nodes)
    bus = open_bus(config)
    try:
        drives = [HilDrive(bus, plant, node_id=n) for n in nodes]
        for d in drives:
            d.u.hold_output = args.hold_output
        return _serve(args, config, HilGroup(bus, drives))
    finally:
        bus.shutdown()


def arm_main(args: argparse.Namespace) -> int:
    """An arm's HIL: one drive per joint (nodes 1 and 2, or ``--nodes``) on the coupled arm."""
    from hil.arm import ArmParams

    if args.preset:
        pr = arm_preset(args.preset)
        if args.print_config:
            sys.stdout.write(dumps(pr.config))
            return 0
        # the preset's demo set-up: the arm demo's contact and push
        params = pr.arm_params(arm_demo().plant if args.scenario else None)
    else:
        if not args.plant:
            raise UsageError("--arm needs --plant FILE (an arm's parameters)")
        data = load_toml(args.plant)
        single = [k for k in ("motor", "gearbox", "link", "simulation", "faults") if k in data]
        if single and "joints" not in data:
            raise UsageError(f"--arm --plant {args.plant}: a single joint's plant (it has "
                             f"'{single[0]}'); an arm's file has 'joints' (see jointsense hil "
                             "--preset rdht2 --print-plant)")
        params = from_mapping(ArmParams, data, "")
    joints = tuple(replace(p, drive=drive_overrides(args, p.drive, ("0.5", "0.6")))
                   for p in params.joints)
    if args.inject:
        joints = tuple(replace(p, faults=p.faults + tuple(parse(s) for s in args.inject))
                       for p in joints)
    params = replace(params, joints=joints)
    if args.print_plant:
        sys.stdout.write(dumps(as_dict(params)))
        return 0
    if args.hold_output:
        raise UsageError("--hold-output holds a single joint's link, not an arm")
    nodes = parse_nodes(args.nodes) if args.nodes is not None else [1, 2]
    if len(nodes) != len(params.joints):
        raise UsageError(f"--nodes: the arm has {len(params.joints)} joints")
    for p in params.joints:
        _check_fault_nodes(p.faults, nodes)
    config = _bus(args)
    bus = open_bus(config)
    try:
        return _serve(args, config, arm_group(bus, params, nodes))
    finally:
        bus.shutdown()


def _check_fault_nodes(faults: tuple, nodes: list[int]) -> None:
    """A fault for a node (``,node=N``) names one this HIL serves."""
    for f in faults:
        if f.node and f.node not in nodes:
            raise UsageError(f"fault {f.kind} is for node {f.node}, which this HIL does not "
                             f"serve (nodes {','.join(map(str, nodes))})")


def _bus(args: argparse.Namespace) -> dict:
    """The named bus, after the checks of the run's flags."""
    if args.duration is not None:
        seconds(args.duration, "--duration")
    seconds(args.start_timeout, "--start-timeout", most=START_TIMEOUT_MOST_S)
    config = bus_config(args)
    if config is None:
        raise UsageError("name a bus (-i/-c, or python-can's environment/config); "
                         "'jointsense demo' runs the HIL in-process")
    check_realtime(args.rt_priority, args.cpus)
    return config


def _serve(args: argparse.Namespace, config: dict, hil: HilGroup) -> int:
    """Serve the drives until ``--duration`` (or SIGINT or SIGTERM); the run's figures as
    JSON on stderr, also when SIGINT or SIGTERM stopped it (exit 130 or 143 then). The
    real-time priority is taken here, once the HIL is built."""
    apply_realtime(args, "jointsense hil", file=sys.stderr)
    hil.set_realtime(args.realtime)
    stats = serve(hil, args.duration, realtime=args.realtime, start_timeout=args.start_timeout)
    stats["bus"] = describe(config)  # type: ignore[assignment]
    if "controller_lost" in stats:
        print(f"jointsense hil: {stats['controller_lost']}; torque off, as the drive's "
              "watchdog does", file=sys.stderr)
    print(json.dumps(stats), file=sys.stderr)  # the last line: the run's figures
    return EXIT_CODES[stats["stopped"]] if "stopped" in stats else 0


def parse_nodes(text: str) -> list[int]:
    """``1,2`` as distinct node IDs."""
    try:
        nodes = [int(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"--nodes {text}: expected node IDs separated by commas, e.g. 1,2"
                         ) from None
    if len(set(nodes)) != len(nodes) or not all(0 <= n <= 127 for n in nodes):
        raise UsageError(f"--nodes {text}: node IDs must be distinct, in 0..127")
    return nodes
