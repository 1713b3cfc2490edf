"""The ISO/TS 15066 collision campaign: every permitted region x contact x speed x observer.

Each case is one lockstep HIL run (``drive.sim.run_in_process``) with the collision-test
instrument of ``hil.instrument``, at one contact phase within a loop tick; cases are
independent and run on a process pool or on a Dask distributed cluster (runs that are
identical, e.g. the nominal and the over-speed case where both are capped at the live limit,
run once). The report is Markdown with one PNG per case.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drive.errors import UsageError
from drive.report import dash, headless_pyplot
from drive.scenario import Scenario, check_phases
from drive.sim import run_signals
from drive.tools.cluster import Progress, collect, connect, fan_out, finished
from drive.tools.commission.floors import calibrate_floors
from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.iso15066 import (
    QUASI_STATIC_AFTER_S,
    body_regions,
    link_speed_limit,
    margin_pct,
)
from firmware_py.observers import make_observer
from firmware_py.safety import clamp_speed_limit, clamping_config, live_speed_limit
from firmware_py.tomlconf import replace
from hil import mismatch
from hil.instrument import CollisionTestDevice, ForceRecord, decimate_max, force_record, judge
from hil.params import PlantParams

OBSERVERS = ("lpf_dob", "medob", "hosm", "flex_kf")  # 'none' detects nothing
CONTACTS = ("free", "device")  # transient impact on a free body part; clamping on the device
DETECT_MAX_S = 0.5  # seed 000 section 3.2
RELEASE_MAX_S = 0.5  # seed 000 section 3.2 (thesis requirement)
RELEASE_LEVEL = 0.1  # released: force stays below 10 % of the quasi-static limit
BAR_MARGIN_PCT = 10.0
SPEED_TOL_PCT = 1.0
OVER_FACTOR = 1.5  # the commanded speed above the limit
START_DEG = -80.0
T_MOVE_S = 0.15  # after the controller's 0.1 s warm-up
CRUISE_S = 0.1  # at full speed before contact
RECORD_AFTER_S = 0.6  # record this long after the expected contact (contact + 0.5 s is seen)
PHASES = 8  # contact phases spread uniformly over one loop tick (nominal plant)
MONTE_CARLO = 4  # mismatched plants (hil.mismatch) per nominal-speed case, in the default run


@dataclass(frozen=True)
class Case:
    """One HIL run of the campaign (picklable: plain values only)."""

    id: str
    region: str
    contact: str  # "free" or "device"
    observer: str
    speed_label: str  # "nominal" or "1.5x limit"
    commanded: float  # rad/s, trajectory.max_speed
    nominal: bool  # the configured default speed (the bar applies)
    draw: int = 0  # 0: nominal plant; >0: a Monte Carlo draw
    plant: dict[str, Any] = field(default_factory=dict)  # extra plant overrides
    phase: float = 0.0  # contact phase within one loop tick, in [0, 1)


def campaign_config(base: ControllerConfig) -> ControllerConfig:
    """The campaign's controller: ``base`` with the retract reaction, held for the record."""
    col = dataclasses.replace(base.collision, reaction="retract",
                              release_s=max(base.collision.release_s, RECORD_AFTER_S + 0.2))
    return dataclasses.replace(base, collision=col)


def calibrated(base: ControllerConfig, observers: Iterable[str]) -> ControllerConfig:
    """``base`` with a detection floor for every observer it names none for, by the
    commissioning rule (``drive.tools.commission.floors``) on a free move of the nominal
    plant: no floor is read off the campaign's own cases."""
    missing = [o for o in dict.fromkeys(observers) if o not in base.collision.floors]
    if not missing:
        return base
    floors = calibrate_floors(campaign_config(base), PlantParams(), missing)
    return replace(base, {"collision": {"floors": {**base.collision.floors, **floors}}})


def case_config(base: ControllerConfig, case: Case) -> ControllerConfig:
    """The controller of one case: its region, observer and commanded speed."""
    cfg = replace(campaign_config(base), {"safety": {"regions": [case.region]},
                                          "observer": {"kind": case.observer},
                                          "trajectory": {"max_speed": case.commanded}})
    return clamping_config(cfg) if case.contact == "device" else cfg


