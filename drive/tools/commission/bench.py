"""``jointsense bench commission``: commission N randomly drawn HIL plants, error per parameter.

Plant distribution (uniform, seeded; factors of the default plant unless stated):
Coulomb and viscous 0.4x to 3x; stiction/Coulomb 1.05 to 1.8; Stribeck speed 5 to 50 rad/s;
j_m 0.5x to 1.5x; link mass 0.4 to 2.5 kg and length 0.3 to 0.7 m (a uniform rod: l_c = L/2,
j_l = m L^2 / 3, so j_l and gravity follow; draws with gravity outside 0.3x to 2x the default's
are drawn again); backlash 0.2x to 4x; k_s 0.4x to 2.5x; cogging 0 to 40 % of Coulomb at 24 to
96 periods per revolution; sensor noise as the default plant. With ``ratio`` (``--ratio LO
HI``) the gear ratio too, log-uniform, from a stream of its own (the other draws stay those of
the seed), and each plant's base config states it (a ratio is known from the gearbox).
"""

from __future__ import annotations

import json
import math
import os
import random
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from drive.errors import UsageError
from drive.report import dash, jsonable
from drive.schedule import quantile
from drive.tools.cluster import Progress, collect, connect, fan_out, finished
from firmware_py.config import ControllerConfig
from firmware_py.errors import JointsenseError
from firmware_py.tomlconf import replace
from hil.params import PlantParams

BAR_PCT = {"coulomb": 5.0, "viscous": 5.0, "stiction": 10.0, "inertia": 5.0, "gravity": 3.0,
           "backlash": 10.0, "k_s": 10.0, "cogging": 10.0,
           "j_l": 10.0}  # j_l: ours (the issue bars none); it sets the impact estimate's scale
COGGING_MIN_FRACTION = 0.02  # cogging below this fraction of Coulomb is not scored


def draw_plant(rng: random.Random) -> dict[str, Any]:
    """One plant (the TOML tables) from the module's distribution."""
    d = PlantParams()
    fr = d.gearbox.friction
    mgl0 = d.link.mass * d.link.gravity * d.link.com
    while True:
        mass, length = rng.uniform(0.4, 2.5), rng.uniform(0.3, 0.7)
        if 0.3 <= mass * d.link.gravity * length / 2 / mgl0 <= 2.0:
            break
    coulomb = fr.coulomb * rng.uniform(0.4, 3.0)
    return {
        "motor": {"j_m": d.motor.j_m * rng.uniform(0.5, 1.5),
                  "cogging_amplitude": coulomb * rng.uniform(0.0, 0.4),
                  "cogging_periods": rng.randint(24, 96)},
        "gearbox": {"backlash": d.gearbox.backlash * rng.uniform(0.2, 4.0),
                    "k_s": d.gearbox.k_s * rng.uniform(0.4, 2.5),
                    "friction": {"coulomb": coulomb,
                                 "viscous": fr.viscous * rng.uniform(0.4, 3.0),
                                 "stiction": coulomb * rng.uniform(1.05, 1.8),
                                 "stribeck_speed": rng.uniform(5.0, 50.0)}},
        "link": {"mass": mass, "length": length, "com": length / 2,
                 "j_l": mass * length**2 / 3},
    }


def plant_toml(tables: dict[str, Any]) -> str:
    from firmware_py.tomlconf import dumps

    return dumps(tables)


