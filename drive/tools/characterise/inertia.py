"""``jointsense characterise inertia``: torque steps from a level above stiction, 1/(J s + beta).

Seed 002 (table I): the speed loop brings the link to a steady speed, the drive then holds that
torque open loop (a level above stiction) and steps it up by ``--step``. ``fits.
fit_inertia_step`` fits J w' + beta w = tau - tau_c sign(w) to each record in integrated form
(the two torque levels separate J from tau_c). Motor side: J is J_M + J_L / i^2, the load-side
inertia is i^2 times that. Gravity: the configured m g l cos(theta_L) / i, [cogging] and the
configured friction (Stribeck, viscous) are subtracted, so that beta is the configured viscous
term plus what the fit finds beyond it, and a Stribeck slope near the step's speed cannot bias
J. A step whose fit fails is dropped with a note; a negative J or damping, or a J
whose spread over the steps is above 5 % (standard error), is refused.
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
    add_subcommand,
    brake,
    check_plausible,
    context,
    fits,
    hold,
    identified_friction,
    load_data,
    plan_value,
    plot,
    report,
    run_plan,
    segments,
    stroke,
    torque_motor,
)

ROOM_DEG = 60.0  # the steps start from this far on the other side


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "inertia", "inertia and damping from torque steps", __doc__)
    p.add_argument("--reps", type=int, default=2, help="steps per direction (default 2)")
    p.add_argument("--speed", type=float, default=0.3,
                   help="link speed before the step, rad/s (default 0.3)")
    p.add_argument("--step", type=float, default=0.01,
                   help="torque step, N m at the motor (default 0.01)")
    p.add_argument("--duration", type=float, default=0.8,
                   help="seconds after the step (default 0.8)")
    p.set_defaults(func=main)


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed."""
    if plan_value(plan["reps"], "--reps", integer=True) < 1:
        raise UsageError("--reps must be >= 1")
    if not 0 < plan_value(plan["speed"], "--speed") <= ctx.args.max_speed / 2:
        raise UsageError(f"--speed must be in (0, {ctx.args.max_speed / 2:g}] rad/s")
    step = plan_value(plan["step"], "--step")
    duration = plan_value(plan["duration"], "--duration", most=60.0)
    if not 0 < step < 1.0 or duration <= 0.1:
        raise UsageError("--step must be in (0, 1) N m and --duration in (0.1, 60] s")


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """Step k: positive on even k. Back up, speed loop to the level, hold it, step, brake."""
    d = 1.0 if k % 2 == 0 else -1.0
    pi = SpeedPI(rig.model, rig.dt)
    v = plan["speed"]
    rig.phase = 2
    stroke(rig, pi, -d * math.radians(ROOM_DEG), 1.0, 4.0)
    n_ramp = round(v / 2.0 / rig.dt)
    for j in range(n_ramp):
        hold(rig, pi, rig.dt, d * v * (j + 1) / n_ramp)
    hold(rig, pi, 0.3, d * v)
    def gravity_iq() -> float:  # open loop, the configured gravity is fed forward (a low
        # ratio's gravity change would run the link away over the stroke: 3x the step at 30:1)
        return rig.iq_for(rig.gravity_motor(rig.now.load_angle))

    levels = []  # the level less that gravity
    for _ in range(round(0.2 / rig.dt)):
        hold(rig, pi, rig.dt, d * v)
        levels.append(rig.iq_cmd - gravity_iq())
    level = float(np.mean(levels))
    rig.phase, rig.pi = 1, 0.0
    for _ in range(round(0.2 / rig.dt)):
        rig.step(level + gravity_iq())
    step = level + d * rig.iq_for(plan["step"])
    for _ in range(round(plan["duration"] / rig.dt)):
        now = rig.step(step + gravity_iq())
        if abs(now.load_angle) > math.radians(ROOM_DEG):
            break
    rig.phase = 2
    pi.integral = level * rig.model.kt
    brake(rig, pi, 4.0)