def available_observers(base: ControllerConfig, kinds: Iterable[str] = OBSERVERS) -> list[str]:
    """The observer kinds ``make_observer`` can build now."""
    out = []
    for kind in kinds:
        try:
            make_observer(replace(base, {"observer": {"kind": kind}}))
        except ConfigError:
            continue
        out.append(kind)
    return out


def permitted_regions() -> list[str]:
    """Regions where ISO permits transient contact (not skull/forehead, face)."""
    return [n for n, r in body_regions().items() if r.transient_permitted]


def build_cases(base: ControllerConfig, regions: Iterable[str] | None = None,
                contacts: Iterable[str] = CONTACTS, observers: Iterable[str] | None = None,
                monte_carlo: int = MONTE_CARLO, seed: int = 1,
                phases: int = PHASES) -> list[Case]:
    """Regions x contacts x {nominal, 1.5x limit} x observers x ``phases`` contact phases on
    the nominal plant; then each nominal-speed case on ``monte_carlo`` mismatched plants
    (``hil.mismatch``, seeded), draw k at phase (k - 1) / monte_carlo."""
    if monte_carlo < 0:
        raise UsageError("--monte-carlo must be >= 0")
    check_phases(phases)
    regions = list(regions) if regions is not None else permitted_regions()
    observers = list(observers) if observers is not None else available_observers(base)
    for obs in observers:
        if obs not in OBSERVERS:
            raise UsageError(f"unknown observer {obs!r} (one of: {', '.join(OBSERVERS)})")
    if not observers:
        raise ConfigError("no observer is available")
    cases = []
    for region in regions:
        for contact in contacts:
            probe = case_config(base, Case("", region, contact, observers[0], "", 1.0, True))
            over = OVER_FACTOR * closed_form_limit(probe, contact)
            speeds = (("nominal", base.trajectory.max_speed, True),
                      (f"{OVER_FACTOR:g}x limit", over, False))
            for label, speed, nominal in speeds:
                for obs in observers:
                    cid = f"{region}-{contact}-{obs}-{'nom' if nominal else 'over'}"
                    cases.append(Case(cid, region, contact, obs, label, speed, nominal))
    out = [dataclasses.replace(c, id=f"{c.id}-p{j}", phase=j / phases)
           for c in cases for j in range(phases)]
    for k, plant in enumerate(mismatch.draws(monte_carlo, seed), start=1):
        out += [dataclasses.replace(c, id=f"{c.id}-mc{k}", draw=k, plant=plant,
                                    phase=(k - 1) / monte_carlo) for c in cases if c.nominal]
    return out


def scenario_for(case: Case, cfg: ControllerConfig) -> tuple[Scenario, PlantParams, float]:
    """The case's scenario (move up from START_DEG into the contact), its plant and the
    enforced link speed limit."""
    limit = live_speed_limit(cfg)
    v = min(cfg.trajectory.max_speed, limit)
    a = cfg.trajectory.max_accel
    travel = v * v / (2.0 * a) + v * CRUISE_S + math.radians(2.0)  # accelerate, then cruise
    travel += case.phase * v * cfg.dt  # the contact moves by that fraction of a tick
    t_contact = T_MOVE_S + v / a + CRUISE_S + math.radians(2.0) / v + 0.05
    device = CollisionTestDevice(region=case.region, surface_deg=START_DEG + math.degrees(travel),
                                 lever=cfg.safety.contact_radius, kind=case.contact)
    plant = replace(PlantParams(), {"simulation": {"initial_deg": START_DEG},
                                    **device.plant_overrides()})
    if case.plant:
        plant = replace(plant, case.plant)
    sc = Scenario(name=case.id, duration_s=round(t_contact + RECORD_AFTER_S, 3),
                  moves=((T_MOVE_S, cfg.limits.position_max_deg),))
    return sc, plant, limit


