"""``jointsense characterise backlash``: rotate the input with the output held (thesis method).

On the HIL the output is held by the HIL; on a real drive the user clamps it and says so with
``--output-clamped``. A motor-side position loop sweeps the motor slowly back and forth,
reversing when the torque reaches +-``--torque``. Within one sweep direction the friction
torque tau_f is constant, so the motor torque is tau_f + (K_s/i) (theta_M/i -+ b/2) on the two
flanks (seed 000 eq. 2.4): the gap is crossed at tau = tau_f, and the two flank lines meet that
torque i b apart in motor angle (``fit_backlash``), free of friction. The torque is the commanded
current's, and each flank's samples are chosen by angle, not by the noisy torque.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from drive.errors import UsageError
from drive.tools.characterise import (
    Context,
    PositionPID,
    Rig,
    add_subcommand,
    check_motor,
    check_plausible,
    cogging_torque,
    context,
    identified_friction,
    load_data,
    plan_value,
    plot,
    report,
    run_plan,
)

MARGIN = 0.15  # of --torque: samples this far from the gap's friction torque are on a flank
REACH = 0.45  # of --torque: flank samples used, up to this far from the gap's torque
SMOOTH = 25  # samples of the moving mean that sorts samples onto the flanks
SETTLE_S = 0.05  # s after each reversal left out of the fit, at most
# of a sweep's duration, at most, left out after its reversal: a stiff gearbox (a harmonic
# drive) unloads the last flank within a few ticks of it
SETTLE_FRACTION = 0.2
FOLLOW = 0.05  # of --torque: the measured current's largest mean distance from the command
RESELECT = 2  # passes that select the flank samples by angle from the previous pass's line
# the largest standard error of K_s over its four flanks, of the value: flanks that disagree
# by some 20 % are not one spring (the commissioning's bar on K_s is 10 %)
K_S_REL_SE = 0.1
ZERO_STD_COUNTS = 2.0  # motor counts: the largest standard error that can read a gap as none


class SparseFlanks(UsageError):
    """Flanks too short to measure at this reversal torque: too few samples on one (a gearbox
    stiff at the motor, a low ratio or a harmonic drive, crosses it within a few motor counts),
    or four slopes that disagree on K_s."""


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "backlash", "backlash with the output held", __doc__)
    p.add_argument("--cycles", type=int, default=3, help="back-and-forth cycles (default 3)")
    p.add_argument("--torque", type=float, default=0.1,
                   help="reversal torque, N m at the motor (default 0.1)")
    p.add_argument("--speed", type=float, default=0.5,
                   help="motor speed of the sweep, rad/s (default 0.5)")
    p.add_argument("--output-clamped", action="store_true",
                   help="on a real drive: the output is mechanically clamped")
    p.set_defaults(func=main)


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed."""
    if (plan_value(plan["cycles"], "--cycles", integer=True) < 1
            or plan_value(plan["torque"], "--torque") <= 0
            or plan_value(plan["speed"], "--speed") <= 0):
        raise UsageError("--cycles must be >= 1, --torque and --speed > 0")
    check_motor(ctx, plan["torque"], plan["speed"])


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """Cycle k: sweep positive to +torque, then negative to -torque."""
    if rig.hil is not None:
        rig.hil.u.hold_output = True
    pid = PositionPID(rig.model, rig.dt)
    pid.integral = rig.iq_cmd * rig.model.kt
    th_ref = rig.now.motor_angle
    rig.phase = 1
    for d in (1.0, -1.0):
        w = d * plan["speed"]
        rig.w_target = w
        while d * (rig.iq_cmd * rig.model.kt - rig.cogging_motor()) < \
                plan["torque"]:
            th_ref += w * rig.dt
            now = rig.now
            tau = pid.update(th_ref, w, now.motor_angle, now.motor_speed)
            rig.step(rig.iq_for(tau + rig.cogging_motor()))


