"""``jointsense analyze``: open loop, closed-loop torque bandwidth, margins with the loop's
sample-and-hold delay, DOB robustness, the eq. 17 decoupling band and the seed 001 section 2.6
rules, for a plant and its controller (python-control); Bode and step-response PNGs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from drive.cli import out_dir
from drive.report import jsonable
from firmware_py.config import load_config
from hil.params import load_plant
from hil.presets import PRESETS, preset


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("analyze", help="frequency-domain analysis of a plant and its controller",
                       description=__doc__)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--plant", metavar="FILE", help="plant parameters (TOML)")
    src.add_argument("--preset", choices=sorted(PRESETS), help="a seed paper's joint")
    p.add_argument("--config", metavar="FILE",
                   help="controller parameters (TOML); default built in or the preset's")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--out", type=Path, help="write bode.png and step.png here")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from drive.tools.analyze import analyze, plot

    chosen = preset(args.preset) if args.preset else None
    plant = chosen.plant_params() if chosen else load_plant(args.plant)
    cfg = chosen.controller_config() if chosen and not args.config else load_config(args.config)
    res = analyze(plant, cfg)
    written = plot(res, out_dir(args.out)) if args.out else []
    data = jsonable({k: v for k, v in res.items() if not k.startswith("_")})
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        for key, value in data.items():
            if key == "section_2_6":
                for r in value:
                    verdict = {True: "pass", False: "FAIL", None: "not evaluated"}[r["passed"]]
                    print(f"{'section 2.6: ' + r['rule']:40s} {r['value']:.4g} vs "
                          f"{r['limit']:.4g}  {verdict}")
            elif key != "cases":
                shown = f"{value:.4g}" if isinstance(value, float) else value
                print(f"{key:40s} {shown}")
    for path in written:  # on stderr with --json, so that stdout stays one JSON document
        print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    return 0