def closed_form_limit(cfg: ControllerConfig, contact: str) -> float:
    """The closed-form link speed limit of a case: v_rel_max / r (eq. 3.1) for a free body
    part, the clamping limit (eq. 3.1 with mu = m_R) on the device."""
    return clamp_speed_limit(cfg) if contact == "device" else link_speed_limit(cfg)


def run_case(case: Case, base: ControllerConfig, png: bool = True) -> dict[str, Any]:
    """Run one case on the HIL and judge it; a dict of plain values (and the PNG bytes)."""
    cpu0 = time.process_time()
    cfg = case_config(base, case)
    sc, plant, limit = scenario_for(case, cfg)
    res, sig = run_signals(plant, cfg, sc, trace=True)
    rec = force_record(res.trace, plant)
    area = cfg.safety.contact_area_cm2
    verdict = judge(rec, area)
    reg = body_regions()[case.region]
    dt = cfg.dt
    r = cfg.safety.contact_radius
    closed = closed_form_limit(cfg, case.contact)
    out: dict[str, Any] = {
        "id": case.id, "region": case.region, "contact": case.contact, "observer": case.observer,
        "speed_label": case.speed_label, "commanded_rad_s": case.commanded,
        "nominal": case.nominal, "draw": case.draw, "limit_rad_s": limit,
        "closed_form_rad_s": closed, "wall_s": res.wall_s, "sim_s": res.sim_s,
        "phase": case.phase, "contact_start_s": rec.contact_start_s,
        "pass_rule": verdict.as_dict(),
    }
    start = rec.contact_start_s
    notes = list(verdict.notes)
    theta = sig["true_load_angle"]
    omega = np.gradient(theta, dt)
    if start is None:
        notes.append("no contact: the link never reached the device")
        tick = res.loop.stats.first_collision_tick
        if tick >= 0:
            notes.append(f"collision flagged at {tick * dt:.3f} s with no contact")
        out.update(impact_speed_rad_s=None, speed_err_pct=None, detect_s=None,
                   after_detect_n=None, release_s=None, false_trigger=tick >= 0)
    else:
        k0 = int(start / dt)
        window = omega[max(k0 - 10, 0):max(k0, 1)]
        v_imp = float(np.mean(window))  # link speed over the 10 ticks before contact
        out["impact_speed_rad_s"] = v_imp
        out["impact_speed_m_s"] = v_imp * r
        out["speed_err_pct"] = (v_imp / limit - 1.0) * 100.0  # against the enforced limit
        tick = res.loop.stats.first_collision_tick
        t_det = tick * dt if tick >= 0 else None
        # a detection at a tick whose feedback predates the first contact sample is a false
        # trigger (compared in internal samples: both stamped at the state's time)
        n0 = int(np.flatnonzero(rec.f > 0)[0])
        out["false_trigger"] = tick >= 0 and tick * plant.simulation.substeps <= n0
        out["detect_s"] = None if t_det is None else t_det - start
        if out["false_trigger"]:
            notes.append(f"collision flagged {1e3 * (start - t_det):.1f} ms before contact")
        if t_det is None:
            notes.append("collision never detected")
            out.update(after_detect_n=None, release_s=None)
        else:
            out["after_detect_n"] = rec.after(t_det)
            rel = rec.released_at(t_det, RELEASE_LEVEL * reg.f_quasi_static)
            out["release_s"] = None if rel is None else rel - t_det
    out["checks"] = _checks(out, verdict.quasi_static_limit, verdict.passed)
    out["margins_pct"] = _margins(out, verdict, verdict.quasi_static_limit)
    out["passed"] = all(out["checks"].values())
    out["notes"] = notes
    # a PNG for the first phase on the nominal plant, and for every failure
    drawn = png and (not out["passed"] or (case.phase == 0.0 and case.draw == 0))
    out["png"] = _plot(case, rec, sig, out, closed, r) if drawn else None
    out["cpu_s"] = time.process_time() - cpu0
    return out