def commission_one(index: int, tables: dict[str, Any], base: ControllerConfig,
                   keep: Path | None = None, accuracy_phases: int = 0) -> dict[str, Any]:
    """Commission one drawn plant; the errors in %, or the refusal's reason; with
    ``accuracy_phases``, the accuracy scenarios on the plant under its model.toml."""
    from drive.tools.commission import (
        Commissioning,
        commission,
        identified,
        link_measured,
        truth_of,
    )
    from firmware_py.tomlconf import from_mapping

    plant = from_mapping(PlantParams, tables, "")
    truth = truth_of(plant)
    row: dict[str, Any] = {"plant": index, "truth": truth, "ratio": plant.gearbox.ratio,
                           "gravity_over_stiction": truth["gravity"] / plant.gearbox.ratio
                           / truth["stiction"],
                           "cogging_over_coulomb": truth["cogging"] / truth["coulomb"]}
    with tempfile.TemporaryDirectory(prefix="jointsense-commission-") as d:
        out = keep / f"plant{index:03d}" if keep else Path(d)
        out.mkdir(parents=True, exist_ok=True)
        pf = out / "plant.toml"
        pf.write_text(plant_toml(tables), encoding="utf-8")
        c = Commissioning(out=out, base=base, plant_file=str(pf), no_plot=keep is None)
        t0 = time.perf_counter()
        try:
            commission(c)
            row["refused"] = None
        except JointsenseError as exc:
            row["refused"] = str(exc)
        row["wall_s"] = time.perf_counter() - t0
        ident = identified(c.model)
        done = set(c.results)
        if accuracy_phases and row["refused"] is None:
            from drive.tools.bench.accuracy import on_plant
            from firmware_py.config import load_config

            row["accuracy"] = on_plant(tables, load_config(out / "model.toml"),
                                       phases=accuracy_phases)
    step_of = {"coulomb": "friction", "viscous": "friction", "stiction": "stiction",
               "inertia": "inertia", "gravity": "gravity", "backlash": "backlash",
               "k_s": "backlash", "cogging": "cogging", "j_l": "link"}
    if not link_measured(c):
        done.discard("link")  # no load encoder: j_l is the rod, not identified
    row["error_pct"] = {k: (100.0 * (ident[k] - v) / v if step_of[k] in done and v else None)
                        for k, v in truth.items()}
    if truth["cogging"] < COGGING_MIN_FRACTION * truth["coulomb"]:
        row["error_pct"]["cogging"] = None  # too small to score
    if keep:  # each row as it completes, so an interrupted benchmark keeps its plants
        (keep / f"plant{index:03d}" / "row.json").write_text(json.dumps(jsonable(row),
                                                                         indent=1))
    return row


def run(n: int, seed: int, base: ControllerConfig | None = None, workers: int | None = None,
        scheduler: str | None = None, keep: Path | None = None,
        progress: Progress | None = None, accuracy_phases: int = 0,
        ratio: tuple[float, float] | None = None) -> dict[str, Any]:
    """Draw and commission ``n`` plants (process pool, or a Dask cluster at ``scheduler``);
    with ``accuracy_phases``, the end-to-end accuracy on each commissioned plant too; with
    ``ratio`` (lo, hi), each plant's gear ratio drawn log-uniform too."""
    if n < 1:
        raise UsageError("--plants must be >= 1")
    rng = random.Random(seed)
    draws = [draw_plant(rng) for _ in range(n)]
    base = base or ControllerConfig()
    bases = [base] * n
    if ratio is not None:
        lo, hi = ratio
        if not (math.isfinite(lo) and math.isfinite(hi) and 1.0 <= lo <= hi <= 10000.0):
            raise UsageError(f"--ratio {lo:g} {hi:g}: need 1 <= LO <= HI <= 10000")
        rr = random.Random(f"{seed}:ratio")
        for k, t in enumerate(draws):
            r = math.exp(rr.uniform(math.log(lo), math.log(hi)))
            t["gearbox"]["fixed_ratio"] = r
            bases[k] = replace(base, {"model": {"ratio": r}})
    t0 = time.perf_counter()
    try:
        if scheduler:
            rows = _run_dask(draws, bases, scheduler, keep, progress, accuracy_phases)
        else:
            w = max(1, min(workers or os.cpu_count() or 1, n))
            rows = fan_out(commission_one, [(i, t, b, keep, accuracy_phases) for i, (t, b)
                                            in enumerate(zip(draws, bases, strict=True))],
                           w, progress)
    except KeyboardInterrupt as exc:  # the plants finished so far go with it, marked
        done = finished(exc)
        if done:
            part = summarise(done, seed, time.perf_counter() - t0)
            part["interrupted"] = f"after {len(done)} of {n} plants"
            exc.partial = part  # type: ignore[attr-defined]
        raise
    return summarise(rows, seed, time.perf_counter() - t0)


def _run_dask(draws: list[dict[str, Any]], bases: list[ControllerConfig], address: str,
              keep: Path | None, progress: Progress | None,
              accuracy_phases: int = 0) -> list[dict[str, Any]]:
    client, as_completed = connect(address)
    try:
        futs = {client.submit(commission_one, i, t, b, keep, accuracy_phases,
                              pure=False): i
                for i, (t, b) in enumerate(zip(draws, bases, strict=True))}
        return collect(futs, len(draws), as_completed(list(futs)), progress)
    finally:
        client.close()


