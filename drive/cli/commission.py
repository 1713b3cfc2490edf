"""``jointsense commission``: identify an unknown joint and write the model the controller
loads (gravity, cogging, friction, stiction, inertia, backlash, detection floors)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from drive.bus import add_bus_arguments, bus_config
from drive.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("commission", help="identify a joint step by step, write "
                              "model.toml and a report", description=__doc__)
    add_bus_arguments(p)
    p.add_argument("--plant", metavar="FILE", help="HIL plant parameters (TOML; HIL only)")
    p.add_argument("--config", metavar="FILE", help="base controller config (TOML)")
    p.add_argument("--out", type=Path, default=Path("jointsense-out/commission"),
                   help="output folder (default jointsense-out/commission); rerun to resume")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-plot", action="store_true", help="no PNG per step")
    p.add_argument("--output-clamped", action="store_true",
                   help="on a real drive: the output is clamped for the backlash step")
    p.add_argument("--lockstep", action="store_true",
                   help="the bus's drive is a lockstep HIL (jointsense hil): the floors' free "
                        "motion runs tick by tick")
    p.add_argument("--floors-seconds", type=float, default=4.5,
                   help="length of the free motion that sets the detection floors (default 4.5)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from drive.tools.commission import Commissioning, commission
    from firmware_py.config import load_config

    if not (math.isfinite(args.floors_seconds) and 1.5 < args.floors_seconds <= 600.0):
        raise UsageError("--floors-seconds must be a finite number in (1.5, 600]")
    bus_cfg = bus_config(args)
    if bus_cfg is not None and args.plant:
        raise UsageError("--plant describes the HIL; it cannot be used with a named bus")
    if args.lockstep and bus_cfg is None:
        raise UsageError("--lockstep describes a HIL on a named bus (-i)")
    c = Commissioning(out=args.out, base=load_config(args.config), plant_file=args.plant,
                      bus=bus_cfg, lockstep=args.lockstep, no_plot=args.no_plot,
                      floors_s=args.floors_seconds, output_clamped=args.output_clamped)
    summary = commission(c)
    if args.json:
        print(json.dumps(summary, indent=2, allow_nan=False))
        return 0
    print(f"commissioned: {summary['files']['model']} (report {summary['files']['report']})")
    se = summary["identified_stderr"]
    for k, v in summary["identified"].items():
        err = summary.get("error_pct", {}).get(k)
        print(f"  {k:<10} {v:.6g}" + (f" +- {se[k]:.2g}" if k in se else "")
              + (f"   (HIL truth {err:+.2f} %)" if err is not None else ""))
    truth = summary.get("truth_gravity_offset_deg")
    off_se = summary.get("gravity_offset_deg_stderr")
    print(f"  {'offset':<10} {summary['gravity_offset_deg']:.4g}"
          + (f" +- {off_se:.2g}" if off_se is not None else "") + " deg"
          + (f"   (HIL truth {truth:.4g} deg)" if truth is not None else ""))
    print("  floors: " + ", ".join(f"{k} {v:.3g} N m" for k, v in summary["floors"].items()))
    for step, notes in summary["notes"].items():
        print("\n".join(f"  note ({step}): {n}" for n in notes))
    print(f"wall {summary['wall_s']['total']:.1f} s")
    return 0