def fit_backlash(model: Any, d: dict[str, np.ndarray], torque: float, cog: Any = None,
                 friction: Any = None) -> dict[str, float]:
    """Backlash (rad at the link) and K_s from the quasi-static flank samples.

    Per sweep direction the gap is crossed at the friction torque g: the configured friction
    at the sweep's speed (``friction``, the friction step's fit when commissioning), else the
    mode of the torque histogram (the torque stays there while the angle runs through the gap;
    not so where a soft flank outlasts a small gap); samples between
    MARGIN and REACH times ``torque`` above or below g are on the + or - flank, first by the
    smoothed torque, then RESELECT times by angle through the last line. A line per flank,
    evaluated at g, gives the flank's contact angle; the gap between them is i b. The first
    SETTLE_S after each reversal (stick and release), at most SETTLE_FRACTION of a sweep, are
    left out, and samples where the angle has not advanced with the sweep over SMOOTH samples."""
    # the commanded current: the current loop follows it within a fraction of a tick, and the
    # measured current's noise would set the error of a small gap (+-15 % at 6e-5 rad)
    tau, th = model.kt * d["iq_cmd"], d["motor_angle"]
    if cog is not None and cog.active:
        tau = tau - cogging_torque(cog, d["motor_angle"], d["motor_speed"])
    sel = np.convolve(tau, np.ones(SMOOTH) / SMOOTH, mode="same")  # selection only
    s = np.sign(d["w_target"])
    turn = np.concatenate([[True], s[1:] != s[:-1]])
    idx = np.arange(s.size)
    since = idx - np.maximum.accumulate(np.where(turn, idx, 0))
    h = float(np.median(np.diff(d["t"])))
    sweeps = np.diff(np.flatnonzero(turn))  # samples per sweep (the last one is open)
    settle = min(SETTLE_S, SETTLE_FRACTION * h * float(np.median(sweeps))) if sweeps.size \
        else SETTLE_S
    # moving with the sweep: the angle has advanced over the last SMOOTH samples (a slow sweep
    # moves a count only every few ticks; the samples of one tick's count would be a biased few)
    back = np.concatenate([np.full(SMOOTH, th[0]), th[:-SMOOTH]])
    ok = ((d["phase"] == 1) & (np.sign(th - back) == s)
          & (since * h > settle) & (np.abs(tau) < 0.97 * torque))
    gaps, slopes, r2s = [], [], []
    for sd in (1.0, -1.0):
        k = ok & (s == sd)
        if k.sum() < 50:
            raise UsageError("backlash: too few moving samples (raise --torque or --cycles)")
        lag = abs(float(np.mean(d["iq"][k] - d["iq_cmd"][k])))
        if model.kt * lag > FOLLOW * torque:
            raise UsageError(f"backlash: the measured current stays {lag:.3g} A from the "
                             "command on average: is the drive's current loop saturated?")
        if friction is not None and friction.enabled and friction.coulomb > 0:
            g = friction.torque(float(np.median(d["motor_speed"][k])))
        else:
            counts, edges = np.histogram(tau[k], bins=np.arange(-torque, torque, 0.02 * torque))
            g = 0.5 * (edges[np.argmax(counts)] + edges[np.argmax(counts) + 1])
        at = []
        for lo, hi in ((g + MARGIN * torque, g + REACH * torque),
                       (g - REACH * torque, g - MARGIN * torque)):
            kk = k & (sel > lo) & (sel < hi)
            for n in range(RESELECT + 1):
                if kk.sum() < 20:
                    raise SparseFlanks("backlash: too few samples on a flank (raise "
                                       "--torque?)")
                a, c = np.polyfit(th[kk], tau[kk], 1)  # the angle is the exact one
                if not a > 0:
                    raise UsageError("backlash: a flank's torque does not rise with the angle")
                if n < RESELECT:  # the flank again, by angle: a selection on the noisy torque
                    # flattens the line and moves its contact angle out (+40 % at 6e-5 rad)
                    kk = k & (np.abs(th - ((lo + hi) / 2 - c) / a) < (hi - lo) / (2 * a))
            res = tau[kk] - (a * th[kk] + c)
            r2s.append(1.0 - float(res @ res) / max(float(np.var(tau[kk]) * kk.sum()), 1e-300))
            at.append((g - c) / a)
            slopes.append(1.0 / a)
        gaps.append(at[0] - at[1])
    i = model.ratio
    k_s = float(i * i / np.mean(slopes))
    # the standard error of the mean compliance over the four flanks, taken to K_s = i^2 / it
    k_s_std = k_s * float(np.std(slopes, ddof=1) / math.sqrt(len(slopes)) / np.mean(slopes))
    return {"backlash": float(np.mean(gaps) / i), "k_s": k_s, "k_s_std": k_s_std,
            "backlash_std": float(np.std(gaps) / i), "flank_r2_min": float(min(r2s)),
            "samples": int(ok.sum())}


