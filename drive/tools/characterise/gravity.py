"""``jointsense characterise gravity``: m g l_c, the angle offset and the sign, by a slow
bidirectional sweep.

The speed loop drives the link at a constant slow speed up and then down over
+-``--sweep`` degrees. While cruising, the motor torque is gravity plus a friction torque that
is constant per direction (seed 000 eq. 2.3, 2.2 at constant speed); the fit

    k_t i_q - cogging = a cos(theta_L) + b sin(theta_L) + c_up [up] + c_down [down]

(linear least squares, on the means over each whole motor revolution, so that cogging averages
out) takes the friction as one constant per direction, so that neither the nominal model's
gravity nor its friction enters. With tau_g = m g l_c cos(theta_L + theta_0):
m g l_c = i sqrt(a^2 + b^2), theta_0 = atan2(-b, a), and the sign of a says which way gravity
pulls. (c_up - c_down) / 2 is the friction at the sweep speed, their mean an even offset.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from drive.errors import UsageError
from drive.report import finite
from drive.tools.characterise import (
    Context,
    Implausible,
    Rig,
    SpeedPI,
    add_subcommand,
    check_plausible,
    cogging_torque,
    context,
    load_data,
    plan_value,
    plot,
    report,
    run_plan,
    stroke,
)
from drive.tools.characterise.fits import LOAD_LOSS_T, _cov_stderr, since_start
from firmware_py.config import MAX_GRAVITY_OFFSET

NONE_SE = 3.0  # standard errors of m g l_c within which it is none
NONE_FRICTION = 0.5  # of the sweep's friction at the link: the largest bound that reads as none
SE_FRICTION = 0.01  # of the sweep's friction at the link: a standard error always accepted
LOAD_LOSS_MIN = 0.01  # of the transmitted torque: a mesh loss worth a note (1 % of gravity)

SETTLE_S = 0.3  # s of cruise left out after the cruise starts
MIN_REVS = 16  # whole motor revolutions (both directions) for the fit on revolution means


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "gravity", "gravity torque, angle offset and sign by a slow "
                        "bidirectional sweep", __doc__)
    p.add_argument("--sweep", type=float, default=75.0, help="+-sweep, deg (default 75)")
    p.add_argument("--speed", type=float, default=0.3,
                   help="link speed of the sweep, rad/s (default 0.3)")
    p.add_argument("--cycles", type=int, default=1, help="up-and-down sweeps (default 1)")
    p.set_defaults(func=main)


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed."""
    sweep, speed = plan_value(plan["sweep_deg"], "--sweep"), plan_value(plan["speed"], "--speed")
    cycles = plan_value(plan["cycles"], "--cycles", integer=True)
    a_lo, a_hi = ctx.args.angle_range
    if not (sweep > 0 and a_lo < -sweep and sweep < a_hi):
        raise UsageError(f"--sweep {sweep:g} deg must be > 0 and inside --angle-range")
    if not 0 < speed <= ctx.args.max_speed / 2 or cycles < 1:
        raise UsageError(f"--speed must be in (0, {ctx.args.max_speed / 2:g}] rad/s and "
                         "--cycles >= 1")


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """Sweep k: up on even k, down on odd k; the first one starts from the low end."""
    d = 1.0 if k % 2 == 0 else -1.0
    end = math.radians(plan["sweep_deg"])
    pi = SpeedPI(rig.model, rig.dt)
    if d * (d * end - rig.now.load_angle) < 1.5 * end:
        rig.phase = 2
        stroke(rig, pi, -d * end, 1.0, 4.0)
    rig.phase = 1
    stroke(rig, pi, d * end, plan["speed"], 4.0)


def revolution_means(motor_angle: np.ndarray, up: np.ndarray, *signals: np.ndarray
                     ) -> tuple[np.ndarray, ...]:
    """``up`` and ``signals`` averaged over each whole motor revolution per direction: a
    cogging ripple not yet identified (or too fast to sample) averages out of the fit and of
    its R^2. Partial revolutions (a cruise's ends) are dropped. A sweep of fewer than
    MIN_REVS whole revolutions (a direct drive) is fitted sample by sample."""
    key = np.floor(motor_angle / (2.0 * math.pi)).astype(np.int64) * 2 + up.astype(np.int64)
    _, inv, n = np.unique(key, return_inverse=True, return_counts=True)
    full = n >= 0.9 * np.median(n)
    if full.sum() < MIN_REVS:
        return (*signals, up)
    means = [np.bincount(inv, v, n.size)[full] / n[full] for v in (up, *signals)]
    return (*means[1:], means[0])


