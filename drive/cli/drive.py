"""``jointsense drive``: find the drives on a bus, watch them, enable, disable, clear, stop.

``probe`` and ``monitor`` only listen (``probe`` may ask an ODrive for its version, which moves
nothing). ``monitor --log FILE`` decodes a recorded ``bus.log`` with the same code.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import can

from drive import interrupt
from drive.bus import add_bus_arguments, bus_config, open_bus, receive
from drive.cli import START_TIMEOUT_MOST_S, seconds
from drive.errors import BusError, UsageError
from drive.profiles import (
    PROFILES,
    add_drive_arguments,
    drive_overrides,
    for_profile,
    make_profile,
    profile_class,
)
from firmware_py.config import load_config

REQUESTS = {"enable": "enable", "disable": "disable", "clear-errors": "clear_errors",
            "estop": "estop"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("drive", help="probe, monitor and switch the drives on a bus",
                       description=__doc__)
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    probe = actions.add_parser("probe", help="list the drives on the bus (no motion)")
    add_bus_arguments(probe)
    probe.add_argument("--seconds", type=float, default=1.0, help="listen this long (1)")
    probe.add_argument("--json", action="store_true", help="print JSON")
    probe.set_defaults(func=run_probe)
    mon = actions.add_parser("monitor", help="live view of every drive (or decode a bus.log)")
    add_bus_arguments(mon)
    mon.add_argument("--drive", choices=sorted(PROFILES), help="decode only this profile "
                     "(needed for mit, which has no heartbeat)")
    mon.add_argument("--log", type=Path, metavar="FILE", help="decode a recorded bus.log")
    mon.add_argument("--seconds", type=float, default=math.inf,
                     help="stop after this long (default: until Ctrl-C)")
    mon.add_argument("--json", action="store_true", help="print the final state as JSON")
    mon.set_defaults(func=run_monitor)
    for name in REQUESTS:
        a = actions.add_parser(name, help=f"{name} one drive, and read its state back")
        add_bus_arguments(a)
        add_drive_arguments(a)
        a.add_argument("--node", type=int, help="node id (default: the config's)")
        a.add_argument("--config", metavar="FILE", help="controller TOML file")
        a.add_argument("--timeout", type=float, default=1.0,
                       help="seconds to wait for the drive's answer (1)")
        a.set_defaults(func=run_switch, request=REQUESTS[name])


def _bus(args: argparse.Namespace) -> can.BusABC:
    config = bus_config(args)
    if config is None:
        raise UsageError("name a bus (-i socketcan -c can0, or python-can's environment)")
    return open_bus(config)


def _listen(bus: can.BusABC, view, duration: float) -> None:
    deadline = time.monotonic() + duration
    while (left := deadline - time.monotonic()) > 0:
        msg, bad = receive(bus, min(left, 0.1))
        view.unreadable += bad
        if msg is not None:
            view.feed(msg)


def run_probe(args: argparse.Namespace) -> int:
    from drive.tools.inspect import BusView, table

    listen_s = seconds(args.seconds, "--seconds")
    bus = _bus(args)
    try:
        view = BusView()
        _listen(bus, view, listen_s / 2)
        for v in list(view.nodes.values()):  # ask each ODrive for its version (0.6 answers)
            if v.profile.name == "odrive":
                bus.send(v.profile.request("Get_Version"))
        _listen(bus, view, listen_s / 2)
    finally:
        bus.shutdown()
    rows = view.rows()
    if args.json:
        print(json.dumps({"nodes": rows, "unknown_frames": view.unknown,
                          "malformed_frames": view.malformed,
                          "unreadable_datagrams": view.unreadable,
                          "remote_requests": view.requests}, indent=2))
    else:
        from rich.console import Console

        Console().print(table(rows, "drives on the bus"))
        print(f"{len(rows)} drive(s); {view.unknown} frame(s) of no known drive, "
              f"{view.malformed} malformed, {view.unreadable} unreadable, {view.requests} "
              "remote request(s); MIT actuators send nothing unprompted and are not listed")
    return 0


def run_monitor(args: argparse.Namespace) -> int:
    from drive.tools.inspect import BusView, table

    view = BusView(profile=args.drive)
    stopped = ""
    live_view = False
    if args.log is not None:
        if not args.log.is_file():
            raise UsageError(f"--log {args.log}: " + ("is a folder, not a bus log"
                                                      if args.log.is_dir() else "no such file"))
        read = 0

        def counted(reader: Any) -> Any:
            nonlocal read
            for msg in reader:
                yield msg
                read += 1

        try:
            view.feed_all(counted(can.LogReader(str(args.log))))
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            where = f" after frame {read}" if read else ""
            raise UsageError(f"cannot read {args.log}{where}: not a frame python-can's "
                             f"log readers take ({exc})") from None
    else:
        listen_s = seconds(args.seconds, "--seconds", forever=True)
        live_view = not args.json and math.isinf(listen_s)
        bus = _bus(args)
        try:
            if not live_view:
                _listen(bus, view, listen_s)
            else:
                from rich.live import Live

                with Live(table([]), refresh_per_second=5) as live:
                    while True:
                        _listen(bus, view, 0.2)
                        live.update(table(view.rows(), "jointsense drive monitor"))
        except KeyboardInterrupt as exc:  # what was seen is still printed
            stopped = interrupt.stop_name(exc)
        finally:
            bus.shutdown()
    if args.json:
        print(json.dumps({"nodes": view.rows(), "unknown_frames": view.unknown,
                          "malformed_frames": view.malformed,
                          "unreadable_datagrams": view.unreadable,
                          "remote_requests": view.requests,
                          **({"stopped": stopped} if stopped else {})}, indent=2))
    else:
        from rich.console import Console

        Console().print(table(view.rows(), str(args.log or "drives")))
        if view.malformed:
            print(f"{view.malformed} malformed frame(s) skipped (an ID, length or time no CAN "
                  "bus carries)")
        if view.unreadable:
            print(f"{view.unreadable} datagram(s) the interface could not unpack, skipped")
        if view.requests:
            print(f"{view.requests} remote request(s) on 11-bit IDs (each ID's next frame "
                  "read as the answer)")
    if stopped == "SIGTERM" or (stopped and not live_view):
        from drive.report import EXIT_CODES

        return EXIT_CODES[stopped]
    return 0  # Ctrl-C is how a live view is closed


def run_switch(args: argparse.Namespace) -> int:
    from drive.tools.inspect import switch

    timeout = seconds(args.timeout, "--timeout", most=START_TIMEOUT_MOST_S)
    cfg = load_config(args.config)
    cfg = replace(cfg, drive=drive_overrides(args, cfg.drive, ("0.5", "0.6")))
    if args.node is not None:
        lo, hi = profile_class(cfg.drive.profile).nodes
        if not lo <= args.node <= hi:
            raise UsageError(f"--node {args.node}: {cfg.drive.profile} node IDs are {lo}..{hi}")
        cfg = replace(cfg, loop=replace(cfg.loop, node_id=args.node))
    profile = make_profile(for_profile(replace(cfg, drive=replace(cfg.drive,
                                                                  watchdog_confirmed=True))))
    bus = _bus(args)
    try:
        print(switch(bus, profile, args.request, timeout))
    except can.CanError as exc:
        raise BusError(f"cannot send on the bus: {exc}") from None
    finally:
        bus.shutdown()
    return 0