def _checks(out: dict[str, Any], f_qs: float, pass_rule: bool) -> dict[str, bool]:
    det, rel, aft = out.get("detect_s"), out.get("release_s"), out.get("after_detect_n")
    v_imp = out.get("impact_speed_rad_s")
    checks = {"pass_rule": pass_rule,
              "speed": v_imp is not None
              and v_imp <= out["closed_form_rad_s"] * (1.0 + SPEED_TOL_PCT / 100.0),
              "detect": det is not None and det < DETECT_MAX_S,
              "no_false_trigger": not out.get("false_trigger", False)}
    if out["contact"] == "device":
        checks["after_detect"] = aft is not None and aft <= f_qs
        checks["release"] = rel is not None and rel <= RELEASE_MAX_S
    return checks


def _margins(out: dict[str, Any], v: Any, f_qs: float) -> dict[str, float | None]:
    det, rel, aft = out.get("detect_s"), out.get("release_s"), out.get("after_detect_n")
    v_imp = out.get("impact_speed_rad_s")
    m = {"peak": v.peak_margin_pct, "quasi_static": v.quasi_static_margin_pct,
         "energy_info": v.energy_margin_pct,
         "speed": None if v_imp is None else margin_pct(out["closed_form_rad_s"], v_imp),
         "detect": None if det is None else margin_pct(DETECT_MAX_S, det)}
    if out["contact"] == "device":
        m["after_detect"] = None if aft is None else margin_pct(f_qs, aft)
        m["release"] = None if rel is None else margin_pct(RELEASE_MAX_S, rel)
    return m


def force_margin(row: dict[str, Any]) -> float | None:
    """The lowest margin of a row against its binding force or pressure limits (peak,
    quasi-static, after detection); the energy is information, not a limit."""
    keys = ("peak", "quasi_static", "after_detect")
    vals = [row["margins_pct"].get(k) for k in keys]
    vals = [x for x in vals if x is not None]
    return min(vals) if vals else None


def _plot(case: Case, rec: ForceRecord, sig: Any, out: dict[str, Any], closed: float,
          r: float) -> bytes:
    plt = headless_pyplot()

    reg = body_regions()[case.region]
    t, f = decimate_max(rec, 10)
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax.plot(t, f, lw=1, label="instrument force")
    ax.axhline(reg.f_transient, color="r", ls="--", lw=0.8, label="transient limit")
    ax.axhline(reg.f_quasi_static, color="orange", ls="--", lw=0.8, label="quasi-static limit")
    if rec.contact_start_s is not None:
        ax.axvline(rec.contact_start_s + QUASI_STATIC_AFTER_S, color="grey", ls=":", lw=0.8,
                   label="contact + 0.5 s")
        if out.get("detect_s") is not None:
            ax.axvline(rec.contact_start_s + out["detect_s"], color="k", lw=0.8,
                       label="detection")
    ax.set_ylabel("force N")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"{case.id}: {'pass' if out['passed'] else 'FAIL'}", fontsize=9)
    bx.plot(sig["t"], np.gradient(sig["true_load_angle"], sig["t"]) * r, lw=1,
            label="contact-point speed")
    bx.axhline(closed * r, color="r", ls="--", lw=0.8, label="closed-form limit")
    bx.set_ylabel("m/s")
    bx.set_xlabel("t s")
    bx.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()


# --- Execution -------------------------------------------------------------------------------

def run_key(case: Case, base: ControllerConfig) -> tuple[Any, ...]:
    """What a run depends on: the commanded speed only through min(commanded, live limit)
    (the shaper and the approach both cap it there), so two cases with the same key are the
    same run."""
    speed = min(case.commanded, live_speed_limit(case_config(base, case)))
    plant = json.dumps(case.plant, sort_keys=True)
    return (case.region, case.contact, case.observer, case.draw, case.phase, speed, plant)


