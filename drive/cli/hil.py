"""``jointsense hil``: the drive-and-drivetrain simulator as its own process on a bus."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

from drive.bus import add_bus_arguments, bus_config, describe, open_bus
from drive.errors import UsageError
from drive.profiles import add_drive_arguments, drive_overrides
from drive.scenario import SCENARIOS
from drive.schedule import add_realtime_arguments, realtime_request
from firmware_py.tomlconf import as_dict, dumps
from hil.faults import parse
from hil.params import load_plant
from hil.presets import PRESETS, preset
from hil.server import HilDrive, HilGroup, serve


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
    src.add_argument("--preset", choices=sorted(PRESETS),
                     help="a seed paper's joint (see hil/presets.py)")
    p.add_argument("--scenario", choices=sorted(SCENARIOS),
                   help="apply a scenario's plant set-up (e.g. the demo's hand)")
    p.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    p.add_argument("--realtime", action="store_true", help="wall-clock ticks instead of lockstep")
    p.add_argument("--node", type=int, default=1, help="drive node id (default 1)")
    p.add_argument("--nodes", metavar="N,N,...",
                   help="serve several drive nodes on the bus, each its own drive with the "
                        "same plant (independent joints), e.g. 1,2")
    add_realtime_arguments(p)
    p.add_argument("--start-timeout", type=float, default=30.0,
                   help="lockstep: seconds to wait for a controller (default 30)")
    p.add_argument("--print-plant", action="store_true",
                   help="print the effective plant parameters as TOML and exit")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    plant = preset(args.preset).plant_params() if args.preset else load_plant(args.plant)
    plant = replace(plant, drive=drive_overrides(args, plant.drive, ("0.5", "0.6")))
    if args.inject:
        plant = replace(plant, faults=plant.faults + tuple(parse(s) for s in args.inject))
    if args.scenario:
        plant = SCENARIOS[args.scenario]().plant_params(plant)
    if args.print_plant:
        sys.stdout.write(dumps(as_dict(plant)))
        return 0
    if args.duration <= 0:
        raise UsageError("--duration must be > 0")
    config = bus_config(args)
    if config is None:
        raise UsageError("name a bus (-i/-c, or python-can's environment/config); "
                         "'jointsense demo' runs the HIL in-process")
    if args.rt_priority is not None or args.cpus is not None:
        print(f"jointsense hil: {realtime_request(args)}", file=sys.stderr)
    nodes = parse_nodes(args.nodes) if args.nodes else [args.node]
    bus = open_bus(config)
    try:
        hil = HilGroup(bus, [HilDrive(bus, plant, node_id=n) for n in nodes])
        hil.set_realtime(args.realtime)
        stats = serve(hil, args.duration, realtime=args.realtime, start_timeout=args.start_timeout)
    finally:
        bus.shutdown()
    stats["bus"] = describe(config)  # type: ignore[assignment]
    print(json.dumps(stats), file=sys.stderr)
    return 0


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
