"""``jointsense bench accuracy``: observer accuracy against the thesis's table 1.1 targets;
``jointsense bench step``: time and memory of the hot paths; ``jointsense bench faults``: the
fault matrix; ``jointsense bench commission``: identification error over randomly drawn plants;
``jointsense bench loop``: loop speed and real-time timing; ``jointsense bench fixedpoint``: the
fixed-point step against the float step.

Runs lockstep HIL scenarios per observer and sensor set (free move, free-hand impact and
collision-test device impact at K contact phases, static push, type-1 push) on the nominal
plant and on seeded mismatched plants; see docs/metrics.md.
"""

from __future__ import annotations

import argparse
import functools
import json
from collections.abc import Callable
from pathlib import Path

from drive.cli import out_dir, progress, reported_if_interrupted, scheduler, seconds, seed
from drive.errors import UsageError
from drive.report import jsonable
from drive.scenario import check_phases
from hil.presets import ARM_PRESETS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench", help="benchmarks (accuracy, commissioning, faults, step, loop, fixed point)",
        description=__doc__)
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    acc = actions.add_parser("accuracy", help="estimation accuracy vs thesis table 1.1",
                             description=__doc__)
    acc.add_argument("--json", action="store_true", help="print JSON instead of a table")
    acc.add_argument("--preset", choices=sorted(ARM_PRESETS),
                     help="an arm (rdht2): its Cartesian force estimate against the HIL truth "
                          "instead (--phases of the push, both sensor sets)")
    acc.add_argument("--out", type=Path, metavar="DIR",
                     help="write bench.json and one PNG per observer into DIR")
    acc.add_argument("--observers", default=None,
                     help="comma-separated subset of lpf_dob,medob,hosm,flex_kf (default all)")
    acc.add_argument("--phases", type=int, default=8, metavar="K",
                     help="contact phases over one loop tick (default 8)")
    acc.add_argument("--draws", type=int, default=16, metavar="N",
                     help="mismatched plants (default 16)")
    acc.add_argument("--seed", type=int, default=1, help="seed of the mismatch draw (default 1)")
    acc.add_argument("--workers", type=int, metavar="N", help="processes (default: all cores)")
    acc.add_argument("--drive", metavar="PROFILE", help="also run the sensor sets this drive "
                     "profile has over its own protocol (odrive, mit), beside jointsense")
    acc.add_argument("--short", action="store_true", help="shorter scenarios (smoke test)")
    acc.set_defaults(func=run_accuracy)
    step = actions.add_parser("step", help="time and memory of the step, plant and codec",
                              description="Median time per tick of the controller step (each "
                              "observer), the HIL plant and the CAN codec; net allocation.")
    step.add_argument("--json", action="store_true", help="print JSON instead of a table")
    step.add_argument("--repeats", type=int, default=5, help="repeated runs (default 5)")
    step.set_defaults(func=run_step)
    faults = actions.add_parser("faults", help="every injected fault type against the demo",
                                description="Every fault type of hil/faults.py against the "
                                "demo: detected, detection time, acted on, crash, records, exit "
                                "code, safe state (docs/faults.md).")
    faults.add_argument("--json", action="store_true", help="print JSON instead of a table")
    faults.add_argument("--out", type=Path, metavar="DIR", help="write faults.json and "
                        "faults.md into DIR")
    faults.add_argument("--short", action="store_true", help="a few types (the CI matrix)")
    faults.add_argument("--no-cross", action="store_true",
                        help="skip the cross-process cases (kills, flood, foreign datagram)")
    faults.add_argument("--workers", type=int, default=None, help="process pool size")
    faults.set_defaults(func=run_faults)
    fx = actions.add_parser("fixedpoint", help="fixed-point step against the float step",
                            description="Shadow runs (both steps on the same feedback) of the "
                            "demo and the accuracy scenarios: deviation of iq_ref and tau_d_hat "
                            "in % of full scale, overflows, saturations, detection tick; and the "
                            "accuracy scenarios with the fixed step driving the plant.")
    fx.add_argument("--json", action="store_true", help="print JSON instead of a table")
    fx.add_argument("--seeds", type=int, default=1,
                    help="plant noise seeds per variant (default 1)")
    fx.add_argument("--short", action="store_true", help="shorter scenarios (smoke test)")
    fx.set_defaults(func=run_fixedpoint)
    lp = actions.add_parser("loop", help="loop speed, overhead, real-time timing, bus load",
                            description="Step and plant time per tick, loop overhead, lockstep "
                            "real-time factor in and across processes, real time at 1 and 2 kHz "
                            "across processes (root and ip netns), bus load.")
    lp.add_argument("--json", action="store_true", help="print JSON instead of a table")
    lp.add_argument("--seconds", type=float, default=60.0,
                    help="real-time runs: seconds each (default 60)")
    lp.add_argument("--rate", type=int, default=None, metavar="HZ",
                    help="real-time run at this rate only (default 1000 and 2000)")
    lp.add_argument("--repeats", type=int, default=3, help="lockstep runs per median (default 3)")
    lp.add_argument("--rt-priority", type=int, metavar="N",
                    help="real-time runs: both processes with SCHED_FIFO priority N, the HIL "
                    "pinned to the last CPU and the controller to the first (where allowed)")
    lp.set_defaults(func=run_loop)
    com = actions.add_parser("commission", help="commission randomly drawn plants, error per "
                             "parameter", description="Draws N HIL plants (documented "
                             "distributions), commissions each, prints per parameter the error "
                             "median, p95 and worst, refusals and the fraction within the bar.")
    com.add_argument("--plants", type=int, default=30, help="plants to draw (default 30)")
    com.add_argument("--seed", type=int, default=1, help="draw seed (default 1)")
    com.add_argument("--json", action="store_true", help="print JSON instead of a table")
    com.add_argument("--workers", type=int, help="processes (default: the CPU count)")
    com.add_argument("--scheduler", metavar="ADDR", help="Dask scheduler address")
    com.add_argument("--keep", type=Path, metavar="DIR",
                     help="keep each plant's commissioning folder (reports, PNGs) in DIR; "
                     "a rerun with the same DIR resumes from the stored steps")
    com.add_argument("--ratio", type=float, nargs=2, metavar=("LO", "HI"),
                     help="also draw the gear ratio, log-uniform in LO..HI (each plant's base "
                     "config says its ratio; default: the Wolfrom 222:1 on every plant)")
    com.add_argument("--accuracy-phases", type=int, default=4, metavar="K",
                     help="end to end: the accuracy scenarios on each commissioned plant at K "
                     "contact phases (default 4; 0 skips them)")
    com.set_defaults(func=run_commission)


