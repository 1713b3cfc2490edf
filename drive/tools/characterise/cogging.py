"""``jointsense characterise cogging``: a motor-angle torque lookup table (seed 003).

A stiff motor-side position loop turns the motor slowly at constant speed through ``--revs``
revolutions each way; the torque it needs, less nominal gravity and a quadratic trend in the
motor angle (friction, a spring rate, the gravity model's error) per direction, is binned over
one of ``--periods`` cogging periods per revolution (1: the whole revolution) and the two
directions are averaged (friction is odd in speed and cancels). A direct drive whose range is
less than a revolution (seed 003's joints) sweeps a few periods: ``--periods 48 --revs 0.1``.
The table (``cogging_table.csv``) is what the controller's ``[cogging] file`` loads, with the
same ``periods``. The dominant harmonic is reported as amplitude * sin(periods * theta_M +
phase), fitted by least squares on the table at that harmonic.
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
    PositionPID,
    Rig,
    add_subcommand,
    check_motor,
    context,
    load_data,
    plan_value,
    plot,
    report,
    run_plan,
    segments,
    torque_motor,
)

TWO_PI = 2.0 * math.pi
RAMP_S = 0.5  # speed ramp at the start of a sweep, left out of the table


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "cogging", "cogging torque table over the motor angle", __doc__)
    p.add_argument("--revs", type=float, default=1.0, help="motor revolutions per direction")
    p.add_argument("--speed", type=float, default=0.25, help="motor speed, rad/s (default "
                   "0.25: the ripple stays slow, so the motor inertia hardly enters the table)")
    p.add_argument("--bins", type=int, help="table entries per period (default 1024 per "
                   "revolution, 32 per period when --periods > 1)")
    p.add_argument("--periods", type=int, default=1,
                   help="cogging periods per motor revolution the table spans one of (default 1)")
    p.set_defaults(func=main)


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed."""
    periods = plan_value(plan["periods"], "--periods", integer=True)
    speed = plan_value(plan["speed"], "--speed")
    bins = plan_value(plan["bins"], "--bins", integer=True)
    if not 1 <= periods <= 1000 or speed <= 0 or bins < 16:
        raise UsageError("--periods must be in 1..1000, --speed > 0, --bins >= 16")
    check_motor(ctx, 0.0, speed)
    revs = plan_value(plan["revs"], "--revs", most=1000.0)
    if revs * periods < min(periods, 4):
        raise UsageError(f"--revs {revs:g} sweeps {revs * periods:g} cogging periods: "
                         f"the table needs {min(periods, 4)} (a revolution for --periods 1)")


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """Sweep k: positive on even k, through ``revs`` motor revolutions at constant speed."""
    d = 1.0 if k % 2 == 0 else -1.0
    pid = PositionPID(rig.model, rig.dt)
    pid.integral = rig.gravity_motor(rig.now.load_angle)
    th_ref = rig.now.motor_angle
    n_ramp = round(RAMP_S / rig.dt)
    n = n_ramp + round(plan["revs"] * TWO_PI / plan["speed"] / rig.dt)
    for j in range(n):
        w = d * plan["speed"] * min(1.0, j / n_ramp)
        rig.phase = 1 if j >= n_ramp else 0
        rig.w_target = w
        th_ref += w * rig.dt
        now = rig.now
        rig.step(rig.iq_for(pid.update(th_ref, w, now.motor_angle, now.motor_speed)))


def table(model: Any, data: dict[str, np.ndarray], bins: int, periods: int = 1) -> np.ndarray:
    """Cogging torque per bin of one period, averaged over the directions (N m at the motor)."""
    span = TWO_PI / periods
    per_dir = []
    for _, d in segments(data):
        m = d["phase"] == 1
        tau = torque_motor(model, {k: v[m] for k, v in d.items()})
        th = d["motor_angle"][m]
        trend = np.polyval(np.polyfit(th, tau, 2), th) if th.size > 3 else np.median(tau)
        idx = np.floor((th % span) / span * bins).astype(int) % bins
        r = tau - trend
        s = np.bincount(idx, r, bins)
        c = np.bincount(idx, None, bins)
        per_dir.append(np.where(c > 0, s / np.maximum(c, 1), np.nan))
    t = np.nanmean(np.array(per_dir), axis=0)
    if np.isnan(t).all():
        raise UsageError("cogging: no data in the table")
    good = ~np.isnan(t)
    x = np.arange(bins)
    return np.interp(x, x[good], t[good], period=bins)


def main(args: argparse.Namespace) -> int:
    ctx = context(args, "cogging")
    periods = args.periods
    bins = args.bins if args.bins is not None else (1024 if periods == 1 else 32)
    plan = {"revs": args.revs, "speed": args.speed, "bins": bins, "periods": periods}
    path, plan = run_plan(ctx, plan, lambda p: 2, run_segment, check_plan)
    periods = plan.get("periods", 1)
    tab = table(ctx.cfg.model, load_data(path, "cogging"), plan["bins"], periods)
    spec = np.fft.rfft(tab)
    k = int(np.argmax(np.abs(spec[1:]))) + 1
    span = TWO_PI / periods
    angles = (np.arange(plan["bins"]) + 0.5) * span / plan["bins"]
    x = np.column_stack([np.sin(k * periods * angles), np.cos(k * periods * angles)])
    (sa, ca), *_ = np.linalg.lstsq(x, tab, rcond=None)
    amp, phase = float(np.hypot(sa, ca)), float(np.arctan2(ca, sa))
    if not (math.isfinite(amp) and amp < 1.0):
        raise Implausible(f"cogging: amplitude {amp:.3g} N m is not plausible")
    out = ctx.out / "cogging_table.csv"
    np.savetxt(out, np.column_stack([angles, tab]), delimiter=",",
               header="motor_angle_rad,torque_nm_at_motor", comments="")
    ctx.files["table"] = str(out)
    res = {"cogging_amplitude": amp, "cogging_periods": k * periods, "cogging_phase": phase,
           "table_periods": periods,
           "rms": float(np.std(tab)), "rms_beyond_harmonic": float(np.std(tab - x @ (sa, ca))),
           "bins": plan["bins"], "unit": "N m at the motor"}

    def draw(fig: Any) -> None:
        ax = fig.add_subplot(111)
        ax.plot(angles, tab, lw=0.8)
        ax.set_xlabel("motor angle, rad")
        ax.set_ylabel("cogging torque at the motor, N m")
        ax.set_title(f"dominant: {k * periods} periods/rev, amplitude {amp:.3g} N m")
        ax.grid(True)

    plot(ctx, "cogging", draw)
    mo = ctx.plant.motor
    truth = ({"cogging_amplitude": mo.cogging_amplitude, "cogging_periods": mo.cogging_periods}
             if mo.cogging_amplitude else None)
    text = [f"cogging: dominant {k * periods} periods per revolution, amplitude {amp:.4g} N m "
            f"at the motor, table RMS {res['rms']:.3g} N m ({plan['bins']} bins over one of "
            f"{periods} periods per revolution) in {out}"]
    return report(ctx, res, truth, text)