def load_loss(th: np.ndarray, tau: np.ndarray, up: np.ndarray, x: np.ndarray, offset: float,
              h: float) -> tuple[float, float]:
    """A friction that grows with the torque the gearbox transmits (a mesh loss), as a share
    mu of it, and its standard error; the fit's own values are left as they are.

    Such a loss adds mu |tau_g| against the motion: an odd part (2 [up] - 1) |cos(theta_L +
    theta_0)| beside the fit's columns ``x``, fitted with them. Half the difference of its
    driving and back-driven shares is even, a cos(theta_L) term within +-90 deg: it scales
    the gravity found, by at most +-mu, and no sweep within that range tells it apart."""
    if not h > 0:
        return 0.0, math.inf
    x2 = np.column_stack([x, (2.0 * up - 1.0) * np.abs(np.cos(th + offset))])
    coef, *_ = np.linalg.lstsq(x2, tau, rcond=None)
    resid = tau - x2 @ coef
    se = _cov_stderr(x2, float(resid @ resid), tau.size)[1]
    return float(coef[-1] / h), float(se[-1] / h)


def fit_gravity(model: Any, cog: Any, data: dict[str, np.ndarray]) -> dict[str, Any]:
    """The fit of the module docstring on the cruising samples (after SETTLE_S)."""
    w, seg = data["w_target"], data["seg"]
    on = (data["phase"] == 1) & (w != 0)
    # a resumed sweep's segments restart the clock: a cruise starts at a new target or segment
    start = np.concatenate([[True], (w[1:] != w[:-1]) | (seg[1:] != seg[:-1])])
    m = on & (since_start(data["t"], start) >= SETTLE_S)
    if m.sum() < 200 or not ((w[m] > 0).any() and (w[m] < 0).any()):
        raise Implausible("gravity: too few cruising samples in both directions (widen "
                          "--sweep or lower --speed)")
    th = data["load_angle"][m]
    tau = model.kt * data["iq"][m]
    if cog.active:
        tau = tau - cogging_torque(cog, data["motor_angle"][m], data["motor_speed"][m])
    up = (w[m] > 0).astype(float)
    th, tau, up = revolution_means(data["motor_angle"][m], up, th, tau)
    x = np.column_stack([np.cos(th), np.sin(th), up, 1.0 - up])
    coef, *_ = np.linalg.lstsq(x, tau, rcond=None)
    resid = tau - x @ coef
    cov, se = _cov_stderr(x, float(resid @ resid), tau.size)
    a, b, c_up, c_dn = (float(v) for v in coef)
    i = model.ratio
    h, offset = math.hypot(a, b), math.atan2(-b, a)
    grad = np.array([a / h, b / h, 0.0, 0.0]) * i
    se_mgl = float(math.sqrt(max(grad @ cov @ grad, 0.0)))
    grad = np.array([b, -a, 0.0, 0.0]) / (h * h)  # of the offset atan2(-b, a)
    se_offset = float(math.sqrt(max(grad @ cov @ grad, 0.0)))
    tss = float(((tau - tau.mean()) ** 2).sum())
    loss, loss_se = load_loss(th, tau, up, x, offset, h)
    return {"mgl": i * h, "mgl_se": se_mgl, "offset": offset, "offset_se": se_offset,
            "load_loss": loss, "load_loss_se": loss_se,
            "sign": 1 if a >= 0 else -1, "friction_at_speed": 0.5 * (c_up - c_dn),
            "even_offset": 0.5 * (c_up + c_dn), "r2": 1.0 - float(resid @ resid) / tss
            if tss > 0 else 0.0, "rmse": float(np.sqrt(np.mean(resid**2))),
            "samples": int(m.sum()), "se": [float(v) for v in se]}