def summarise(rows: list[dict[str, Any]], seed: int, wall_s: float) -> dict[str, Any]:
    """Per parameter: median, p95 and worst |error|, refusals, within bar, silently wrong."""
    params: dict[str, Any] = {}
    for k, bar in BAR_PCT.items():
        errs = [abs(r["error_pct"][k]) for r in rows if r["error_pct"].get(k) is not None]
        scored = [r for r in rows if r["error_pct"].get(k) is not None or r["refused"]]
        within = sum(e <= bar for e in errs)
        params[k] = {
            "bar_pct": bar, "scored": len(errs),
            "median_pct": statistics.median(errs) if errs else None,
            "p95_pct": quantile(sorted(errs), 0.95) if errs else None,
            "worst_pct": max(errs, default=None),
            "refused": sum(1 for r in rows if r["refused"] and r["error_pct"].get(k) is None),
            "within_bar_fraction": within / len(scored) if scored else None,
            "silently_wrong": sum(e > 2 * bar for e in errs)}
    walls = [r["wall_s"] for r in rows]
    out = {"plants": len(rows), "seed": seed, "wall_s": wall_s,
           "commission_wall_s_median": statistics.median(walls) if walls else None,
           "refusals": [{"plant": r["plant"], "reason": r["refused"]} for r in rows
                        if r["refused"]],
           "params": params, "rows": rows}
    acc = {r["plant"]: r["accuracy"] for r in rows if r.get("accuracy")}
    if acc:
        out["end_to_end"] = end_to_end(acc)
    return out


def end_to_end(acc: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Per sensor set: plants whose best observer meets the thesis's tolerances (the bar on
    every plant), and the median plant (per metric, over the plants' best observers) against
    our bar."""
    from drive.tools.bench.accuracy import OUR_BAR, TARGETS, badness

    res: dict[str, Any] = {}
    for ss in next(iter(acc.values())):
        best = [a[ss]["worst"][a[ss]["best"]] for a in acc.values()]
        median = {k: statistics.median(badness(k, b[k]) for b in best) for k in OUR_BAR}
        res[ss] = {"plants": len(acc),
                   "best_meets_thesis": sum(a[ss]["meets_thesis"] for a in acc.values()),
                   "median_plant": median,
                   "median_plant_meets_our_bar": all(median[k] <= OUR_BAR[k] for k in OUR_BAR),
                   "misses": [{"plant": i, "best": a[ss]["best"],
                               "over_thesis": [k for k in TARGETS
                                               if badness(k, a[ss]["worst"][a[ss]["best"]][k])
                                               > TARGETS[k]]}
                              for i, a in acc.items() if not a[ss]["meets_thesis"]]}
    return res


def format_table(res: dict[str, Any]) -> str:
    """The per-parameter table; an interrupted benchmark's first line says so."""
    lines = [f"interrupted {res['interrupted']}"] if "interrupted" in res else []
    lines += [f"{res['plants']} plants (seed {res['seed']}), wall {res['wall_s']:.0f} s, "
              f"commission median {res['commission_wall_s_median']:.0f} s per plant",
              f"{'parameter':<10}{'bar %':>7}{'median %':>10}{'p95 %':>8}{'worst %':>9}"
              f"{'refused':>9}{'in bar':>8}{'silent':>8}"]

    for k, p in res["params"].items():
        frac = "-" if p["within_bar_fraction"] is None else f"{100 * p['within_bar_fraction']:.0f}%"
        med, p95, worst = (dash(p[q], ".2f") for q in ("median_pct", "p95_pct", "worst_pct"))
        lines.append(f"{k:<10}{p['bar_pct']:>7g}{med:>10}{p95:>8}{worst:>9}{p['refused']:>9}"
                     f"{frac:>8}{p['silently_wrong']:>8}")
    for r in res["refusals"]:
        lines.append(f"  plant {r['plant']} refused: {r['reason']}")
    for ss, e in res.get("end_to_end", {}).items():
        lines.append(f"end to end, {ss}: the best observer meets the thesis's tolerances on "
                     f"{e['best_meets_thesis']} of {e['plants']} commissioned plants; the median "
                     f"plant {'meets' if e['median_plant_meets_our_bar'] else 'misses'} our bar")
        for m in e["misses"]:
            lines.append(f"  plant {m['plant']} ({m['best']}) over: {', '.join(m['over_thesis'])}")
    return "\n".join(lines)