def main(args: argparse.Namespace) -> int:
    ctx = context(args, "backlash")
    if not ctx.on_hil and not args.output_clamped:
        raise UsageError("on a real drive, clamp the output and pass --output-clamped")
    plan = {"cycles": args.cycles, "torque": args.torque, "speed": args.speed}
    path, plan = run_plan(ctx, plan, lambda p: p["cycles"], run_segment, check_plan)
    model = ctx.cfg.model
    data = load_data(path, "backlash")
    res: dict[str, Any] = fit_backlash(model, data, plan["torque"], ctx.cfg.cogging,
                                       identified_friction(ctx.cfg))
    count = 2.0 * math.pi / model.motor_cpr / model.ratio  # one motor count at the link
    bound = 2.0 * max(res["backlash_std"], count)
    if abs(res["backlash"]) <= bound and res["backlash_std"] <= ZERO_STD_COUNTS * count:
        # no gap the motor encoder resolves (a harmonic drive, a direct drive): 0 within two
        # standard errors (or counts), which is its uncertainty; a relative error of a value
        # this small means nothing
        res["notes"] = [f"backlash {res['backlash']:.3g} rad (std {res['backlash_std']:.2g}) "
                        f"is 0 within {bound:.2g} rad at the link (one motor count "
                        f"{count:.3g} rad): none resolved, written as 0"]
        res["backlash_fit"], res["backlash"], res["backlash_std"] = res["backlash"], 0.0, bound
    else:
        check_plausible("backlash", res["backlash"], res["backlash_std"],  # the mean's se (n = 2)
                        lo=0.0, hi=0.05, rel_se=0.2)
    check_plausible("k_s", res["k_s"], lo=0.0, hi=1e7)
    if not res["k_s_std"] <= K_S_REL_SE * res["k_s"]:
        raise SparseFlanks(f"backlash: the four flanks disagree on K_s ({res['k_s']:.4g} N m/rad"
                           f", standard error {res['k_s_std']:.2g}, above "
                           f"{100 * K_S_REL_SE:.0f} %; raise --torque?)")
    res["backlash_arcmin"] = math.degrees(res["backlash"]) * 60.0
    res["unit"] = "backlash rad at the link, k_s N m/rad"

    def draw(fig: Any) -> None:
        ax = fig.add_subplot(111)
        ax.plot(model.kt * data["iq"], data["motor_angle"] / model.ratio * 1e3, lw=0.6)
        ax.set_xlabel("motor torque, N m")
        ax.set_ylabel("motor angle / i, mrad")
        ax.set_title(f"backlash {res['backlash'] * 1e3:.4g} mrad "
                     f"({res['backlash_arcmin']:.3g} arcmin), K_s {res['k_s']:.4g} N m/rad")
        ax.grid(True)

    plot(ctx, "backlash", draw)
    g = ctx.plant.gearbox
    text = [f"backlash: {res['backlash']:.4g} rad ({res['backlash_arcmin']:.3g} arcmin) at the "
            f"link, K_s {res['k_s']:.4g} +- {res['k_s_std']:.2g} N m/rad, from {res['samples']} "
            "moving samples"]
    return report(ctx, res, {"backlash": g.backlash, "k_s": g.k_s}, text)