def run_cases(cases: list[Case], base: ControllerConfig, workers: int | None = None,
              scheduler: str | None = None, png: bool = True,
              progress: Progress | None = None) -> list[dict[str, Any]]:
    """Run every distinct case (``run_key``) once: on a Dask cluster at ``scheduler``, else
    on ``workers`` processes; a case whose run was already made gets that run's row."""
    keys = [run_key(c, base) for c in cases]
    first: dict[tuple[Any, ...], int] = {}
    for i, k in enumerate(keys):
        first.setdefault(k, i)
    unique = [cases[i] for i in first.values()]
    key_of = {cases[i].id: k for k, i in first.items()}
    try:
        rows = _run_unique(unique, base, workers, scheduler, png, progress)
    except KeyboardInterrupt as exc:  # the cases of the runs finished so far go with it
        exc.partial_rows = _labelled(cases, keys, {key_of[r["id"]]: r for r in finished(exc)})
        raise
    return _labelled(cases, keys, dict(zip(first, rows, strict=True)))


def _labelled(cases: list[Case], keys: list[tuple[Any, ...]],
              by_key: dict[tuple[Any, ...], dict[str, Any]]) -> list[dict[str, Any]]:
    """Each case whose run is in ``by_key`` with that run's row, under the case's labels."""
    out = []
    for c, k in zip(cases, keys, strict=True):
        row = by_key.get(k)
        if row is None:
            continue
        if row["id"] != c.id:  # the same run under another case's labels
            row = {**row, "id": c.id, "speed_label": c.speed_label,
                   "commanded_rad_s": c.commanded, "nominal": c.nominal, "shared_run": True}
        out.append(row)
    return out


def _run_unique(cases: list[Case], base: ControllerConfig, workers: int | None,
                scheduler: str | None, png: bool,
                progress: Progress | None) -> list[dict[str, Any]]:
    if scheduler:
        return _run_dask(cases, base, scheduler, png, progress)
    if workers is not None and workers < 1:
        raise UsageError("--workers must be >= 1")
    return fan_out(run_case, [(c, base, png) for c in cases], workers, progress)


def _run_dask(cases: list[Case], base: ControllerConfig, address: str, png: bool,
              progress: Progress | None) -> list[dict[str, Any]]:
    client, as_completed = connect(address)
    try:
        futs = {client.submit(run_case, c, base, png, pure=False): i for i, c in
                enumerate(cases)}
        return collect(futs, len(cases), as_completed(list(futs)), progress)
    finally:
        client.close()


# --- Report ----------------------------------------------------------------------------------


def _min_margin(rows: list[dict[str, Any]]) -> tuple[bool, float | None]:
    """Whether every row keeps BAR_MARGIN_PCT, and the lowest margin (None: no row)."""
    fm = [force_margin(r) for r in rows]
    ok = bool(fm) and all(m is not None and m >= BAR_MARGIN_PCT for m in fm)
    return ok, min((m for m in fm if m is not None), default=None)


def summarise(rows: list[dict[str, Any]], wall_s: float, workers: str) -> dict[str, Any]:
    """Counts and the issue's bars over the rows: nominal speed on the nominal plant (every
    phase) and on the mismatched plants, separately."""
    nom_ok, nom_min = _min_margin([r for r in rows if r["nominal"] and r["draw"] == 0])
    mc_rows = [r for r in rows if r["nominal"] and r["draw"] > 0]
    mc_ok, mc_min = _min_margin(mc_rows)
    speed = [abs(r["speed_err_pct"]) for r in rows if r["speed_err_pct"] is not None
             and r["speed_label"] != "nominal"]
    det = [r["detect_s"] for r in rows if r["detect_s"] is not None]
    rel = [r["release_s"] for r in rows if r.get("release_s") is not None]
    false = [r["id"] for r in rows if r.get("false_trigger")]
    return {
        "cases": len(rows), "passed": sum(r["passed"] for r in rows),
        "failures": sum(not r["passed"] for r in rows),
        "runs": sum(not r.get("shared_run") for r in rows), "wall_s": wall_s,
        # CPU seconds of the distinct runs: wall time on idle cores is about this / cores
        "cpu_s": sum(r.get("cpu_s", 0.0) for r in rows if not r.get("shared_run")),
        "workers": workers, "phases": len({r["phase"] for r in rows if r["draw"] == 0}),
        "monte_carlo_draws": len({r["draw"] for r in mc_rows}),
        "false_triggers": false,
        "bars": {
            "nominal_margin_ge_10pct": nom_ok, "nominal_min_margin_pct": nom_min,
            "mismatch_margin_ge_10pct": mc_ok if mc_rows else None,
            "mismatch_min_margin_pct": mc_min,
            "speed_limit_within_1pct": bool(speed) and max(speed) <= SPEED_TOL_PCT,
            "max_speed_err_pct": max(speed, default=None),
            "detection_lt_0_5s": len(det) == len(rows) and max(det, default=0) < DETECT_MAX_S,
            "max_detect_s": max(det, default=None),
            "no_false_trigger": not false,
            "clamp_release_le_0_5s": all(r["checks"].get("release", True) for r in rows),
            "max_release_s": max(rel, default=None),
            "clamp_after_detect_ok": all(r["checks"].get("after_detect", True) for r in rows),
        },
    }


