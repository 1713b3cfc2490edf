"""``jointsense characterise link``: the link's own inertia J_L from the gearbox twist.

The speed loop swings the link from ``--angle`` (theta = A (1 - cos w t), ``--freq`` Hz, A
from ``--accel``) for ``--cycles`` periods per segment. The link side carries no friction
(seed 000 eq. 2.2, 2.3): J_L theta_L'' = tau_s - tau_g, so with the load encoder the twist
torque tau_s = K_s (theta_M / i - theta_L - b) (eq. 2.4, b the part inside the play), less
the configured gravity, against the link acceleration gives J_L, free of the motor's
friction, cogging and inertia. K_s and the play are the configured ones (``characterise
backlash``), so this runs after that step. Both sides get one Savitzky-Golay low-pass over a
tenth of a period (scipy.signal.savgol_filter); the acceleration is the filtered load angle's
second difference. The slope uses the swing's reference acceleration as its instrument, so
the encoder's noise in the measured acceleration does not bias it towards 0. The motor-side
J_M i^2 is about 100 times J_L, so the torque steps of ``characterise inertia`` cannot tell
J_L apart; the twist can. A segment whose fit does not explain its data (R^2 below 0.9) is
dropped with a note. A J_L that is not positive, or whose standard error over the segments
is above 10 %, is refused. Needs the load encoder (``loop.use_load_encoder``).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from drive.errors import UsageError
from drive.tools.characterise import (
    Context,
    Implausible,
    Rig,
    SpeedPI,
    accel_most,
    add_subcommand,
    brake,
    check_plausible,
    context,
    fits,
    hold,
    load_data,
    nominal_gravity,
    plan_value,
    plot,
    report,
    rig_current,
    run_plan,
    segments,
    speed_tick,
    stroke,
)
from firmware_py.config import Model

FIT_R2 = 0.9  # a segment's fit below this explains too little of its twist torque
REL_SE = 0.1  # the largest standard error of J_L over the segments, of its value
SETTLE_CYCLES = 1  # periods at the start of each segment left out of the fit
J_L_MOST = 100.0  # kg m^2


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "link", "link inertia from the gearbox twist (load encoder)",
                       __doc__)
    p.add_argument("--reps", type=int, default=3, help="segments (default 3)")
    p.add_argument("--cycles", type=int, default=8,
                   help="periods per segment, the first one left out (default 8)")
    p.add_argument("--freq", type=float, default=3.0, help="swing frequency, Hz (default 3)")
    p.add_argument("--accel", type=float, default=None,
                   help="peak link acceleration, rad/s^2 (default: what 30 %% of the current "
                   "limit gives the configured inertia)")
    p.add_argument("--angle", type=float, default=0.0,
                   help="link angle the swing starts from, deg (default 0)")
    p.set_defaults(func=main)


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed."""
    if not ctx.cfg.loop.use_load_encoder:
        raise UsageError("characterise link needs the load encoder (loop.use_load_encoder)")
    if plan_value(plan["reps"], "--reps", integer=True) < 2:
        raise UsageError("--reps must be >= 2 (the standard error is their spread)")
    if plan_value(plan["cycles"], "--cycles", integer=True) < SETTLE_CYCLES + 2:
        raise UsageError(f"--cycles must be >= {SETTLE_CYCLES + 2}")
    freq = plan_value(plan["freq"], "--freq")
    if not 0.5 <= freq <= 20.0:
        raise UsageError(f"--freq must be in [0.5, 20] Hz, got {freq:g}")
    most = accel_most(ctx.cfg.model, rig_current(ctx))
    accel = plan_value(plan["accel"], "--accel")
    if not 0 < accel <= most:
        raise UsageError(f"--accel must be in (0, {most:.4g}] rad/s^2 (30 % of the current "
                         "limit on the configured inertia)")
    w = 2.0 * math.pi * freq
    if accel / w > ctx.args.max_speed:
        raise UsageError(f"--accel {accel:g} at --freq {freq:g} swings faster than "
                         f"--max-speed ({accel / w:.3g} rad/s)")
    lo, hi = ctx.args.angle_range
    swing = math.degrees(2.0 * accel / (w * w))
    angle = plan_value(plan["angle_deg"], "--angle")
    if not (lo < angle - swing and angle + swing < hi):
        raise UsageError(f"--angle {angle:g} deg and its swing of {swing:.3g} deg are not "
                         "inside --angle-range")


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """Segment k: to the angle, then the swing under the speed loop, then rest."""
    pi = SpeedPI(rig.model, rig.dt)
    rig.phase = 2
    if not math.isfinite(rig.client.fb.load_angle):
        raise UsageError("characterise link: the drive sends no load angle")
    stroke(rig, pi, math.radians(plan["angle_deg"]), 0.5, 4.0)
    w = 2.0 * math.pi * plan["freq"]
    amp = plan["accel"] / (w * w)
    rig.phase = 1
    for j in range(round(plan["cycles"] / plan["freq"] / rig.dt)):
        s = swing_phase(plan["freq"], rig.dt, j)
        speed_tick(rig, pi, amp * w * math.sin(s), amp * w * w * math.cos(s))
    rig.phase = 2
    brake(rig, pi, 4.0)
    hold(rig, pi, 0.1)