def run_accuracy(args: argparse.Namespace) -> int:
    if args.preset:
        return run_arm_accuracy(args)
    from drive.tools.bench import accuracy as bench

    if args.observers is None:
        observers = bench.OBSERVERS
    else:
        observers = tuple(o.strip() for o in args.observers.split(",") if o.strip())
        bad = [o for o in observers if o not in bench.OBSERVERS]
        if bad or not observers:
            raise UsageError(f"--observers: unknown {', '.join(bad) or '(empty)'}; choose from "
                             f"{','.join(bench.OBSERVERS)}")
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be >= 1")
    sets = tuple(bench.SENSOR_SETS)
    if args.drive not in (None, "jointsense"):  # beside jointsense: its sensor set, that drive
        from drive.profiles import profile_class

        cls = profile_class(args.drive)
        sets += tuple(f"{s}@{args.drive}" for s in bench.SENSOR_SETS
                      if cls.has_load_encoder or not bench.SENSOR_SETS[s])
    seed(args.seed)
    if args.out is not None:  # before the run: a path that cannot be is no reason to lose it
        out_dir(args.out)
    with reported_if_interrupted(lambda part: _print_accuracy(args, part, [])):
        result = bench.benchmark(observers, short=args.short, phases=args.phases,
                                 draws=args.draws, seed=args.seed, workers=args.workers,
                                 sensor_sets=sets, progress=progress("bench accuracy: runs"))
    paths: list[Path] = []
    try:  # the figures are printed and written even if a plot fails
        if args.out is not None:
            paths = bench.plot(args.out, result["floors"].get("load_encoder", {}))
    finally:
        _print_accuracy(args, result, paths)
    return 0


def _print_accuracy(args: argparse.Namespace, result: dict, paths: list[Path]) -> None:
    """The table or JSON, and bench.json under ``--out``."""
    from drive.tools.bench import accuracy as bench

    if args.out is not None:
        (args.out / "bench.json").write_text(json.dumps(jsonable(result), indent=2) + "\n")
    _emit(args, result, bench.format_table)
    if args.out is not None and not args.json:
        print(f"wrote {args.out}/bench.json" + "".join(f", {p.name}" for p in paths))


def _emit(args: argparse.Namespace, result: dict, table: Callable[[dict], str]) -> None:
    """``result`` on stdout: JSON under ``--json``, else as ``table`` renders it."""
    print(json.dumps(jsonable(result), indent=2) if args.json else table(result), flush=True)


def run_commission(args: argparse.Namespace) -> int:
    from drive.tools.commission import bench as cb

    if args.plants < 1 or (args.workers is not None and args.workers < 1):
        raise UsageError("--plants and --workers must be >= 1")
    check_phases(args.accuracy_phases, "--accuracy-phases", least=0)
    seed(args.seed)
    scheduler(args.scheduler)
    if args.keep is not None:
        out_dir(args.keep)
    show = functools.partial(_emit, args, table=cb.format_table)
    with reported_if_interrupted(show):
        res = cb.run(args.plants, args.seed, workers=args.workers, scheduler=args.scheduler,
                     keep=args.keep, progress=progress("bench commission: plants"),
                     accuracy_phases=args.accuracy_phases,
                     ratio=tuple(args.ratio) if args.ratio else None)
    show(res)
    return 0