def report_markdown(rows: list[dict[str, Any]], summary: dict[str, Any]) -> str:
    """The Markdown report: the bars, then one table row per case with its PNG."""
    b = summary["bars"]
    lines = [
        "# ISO/TS 15066 collision campaign", "",
        *([f"**Interrupted {summary['interrupted']}.**", ""] if "interrupted" in summary
          else []),
        f"{summary['passed']} of {summary['cases']} cases pass ({summary['runs']} distinct "
        f"runs); wall time {summary['wall_s']:.1f} s on {summary['workers']}. Nominal plant: "
        f"{summary['phases']} contact phases per case, spread over one loop tick; "
        f"{summary['monte_carlo_draws']} mismatched plants (hil.mismatch) per nominal-speed "
        "case, one phase each.", "",
        "Pass rule (instrument): peak force <= transient limit, force from contact + 0.5 s <= "
        "quasi-static limit, each the lower of the force limit and the pressure limit x the "
        "contact area (the binding one); impact speed <= closed-form "
        f"limit + {SPEED_TOL_PCT:g} %, detection < {DETECT_MAX_S:g} s and not before contact "
        "(a false trigger fails); clamping (device) also: "
        "force after detection <= quasi-static limit, released (force < "
        f"{RELEASE_LEVEL:.0%} of the quasi-static limit) within {RELEASE_MAX_S:g} s. "
        "Margin = (limit - value) / limit, against the binding limit. Energy F^2/(2K) against "
        "F_T^2/(2K) is information only (it ranks like the force).", "",
        "| bar | holds | figure |", "|---|---|---|",
        f"| nominal speed, nominal plant, every phase: >= {BAR_MARGIN_PCT:g} % margin | "
        f"{_yn(b['nominal_margin_ge_10pct'])} | min {dash(b['nominal_min_margin_pct'], '.1f')}"
        " % |",
        f"| nominal speed, mismatched plants: >= {BAR_MARGIN_PCT:g} % margin | "
        f"{_yn(b['mismatch_margin_ge_10pct'])} | min "
        f"{dash(b['mismatch_min_margin_pct'], '.1f')} % |",
        f"| no collision flagged before contact | {_yn(b['no_false_trigger'])} | "
        f"{len(summary['false_triggers'])} false triggers |",
        f"| impact speed = live limit (margin x closed form) within {SPEED_TOL_PCT:g} % "
        f"(commanded above it) | "
        f"{_yn(b['speed_limit_within_1pct'])} | max {dash(b['max_speed_err_pct'], '.2f')} % |",
        f"| detection < {DETECT_MAX_S:g} s | {_yn(b['detection_lt_0_5s'])} | max "
        f"{dash(b['max_detect_s'], '.0f', 1e3)} ms |",
        f"| clamping: force after detection <= quasi-static | "
        f"{_yn(b['clamp_after_detect_ok'])} | |",
        f"| clamping: release <= {RELEASE_MAX_S:g} s | {_yn(b['clamp_release_le_0_5s'])} | "
        f"max {dash(b['max_release_s'], '.0f', 1e3)} ms |", "",
        "| case | speed | v_cmd rad/s | v_impact / v_lim rad/s | peak N (margin %, binding) | "
        "after 0.5 s N (margin %) | energy margin % (info) | detect ms | "
        "after detection N (margin %) | release ms | result |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        p, m = r["pass_rule"], r["margins_pct"]
        after = ("-" if r["contact"] != "device" or r.get("after_detect_n") is None else
                 f"{r['after_detect_n']:.0f} ({dash(m.get('after_detect'), '.0f')})")
        rel = dash(r.get("release_s"), ".0f", 1e3) if r["contact"] == "device" else "-"
        lines.append(
            f"| {_link(r)} | {r['speed_label']} | "
            f"{r['commanded_rad_s']:.3f} | {dash(r.get('impact_speed_rad_s'), '.3f')} / "
            f"{r['closed_form_rad_s']:.3f} | {p['peak_force']:.0f} ({dash(m['peak'], '.0f')}, "
            f"{p['peak_binding'] or '-'}) | "
            f"{p['quasi_static_force']:.0f} ({dash(m['quasi_static'], '.0f')}) | "
            f"{dash(m['energy_info'], '.0f')} | "
            f"{dash(r.get('detect_s'), '.0f', 1e3)} | {after} | {rel} | "
            f"{'pass' if r['passed'] else 'FAIL'} |")
    fails = [r for r in rows if not r["passed"]]
    if fails:
        lines += ["", "## Failures", ""]
        lines += [f"- {r['id']}: " + ", ".join(k for k, ok in r["checks"].items() if not ok)
                  + ("; " + "; ".join(r["notes"]) if r["notes"] else "") for r in fails]
    return "\n".join(lines) + "\n"


def _link(r: dict[str, Any]) -> str:
    return f"[{r['id']}](cases/{r['id']}.png)" if r.get("png") else r["id"]


def _yn(ok: bool) -> str:
    return "yes" if ok else "**no**"


def write_report(out: Path, rows: list[dict[str, Any]], summary: dict[str, Any]) -> Path:
    """report.md, campaign.json and cases/<id>.png under ``out``; the report's path."""
    (out / "cases").mkdir(parents=True, exist_ok=True)
    for r in rows:
        if r.get("png"):
            (out / "cases" / f"{r['id']}.png").write_bytes(r["png"])
    path = out / "report.md"
    path.write_text(report_markdown(rows, summary))
    (out / "campaign.json").write_text(json.dumps(to_json(rows, summary), indent=2))
    return path


def to_json(rows: list[dict[str, Any]], summary: dict[str, Any]) -> dict[str, Any]:
    """The summary and the rows without the PNG bytes."""
    return {"summary": summary, "cases": [{k: v for k, v in r.items() if k != "png"}
                                          for r in rows]}


def run_campaign(base: ControllerConfig, out: Path | None, cases: list[Case],
                 workers: int | None = None, scheduler: str | None = None,
                 progress: Progress | None = None) -> dict[str, Any]:
    """Run ``cases`` with the calibrated floors (``calibrated``) and write the report under
    ``out``; the JSON summary, which names the floors used."""
    t0 = time.perf_counter()
    base = calibrated(base, (c.observer for c in cases))
    where = f"Dask scheduler {scheduler}" if scheduler else \
        f"{workers or os.cpu_count() or 1} processes ({os.cpu_count()} cores)"
    try:
        rows = run_cases(cases, base, workers, scheduler, png=out is not None,
                         progress=progress)
    except KeyboardInterrupt as exc:  # report the cases run so far, marked as no verdict
        rows = getattr(exc, "partial_rows", [])
        if rows:
            summary = summarise(rows, time.perf_counter() - t0, where)
            summary["floors"] = dict(base.collision.floors)
            summary["interrupted"] = f"after {len(rows)} of {len(cases)} cases: no verdict"
            if out is not None:
                summary["report"] = str(write_report(out, rows, summary))
            exc.partial = to_json(rows, summary)  # type: ignore[attr-defined]
        raise
    summary = summarise(rows, time.perf_counter() - t0, where)
    summary["floors"] = dict(base.collision.floors)
    if out is not None:
        summary["report"] = str(write_report(out, rows, summary))
    return to_json(rows, summary)