def swing_phase(freq: float, dt: float, j: Any) -> Any:
    """The swing's phase w t at its tick j (a number or an array): the reference the speed
    loop is given, and the fit's instrument."""
    return 2.0 * math.pi * freq * dt * (j + 1)


def twist_torque(k_s: float, backlash: float, twist: np.ndarray) -> np.ndarray:
    """K_s (twist - b), b the part of the twist inside the play (seed 000 eq. 2.4)."""
    h = 0.5 * backlash
    return k_s * (twist - np.clip(twist, -h, h))


def fit_segment(model: Model, d: dict[str, np.ndarray], freq: float, dt: float
                ) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(J_L, R^2, link acceleration, twist torque less gravity) of one segment's swing."""
    from scipy.signal import savgol_filter

    m = d["phase"] == 1
    th_l = d["load_angle"][m]
    win = max(7, 2 * round(0.05 / freq / dt) + 1)  # a tenth of a period, odd
    if th_l.size < 4 * win:
        raise fits.FitError("too few samples in the swing")
    # one low-pass on both sides of the link equation, so that what it leaves (the link mode,
    # cogging) leaves both alike; the acceleration is the filtered angle's second difference
    sm = savgol_filter(th_l, win, 3)
    acc = np.zeros_like(sm)
    acc[1:-1] = (sm[2:] - 2.0 * sm[1:-1] + sm[:-2]) / (dt * dt)
    y = savgol_filter(twist_torque(model.k_s, model.backlash,
                                   d["motor_angle"][m] / model.ratio - th_l)
                      - nominal_gravity(model, th_l), win, 3)
    keep = slice(max(win, round(SETTLE_CYCLES / freq / dt)), th_l.size - win)
    # the swing's reference acceleration is the instrument: the encoder's noise in the
    # measured acceleration would bias a least-squares slope towards 0, not this one
    ref = np.cos(swing_phase(freq, dt, np.arange(th_l.size)))[keep]
    acc, y = acc[keep], y[keep]
    a0, y0, z0 = acc - acc.mean(), y - y.mean(), ref - ref.mean()
    j_l = float(z0 @ y0 / (z0 @ a0))
    r2 = 1.0 - float(np.sum((y0 - j_l * a0) ** 2) / np.sum(y0**2))
    return j_l, r2, acc, y


def main(args: argparse.Namespace) -> int:
    ctx = context(args, "link")
    model = ctx.cfg.model
    accel = args.accel
    if accel is None:
        accel = accel_most(model, rig_current(ctx))
    plan = {"reps": args.reps, "cycles": args.cycles, "freq": args.freq, "accel": accel,
            "angle_deg": args.angle}
    path, plan = run_plan(ctx, plan, lambda p: p["reps"], run_segment, check_plan)
    fits_, notes = [], []
    for k, d in segments(load_data(path, "link")):
        try:
            j_l, r2, acc, y = fit_segment(model, d, plan["freq"], ctx.cfg.dt)
        except fits.FitError as exc:
            notes.append(f"segment {k} dropped: {exc}")
            continue
        if r2 < FIT_R2:
            notes.append(f"segment {k} dropped: R^2 {r2:.3f} below {FIT_R2}")
            continue
        fits_.append((j_l, r2, acc, y))
    if len(fits_) < 2:
        raise Implausible("link: fewer than two segments could be fitted ("
                          + "; ".join(notes) + ")")
    j = np.array([f[0] for f in fits_])
    results: dict[str, Any] = {
        "j_l": float(j.mean()), "j_l_std": float(j.std()),
        "r2": float(min(f[1] for f in fits_)), "segments": len(fits_),
        "accel": plan["accel"], "unit": "kg m^2 at the link", "notes": notes,
    }
    check_plausible("link inertia J_L", results["j_l"], results["j_l_std"] / math.sqrt(j.size),
                    hi=J_L_MOST, rel_se=REL_SE)

    def draw(fig: Any) -> None:
        ax = fig.add_subplot(111)
        for _, _, acc, y in fits_:
            ax.plot(acc, y - y.mean(), ".", ms=1)
        a = np.array([min(f[2].min() for f in fits_), max(f[2].max() for f in fits_)])
        ax.plot(a, results["j_l"] * a, "k-", lw=1)
        ax.set_xlabel("link acceleration, rad/s^2")
        ax.set_ylabel("twist torque less gravity (mean removed), N m")
        ax.set_title(f"J_L = {results['j_l']:.4g} +- {results['j_l_std']:.2g} kg m^2")
        ax.grid(True)

    plot(ctx, "link", draw)
    truth = {"j_l": ctx.plant.link.j_l}
    text = [f"link ({len(fits_)} segments): J_L = {results['j_l']:.5g} +- "
            f"{results['j_l_std']:.2g} kg m^2, R^2 >= {results['r2']:.3f}"]
    return report(ctx, results, truth, text)