def main(args: argparse.Namespace) -> int:
    ctx = context(args, "inertia")
    plan = {"reps": args.reps, "speed": args.speed, "step": args.step,
            "duration": args.duration}
    path, plan = run_plan(ctx, plan, lambda p: 2 * p["reps"], run_segment, check_plan)
    model = ctx.cfg.model
    # the configured friction (the friction and stiction steps' fit when commissioning) is
    # subtracted: a Stribeck slope near the step's speed would otherwise enter J and beta
    fric = identified_friction(ctx.cfg)
    friction = np.vectorize(fric.torque, otypes=[float])
    recs = []
    for _, d in segments(load_data(path, "inertia")):
        m = d["phase"] == 1
        w = d["motor_speed"][m]
        recs.append((d["t"][m], w, torque_motor(model, {k: v[m] for k, v in d.items()},
                                                ctx.cfg.cogging) - friction(w)))
    steps, kept, notes = [], [], []
    for k, r in enumerate(recs):
        try:
            steps.append(fits.fit_inertia_step(*r))
            kept.append(r)
        except fits.FitError as exc:
            notes.append(f"step {k} dropped: {exc}")
    if not steps:
        raise Implausible("inertia: no step could be fitted (" + "; ".join(notes) + ")")
    recs = kept
    j = np.array([s.params["j"] for s in steps])
    beta_res = np.array([s.params["beta"] for s in steps])  # beyond the configured viscous
    beta = beta_res + (fric.viscous if fric.enabled else 0.0)
    results: dict[str, Any] = {
        "j": float(j.mean()), "j_std": float(j.std()), "beta": float(beta.mean()),
        "beta_std": float(beta.std()), "beta_residual": float(beta_res.mean()),
        "j_load": float(j.mean() * model.ratio**2),
        # the friction level the configured model leaves at the steps' speed
        "tau_c_residual": float(np.mean([s.params["tau_c"] for s in steps])),
        "steps": len(steps),
        "unit": "motor side: kg m^2, N m s/rad, N m", "notes": notes,
    }
    check_plausible("inertia J", results["j"], results["j_std"] / math.sqrt(j.size)
                    if j.size > 1 else None, hi=1.0, rel_se=0.05)
    check_plausible("damping beta", results["beta"], lo=-1e-300, hi=1.0)

    def draw(fig: Any) -> None:
        from scipy.integrate import cumulative_trapezoid

        ax = fig.add_subplot(111)
        for (t, w, tau), s in zip(recs, steps, strict=True):
            q = s.params
            sgn = np.sign(np.mean(w))
            fit = (q["w0"] + (cumulative_trapezoid(tau, t, initial=0.0) - q["tau_c"] * sgn
                              * (t - t[0]) - q["beta"] * cumulative_trapezoid(w, t, initial=0.0))
                   / q["j"])  # the integrated model of fit_inertia_step
            ax.plot(t - t[0], w, lw=0.8)
            ax.plot(t - t[0], fit, "k:", lw=1)
        ax.set_xlabel("time from the open-loop level, s")
        ax.set_ylabel("motor speed, rad/s")
        ax.set_title(f"J = {results['j']:.4g} kg m^2, beta = {results['beta']:.3g} N m s/rad "
                     "(motor side)")
        ax.grid(True)

    plot(ctx, "inertia", draw)
    p = ctx.plant
    truth = {"j": p.motor.j_m + p.link.j_l / p.gearbox.ratio**2,
             "j_load": p.reflected_inertia, "beta": p.gearbox.friction.viscous}
    text = [f"inertia ({len(steps)} steps): J = {results['j']:.5g} +- {results['j_std']:.2g} "
            f"kg m^2 at the motor ({results['j_load']:.4g} at the link), beta = "
            f"{results['beta']:.3g} +- {results['beta_std']:.2g} N m s/rad"]
    return report(ctx, results, truth, text)