def main(args: argparse.Namespace) -> int:
    ctx = context(args, "gravity")
    plan = {"sweep_deg": args.sweep, "speed": args.speed, "cycles": args.cycles}
    path, plan = run_plan(ctx, plan, lambda p: 2 * p["cycles"], run_segment, check_plan)
    model = ctx.cfg.model
    data = load_data(path, "gravity")
    g = fit_gravity(model, ctx.cfg.cogging, data)
    common = {"link_com": model.link_com, "gravity": model.gravity,
              "friction_at_speed": g["friction_at_speed"], "even_offset": g["even_offset"],
              "r2": g["r2"], "rmse": g["rmse"], "samples": g["samples"],
              "unit": "m g l_c in N m at the link"}
    bound = NONE_SE * g["mgl_se"]
    friction_link = abs(g["friction_at_speed"]) * model.ratio  # what gravity is judged next to
    if g["mgl"] <= bound <= NONE_FRICTION * friction_link:
        # no gravity the sweep resolves (a horizontal axis): none, the bound its uncertainty
        note = (f"m g l_c {g['mgl']:.3g} N m is 0 within {bound:.2g} N m ({NONE_SE:g} "
                "standard errors), below half the sweep's friction: no gravity, link mass 0")
        res: dict[str, Any] = {"gravity_gain": 0.0, "gravity_gain_stderr": bound,
                               "gravity_gain_fit": g["mgl"], "offset_deg": 0.0, "sign": 1,
                               "link_mass": 0.0, **common, "notes": [note]}
        text = [f"gravity: none ({note})"]
    else:
        if g["sign"] < 0:
            raise Implausible("gravity pulls the link the wrong way (negative m g l_c): check "
                              "the load encoder's direction and zero")
        # 3 % of the value, or for a light link SE_FRICTION of the sweep's friction at the link
        # (what the compensation's error is next to): a relative error of a small value
        check_plausible("gravity m g l_c", g["mgl"], g["mgl_se"], hi=200.0,
                        rel_se=max(0.03, SE_FRICTION * friction_link / max(g["mgl"], 1e-300)),
                        r2=g["r2"], r2_min=0.95)
        if abs(g["offset"]) > MAX_GRAVITY_OFFSET:
            raise Implausible(f"gravity: angle offset {math.degrees(g['offset']):.1f} deg is "
                              f"above {math.degrees(MAX_GRAVITY_OFFSET):g} deg: re-zero the "
                              "angle (0 = horizontal), or the joint has a torque that varies "
                              "with angle besides gravity (a spring)")
        if not model.link_com * model.gravity > 0:
            raise Implausible(f"gravity: m g l_c = {g['mgl']:.4g} N m, but the config's "
                              "model.link_com x gravity is 0, so no link mass holds it: set "
                              "model.link_com (m) in --config")
        link_mass = g["mgl"] / (model.gravity * model.link_com)
        res = {"gravity_gain": g["mgl"], "gravity_gain_stderr": g["mgl_se"],
               "offset_deg": math.degrees(g["offset"]),
               "offset_deg_stderr": math.degrees(g["offset_se"]), "sign": g["sign"],
               "link_mass": link_mass, "load_loss": finite(g["load_loss"]),
               "load_loss_stderr": finite(g["load_loss_se"]), **common}
        mu, mu_se = g["load_loss"], g["load_loss_se"]
        if mu > LOAD_LOSS_T * mu_se and mu > LOAD_LOSS_MIN:
            res["notes"] = [f"friction grows with the torque the gearbox transmits: "
                            f"{100 * mu:.1f} +- {100 * mu_se:.1f} % of it (a mesh loss, which "
                            "the controller does not model): half the difference of its "
                            "driving and back-driven shares scales the gravity found, by up "
                            f"to +-{100 * mu:.0f} % (a sweep within +-90 deg cannot tell it "
                            "from the link's mass), and the friction steps read its mean over "
                            "the load as Coulomb friction"]
        text = [f"gravity: m g l_c = {g['mgl']:.5g} +- {g['mgl_se']:.2g} N m at the link, "
                f"offset {res['offset_deg']:.3f} +- {res['offset_deg_stderr']:.2g} deg (r2 "
                f"{g['r2']:.4f}, {g['samples']} samples); link_mass {link_mass:.4g} kg at "
                f"link_com {model.link_com:g} m"]

    def draw(fig: Any) -> None:
        ax = fig.add_subplot(111)
        on = data["phase"] == 1
        th = data["load_angle"][on]
        ax.plot(np.degrees(th), model.kt * data["iq"][on] * model.ratio, ",", alpha=0.5,
                label="k_t i_q i (sweeps)")
        ts = np.linspace(th.min(), th.max(), 200)
        ax.plot(np.degrees(ts), res["gravity_gain"] * np.cos(ts + math.radians(
            res["offset_deg"])), "k", lw=1.5, label="identified gravity")
        ax.set_xlabel("link angle, deg")
        ax.set_ylabel("torque at the link, N m")
        ax.set_title(f"m g l_c = {res['gravity_gain']:.4g} N m, offset "
                     f"{res['offset_deg']:.2f} deg")
        ax.legend()
        ax.grid(True)

    plot(ctx, "gravity", draw)
    p = ctx.plant
    truth = {"gravity_gain": p.link.mass * p.link.gravity * p.link.com}
    return report(ctx, res, truth, text)