def run_arm_accuracy(args: argparse.Namespace) -> int:
    from drive.tools.bench import arm_accuracy

    check_phases(args.phases)
    _emit(args, arm_accuracy.benchmark(args.preset, args.phases), arm_accuracy.format_table)
    return 0


def run_step(args: argparse.Namespace) -> int:
    from drive.tools.bench import step as perf

    if args.repeats < 1:
        raise UsageError("--repeats must be >= 1")
    out = perf.run_all(args.repeats)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"medians over {args.repeats} runs of the 5000 recorded demo ticks; budget "
          f"{out['budget_us_per_tick']:.0f} us per tick at 1 kHz")
    print(f"{'controller step':<24}{'us/tick':>10}{'worst run':>11}{'net bytes':>11}"
          f"{'4 lost, us':>12}")
    for kind, r in out["step"].items():
        print(f"  observer {kind:<15}{r['us_per_tick']:>10.1f}{r['us_per_tick_worst_run']:>11.1f}"
              f"{r['net_bytes_after_4500_steps']:>11.0f}{r['us_per_tick_bridging_4_lost']:>12.1f}")
    p, c, lo = out["plant"], out["codec"], out["loop"]
    print(f"{'HIL plant tick':<24}{p['us_per_tick']:>10.1f}{p['us_per_tick_worst_run']:>11.1f}"
          f"   ({p['internal_steps_per_tick']:.0f} internal steps)")
    print(f"{'Setpoint encode + CRC':<24}{c['setpoint_encode_us']:>10.1f}")
    print(f"{'Feedback decode':<24}{c['feedback_decode_us']:>10.1f}")
    print(f"in-process lockstep demo: real-time factor {lo['realtime_factor_median']:.2f} "
          f"(median of {lo['runs']:.0f})")
    print(f"{'bus, one axis at 1 kHz':<24}{'frames/tick':>12}{'load @ 1 Mbit/s':>17}")
    for name, b in out["bus_load"].items():
        print(f"  {name:<22}{b['frames_per_tick']:>12.2f}{b['total_pct']:>15.1f} %")
    print("bus, N axes at 1 Mbit/s  " + "".join(f"{k:>12}" for k in next(iter(
        out["bus_load_axes"].values()))))
    for name, cases in out["bus_load_axes"].items():
        print(f"  {name:<22}" + "".join(
            f"{c['total_pct']:>9.1f} %{'' if c['fits'] else '!'}{' ' if c['fits'] else ''}"
            for c in cases.values()))
    print("  (! : over the bus: the tick's frames need more than one tick of bus time)")
    return 0


def run_faults(args: argparse.Namespace) -> int:
    from drive.tools.bench import faults

    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.out is not None:
        out_dir(args.out)
    with reported_if_interrupted(lambda part: _print_faults(args, part)):
        result = faults.run_all(short=args.short, workers=args.workers, cross=not args.no_cross,
                                progress=progress("bench faults: cases"))
    _print_faults(args, result)
    return 0 if result["passed"] else 1


def _print_faults(args: argparse.Namespace, result: dict) -> None:
    """The matrix as Markdown or JSON, and faults.json and faults.md under ``--out``."""
    from drive.tools.bench import faults

    if args.out is not None:
        (args.out / "faults.json").write_text(json.dumps(jsonable(result), indent=2) + "\n")
        (args.out / "faults.md").write_text(faults.markdown(result))
    _emit(args, result, faults.markdown)


def run_fixedpoint(args: argparse.Namespace) -> int:
    from drive.tools.bench import fixedpoint

    if args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    show = functools.partial(_emit, args, table=fixedpoint.format_table)
    with reported_if_interrupted(show):
        out = fixedpoint.run_all(args.seeds, args.short)
    show(out)
    return 0


def run_loop(args: argparse.Namespace) -> int:
    from drive.tools.bench import loop

    seconds(args.seconds, "--seconds")
    if args.rate is not None and not 1 <= args.rate <= 10000:
        raise UsageError("--rate must be in 1..10000 Hz")
    if args.repeats < 1:
        raise UsageError("--repeats must be >= 1")
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise UsageError("--rt-priority must be in 1..99")
    show = functools.partial(_emit, args, table=loop.format_table)
    with reported_if_interrupted(show):
        out = loop.run_all(args.seconds, args.rate, args.repeats, args.rt_priority)
    show(out)
    return 0
