"""``jointsense characterise friction``: constant-speed strokes, plateaus, fits, results file.

The link runs speed-controlled strokes (PI on the link speed) at a geometric grid of speeds,
each in both directions, over +-``stroke`` degrees, reversing at the ends (seed 003: 0.1 to
3 rad/s over +-65 deg). Gravity is compensated with the configured model: m g l cos(theta_L) / i
(and the [cogging] table, if any) is fed forward and subtracted from the measured motor
torque k_t i_q. Steady plateaus: ``fits.steady_plateaus`` (its criterion). The fits see only
the odd part of the plateaus (``fits.odd_part``: (tau(+w) - tau(-w)) / 2 per speed), so an
error of the gravity model, even in w over the symmetric strokes, cannot enter a fit nor its
model selection; the even part is reported. Fits at the motor side (N m vs motor rad/s):
Coulomb + viscous, Stribeck (seed 002 eq. 16), quadratic (seed 003 eq. 3 without its spring
term, which the odd part cannot hold); the model is chosen by ``fits.select_model`` (AIC
within 2, fewest parameters). Implausible results (negative, a standard error above 10 %,
R^2 below 0.98) stop with a one-line reason before anything is written. A friction that grows
with the transmitted torque, the load-dependent meshing loss that seed 000 section 3.4 found
unnecessary, is measured (``load_dependence``) and noted, not modelled.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from drive.errors import ConfigError, UsageError
from drive.report import finite
from drive.tools.characterise import (
    ACCEL_SHARE,
    Context,
    Implausible,
    Rig,
    SpeedPI,
    accel_most,
    add_subcommand,
    check_plausible,
    context,
    fits,
    load_data,
    nominal_gravity,
    out_file,
    plan_value,
    plot,
    report,
    rig_current,
    rig_for,
    run_plan,
    segments,
    stroke,
    torque_motor,
)
from firmware_py.friction import feedforward_from_config, write_results

SETTLE_S = 0.2  # plateau settle time after the cruise starts (steady_plateaus settle_s)
LOAD_SPAN = 0.2  # of a plateau's mean gravity torque: the spread that gives its load slope
LOAD_SHARE = 0.05  # of the Coulomb: a load-dependent share worth a note (its bar)
DEFAULT_ACCEL = 8.0  # rad/s^2 at the link, where the current limit allows it


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "friction", "friction sweep and fits (results file for the "
                        "controller)", __doc__)
    p.add_argument("--speeds", type=float, nargs=2, default=(0.1, 3.0), metavar=("MIN", "MAX"),
                   help="link speed range, rad/s (default 0.1 3)")
    p.add_argument("--n-speeds", type=int, default=10, help="grid points (geometric, default 10)")
    p.add_argument("--stroke", type=float, default=65.0, help="+-stroke, deg (default 65)")
    p.add_argument("--cruise", type=float, default=1.5,
                   help="longest cruise per stroke, s (default 1.5)")
    p.add_argument("--accel", type=float, help="link accel, rad/s^2 (default 8, or what 30 %% "
                   "of the current limit gives the model's inertia if that is less)")
    p.add_argument("--results", type=Path, help="results file (default OUT/friction.toml)")
    p.add_argument("--verify", type=float, metavar="SPEED", default=0.5,
                   help="link speed of the feedforward check strokes, rad/s (default 0.5; "
                   "0 skips the check)")
    p.set_defaults(func=main)


def make_plan(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    lo, hi = args.speeds
    if not 0 < lo < hi:
        raise UsageError(f"--speeds: need 0 < MIN < MAX, got {lo:g} {hi:g}")
    if args.n_speeds < 3:
        raise UsageError("--n-speeds must be >= 3 (the Stribeck fit needs 6 plateaus)")
    return {"speeds": [float(v) for v in np.geomspace(lo, hi, args.n_speeds)],
            "stroke_deg": args.stroke, "cruise_s": args.cruise,
            "accel": args.accel if args.accel is not None else min(
                DEFAULT_ACCEL, accel_most(ctx.cfg.model, rig_current(ctx)))}


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed (its speeds:
    at least 3, rising from above 0 to at most --max-speed)."""
    speeds = plan["speeds"]
    if not isinstance(speeds, list) or len(speeds) < 3:
        raise UsageError("--n-speeds must be >= 3 (the Stribeck fit needs 6 plateaus)")
    speeds = [plan_value(v, "--speeds") for v in speeds]
    if not (speeds[0] > 0 and speeds == sorted(set(speeds))):  # rising
        raise UsageError(f"--speeds: need 0 < MIN < MAX, got {speeds[0]:g} {speeds[-1]:g}")
    args = ctx.args
    if speeds[-1] > args.max_speed:
        raise UsageError(f"--speeds: MAX {speeds[-1]:g} rad/s is above --max-speed "
                         f"{args.max_speed:g}")
    stroke_deg = plan_value(plan["stroke_deg"], "--stroke")
    a_lo, a_hi = args.angle_range
    if not (stroke_deg > 0 and a_lo < -stroke_deg and stroke_deg < a_hi):
        raise UsageError(f"--stroke {stroke_deg:g} deg must be > 0 and inside --angle-range")
    if (plan_value(plan["cruise_s"], "--cruise") <= SETTLE_S
            or plan_value(plan["accel"], "--accel") <= 0):
        raise UsageError(f"--cruise must be > {SETTLE_S} s and --accel > 0")
    most = accel_most(ctx.cfg.model, rig_current(ctx))
    if plan["accel"] > most:
        raise UsageError(f"--accel {plan['accel']:g} rad/s^2 is above the {most:.4g} rad/s^2 "
                         f"that {ACCEL_SHARE:.0%} of the current limit gives the model's inertia")


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """Stroke k: speed k // 2, positive on even k; first move back if the room is short."""
    v = plan["speeds"][k // 2]
    d = 1.0 if k % 2 == 0 else -1.0
    end = math.radians(plan["stroke_deg"])
    accel = plan["accel"]
    pi = SpeedPI(rig.model, rig.dt)
    need = v * v / accel + v * plan["cruise_s"]
    if d * (d * end - rig.now.load_angle) < min(need, 2.0 * end - 0.05):
        rig.phase = 2
        stroke(rig, pi, -d * end, min(1.0, plan["speeds"][-1]), accel)
    rig.phase = 1
    stroke(rig, pi, d * end, v, accel, plan["cruise_s"])


# a stroke segment's samples, their torque less gravity and cogging, its plateaus
Stroke = tuple[dict[str, np.ndarray], np.ndarray, fits.Plateaus]
Strokes = list[Stroke]


def _strokes(rig_model: Any, data: dict[str, np.ndarray], cog: Any = None
             ) -> Iterator[Stroke]:
    """Per segment: its stroke samples, their torque less gravity and cogging, its plateaus."""
    for _, d in segments(data):
        m = d["phase"] == 1
        if m.sum() < 3:
            continue
        dd = {k: v[m] for k, v in d.items()}
        tau = torque_motor(rig_model, dd, cog)
        yield dd, tau, fits.steady_plateaus(dd["t"], dd["motor_speed"], tau, dd["w_target"],
                                            dd["motor_angle"], settle_s=SETTLE_S)


def plateaus(strokes: Strokes) -> fits.Plateaus:
    """Steady plateaus of every stroke (``_strokes``), concatenated."""
    parts = [pl for _, _, pl in strokes]
    if not parts:
        raise fits.FitError("no steady plateau in the recording")
    return fits.Plateaus(*(np.concatenate([getattr(p, f.name) for p in parts])
                           for f in dataclasses.fields(fits.Plateaus)))


def load_dependence(rig_model: Any, strokes: Strokes) -> tuple[float, float, float, int]:
    """A friction that grows with the torque the gearbox transmits (a mesh loss): (mu, its
    standard error, the mean transmitted torque |g| at the motor, plateaus used).

    Within each plateau whose gravity varies by LOAD_SPAN of its mean, the slope b of the
    torque on |g| = |m g l_c cos(theta_L + offset)| / i; a mesh loss adds mu |g| against the
    motion, so b = mu sign(w) + e, where e is even in w (an error of the gravity model), and
    mu is the odd part over the plateaus, its standard error from their spread."""
    b, s, g_mean = [], [], []
    for dd, tau, pl in strokes:
        for k in range(len(pl)):
            sel = (dd["t"] >= pl.t_start[k]) & (dd["t"] <= pl.t_end[k])
            g = np.abs(nominal_gravity(rig_model, dd["load_angle"][sel])) / rig_model.ratio
            if g.size < 3 or not np.ptp(g) >= LOAD_SPAN * np.mean(g) > 0:
                continue
            b.append(np.polyfit(g, tau[sel], 1)[0])
            s.append(math.copysign(1.0, pl.w_target[k]))
            g_mean.append(float(np.mean(g)))
    x = np.column_stack([s, np.ones(len(s))])
    if len(b) < 4 or abs(x[:, 0].sum()) == len(b):  # both directions, and a spread to judge
        return 0.0, math.inf, 0.0, len(b)
    coef, *_ = np.linalg.lstsq(x, np.array(b), rcond=None)
    resid = np.array(b) - x @ coef
    se = fits._cov_stderr(x, float(resid @ resid), len(b))[1]
    return float(coef[0]), float(se[0]), float(np.mean(g_mean)), len(b)


def verify(ctx: Context, results: Path, speed: float, accel: float) -> dict[str, float]:
    """PI correction RMS on cruise, without and with the results file's feedforward."""
    ff = feedforward_from_config(dataclasses.replace(ctx.cfg.friction, file=str(results)))
    end = math.radians(ctx.args.stroke)
    rms: dict[str, float] = {}
    for name, law in (("without", None), ("with", ff)):
        rig = rig_for(ctx)
        corr: list[float] = []

        def ffun(v_ref: float, law: Any = law, rig: Rig = rig, corr: list[float] = corr
                 ) -> float:
            if rig.w_target:
                corr.append(rig.pi)
            return law.torque(v_ref * rig.model.ratio) if law is not None else 0.0

        with rig.session():
            pi = SpeedPI(rig.model, rig.dt)
            stroke(rig, pi, -end, 1.0, accel)
            for d in (1.0, -1.0):
                stroke(rig, pi, d * end, speed, accel, ctx.args.cruise, ffun)
        ctx.sim_s += rig.ticks * rig.dt
        skip = round(SETTLE_S / rig.dt)
        rms[name] = float(np.sqrt(np.mean(np.square(corr[skip:])))) / rig.model.kt
    return {"speed": speed, "pi_rms_a_without": rms["without"], "pi_rms_a_with": rms["with"],
            "reduction_pct": 100.0 * (1.0 - rms["with"] / rms["without"])}


def main(args: argparse.Namespace) -> int:
    ctx = context(args, "friction")
    if not 0.0 <= args.verify <= args.max_speed:
        raise UsageError(f"--verify {args.verify:g} rad/s must be in 0..--max-speed "
                         f"({args.max_speed:g}; 0 skips the check)")
    plan = make_plan(args, ctx)
    out = out_file(args.results or ctx.out / "friction.toml", "--results")
    path, plan = run_plan(ctx, plan, lambda p: 2 * len(p["speeds"]), run_segment, check_plan)
    model = ctx.cfg.model
    strokes = list(_strokes(model, load_data(path, "friction"), ctx.cfg.cogging))
    pl = plateaus(strokes)
    w, tau, even, dropped = fits.odd_part(pl)
    if w.size < 3:
        raise Implausible(f"friction: only {w.size} speeds have a plateau in both directions")
    cands = {"coulomb_viscous": fits.fit_coulomb_viscous(w, tau)}
    if w.size >= 4:  # with its optional viscous term it has 3 parameters
        cands["quadratic"] = fits.fit_quadratic_spring(w, np.zeros_like(w), tau, spring=False)
    if w.size >= 6:
        cands["stribeck"] = fits.fit_stribeck(w, tau)
    chosen = cands[fits.select_model(cands)]
    check_plausible("friction.coulomb", chosen.params["coulomb"], chosen.stderr["coulomb"],
                    hi=1.0, r2=chosen.r2, r2_min=0.98)
    if chosen.params["viscous"] > 0:
        check_plausible("friction.viscous", chosen.params["viscous"], chosen.stderr["viscous"],
                        hi=1.0, rel_se=0.25)
    mu, mu_se, g_mean, used = load_dependence(model, strokes)
    share = mu * g_mean / chosen.params["coulomb"]
    notes = []
    if mu > fits.LOAD_LOSS_T * mu_se and share > LOAD_SHARE:
        notes.append(f"friction grows with the torque the gearbox transmits: {100 * mu:.1f} "
                     f"+- {100 * mu_se:.1f} % of it over {used} plateaus (a mesh loss, which "
                     f"the feedforward does not model); the Coulomb written is the strokes' mean, "
                     f"of which that loss is {100 * share:.0f} %")
    meta = {"source": f"jointsense characterise friction ({'HIL' if ctx.on_hil else 'drive'})",
            "note": "motor side; odd part; configured gravity m g l cos(theta_L) subtracted"}
    try:
        write_results(out, chosen.to_params("motor", model.ratio), fits.fit_info(chosen, cands),
                      meta)
    except OSError as exc:
        raise ConfigError(f"--results {out}: cannot write ({exc.strerror or exc}); the measured "
                          f"data is kept in {path} (--resume it)") from None
    ctx.files["results"] = str(out)
    results: dict[str, Any] = {k: finite(v) for k, v in chosen.params.items()}
    results.update(model=chosen.model, plateaus=len(pl), speeds=int(w.size), side="motor",
                   even_offset=float(np.mean(even)), dropped_speeds=dropped,
                   stderr={k: finite(v) for k, v in chosen.stderr.items()}, fit=chosen.stats(),
                   candidates={n: r.stats() for n, r in cands.items()},
                   load_loss=finite(mu), load_loss_stderr=finite(mu_se), notes=notes)
    if args.verify > 0:
        results["feedforward_check"] = verify(ctx, out, args.verify, plan["accel"])

    def draw(fig: Any) -> None:
        ax = fig.add_subplot(111)
        ax.errorbar(pl.w_mean, pl.tau_mean, yerr=pl.tau_std, fmt="o", ms=3, label="plateaus")
        ax.plot(w, tau, "ks", ms=4, label="odd part (fitted)")
        ws = np.linspace(w.min(), w.max(), 400)
        for name, r in cands.items():
            ax.plot(ws, r.predict(ws, np.zeros_like(ws)), lw=2 if r is chosen else 1,
                    label=f"{name} (AIC {r.aic:.0f}){' chosen' if r is chosen else ''}")
        ax.set_xlabel("motor speed, rad/s")
        ax.set_ylabel("friction torque at the motor, N m")
        ax.legend()
        ax.grid(True)

    plot(ctx, "friction", draw)
    fr = ctx.plant.gearbox.friction
    truth = {"coulomb": fr.coulomb, "viscous": fr.viscous}
    if chosen.model == "stribeck":
        truth.update(stiction=fr.stiction, stribeck_speed=fr.stribeck_speed)
    text = [f"friction: model {chosen.model} from the odd part of {len(pl)} plateaus at "
            f"{w.size} speeds (r2 {chosen.r2:.4f}), motor side:"]
    if dropped:
        text.append(f"  dropped speeds (a plateau in one direction only): {dropped}")
    text += [f"  note: {n}" for n in notes]
    text += [f"  {k} = {v:.6g} +- {chosen.stderr[k]:.2g}" for k, v in chosen.params.items()]
    if "feedforward_check" in results:
        fc = results["feedforward_check"]
        text.append(f"feedforward check at {fc['speed']:g} rad/s: PI correction RMS "
                    f"{fc['pi_rms_a_without']:.4f} A without, {fc['pi_rms_a_with']:.4f} A with "
                    f"({fc['reduction_pct']:.1f} % less)")
    return report(ctx, results, truth, text)
