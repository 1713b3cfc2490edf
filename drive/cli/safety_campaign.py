"""``jointsense safety campaign``: every permitted region x contact x speed x observer on the
HIL, judged by the collision-test instrument; a Markdown report with one PNG per case."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from drive.cli import out_dir, progress, reported_if_interrupted, scheduler, seed
from drive.cli.safety import add_action
from drive.errors import UsageError
from drive.tools.campaign import MONTE_CARLO, PHASES, build_cases, run_campaign
from firmware_py.config import load_config


def register() -> None:
    """Add ``campaign`` to ``jointsense safety`` (after drive.cli.safety.register)."""
    p = add_action("campaign", "ISO/TS 15066 collision campaign on the HIL, with a report")
    p.add_argument("--config", metavar="FILE", help="controller TOML file")
    p.add_argument("--out", type=Path, default=Path("jointsense-campaign"),
                   help="report folder (default jointsense-campaign)")
    p.add_argument("--json", action="store_true", help="print the JSON summary and cases")
    p.add_argument("--scheduler", metavar="ADDR", help="Dask scheduler address (tcp://host:8786)")
    p.add_argument("--monte-carlo", type=int, default=MONTE_CARLO, metavar="N",
                   help="N mismatched plants per nominal-speed case (default "
                   f"{MONTE_CARLO}; 0: none)")
    p.add_argument("--phases", type=int, default=PHASES, metavar="K",
                   help=f"contact phases per case over one loop tick (default {PHASES})")
    p.add_argument("--seed", type=int, default=1, help="Monte Carlo seed (default 1)")
    p.add_argument("--workers", type=int, metavar="N", help="processes (default: all cores)")
    p.add_argument("--region", action="append", help="only this region (repeatable)")
    p.add_argument("--observer", action="append", help="only this observer (repeatable)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Build the cases, run them, write the report, print the bars."""
    if args.monte_carlo < 0:
        raise UsageError("--monte-carlo must be >= 0")
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be >= 1")
    seed(args.seed)
    scheduler(args.scheduler)
    base = load_config(args.config)
    if args.out is not None:
        out_dir(args.out)
    cases = build_cases(base, regions=args.region, observers=args.observer,
                        monte_carlo=args.monte_carlo, seed=args.seed, phases=args.phases)

    def interrupted(part: dict) -> None:
        s = part["summary"]
        print(json.dumps(part, indent=2) if args.json else
              f"\ninterrupted {s['interrupted']}; {s['passed']}/{s['cases']} of them pass; "
              f"report: {s.get('report')}", flush=True)

    with reported_if_interrupted(interrupted):
        result = run_campaign(base, args.out, cases, args.workers, args.scheduler,
                              progress("safety campaign: cases"))
    s = result["summary"]
    missed = [name for name, value in s["bars"].items() if value is False]
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{s['passed']}/{s['cases']} cases pass, {s['wall_s']:.1f} s wall on "
              f"{s['workers']}")
        for name, value in s["bars"].items():
            print(f"  {name}: {value}")
        print(f"report: {s['report']}")
    if s["failures"] or missed:  # a verification that misses is not a success
        print(f"jointsense safety campaign: FAILED: {s['failures']} of {s['cases']} cases "
              f"fail; bars missed: {', '.join(missed) or 'none'}", file=sys.stderr)
        return 1
    return 0
