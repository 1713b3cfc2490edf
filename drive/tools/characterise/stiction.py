"""``jointsense characterise stiction``: breakaway torque by a slow torque ramp from rest.

Thesis section 3.4: ramp the torque slowly and take the torque at which the speed starts to
rise. From the motor side the drive's current is ramped; from the load side (HIL only) the
HIL's load actuator ramps a torque on the link with the motor unpowered. Gravity is held by
the nominal m g l cos(theta_L) and subtracted. Onset criterion: ``fits.breakaway`` (the
speed rises above the noise and keeps rising; the onset is the fitted parabola's start).
Repetitions alternate direction; the result is the mean and standard deviation per direction.
The mean over both directions cancels a gravity-model error (it adds to one direction's
breakaway what it takes from the other). ``--angle`` first moves the link to an angle where
gravity is small (near vertical), so that a joint whose gravity at the motor exceeds its
stiction does not sag before the ramp; the configured [cogging] is fed forward and subtracted,
so the ramp reads stiction, not stiction plus the cogging. A ramp whose onset cannot be found
is dropped with a note; the run fails only if no ramp in a direction remains.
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
    check_plausible,
    cogging_torque,
    context,
    fits,
    hold,
    load_data,
    nominal_gravity,
    plan_value,
    plot,
    report,
    run_plan,
    segments,
    stroke,
    torque_motor,
)

QUIET_S = 0.3  # at rest before each ramp (the breakaway noise reference)
MOVING_TICKS = 30  # consecutive ticks of motion in the ramp's direction that end a ramp
AFTER_S = 0.1  # ramp continues this long after motion is seen (the onset fit's span)


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "stiction", "breakaway torque by slow torque ramps", __doc__)
    p.add_argument("--side", choices=("motor", "load"), default="motor",
                   help="ramp from the motor or from the load side (load: HIL only)")
    p.add_argument("--reps", type=int, default=3, help="ramps per direction (default 3)")
    p.add_argument("--rate", type=float, default=0.01,
                   help="ramp rate, N m/s at the motor (default 0.01)")
    p.add_argument("--angle", type=float, default=None,
                   help="link angle of the ramps, deg (default: where the link is)")
    p.set_defaults(func=main)


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed."""
    if plan["side"] not in ("motor", "load"):
        raise UsageError(f"--side must be motor or load, got {plan['side']!r}")
    if plan_value(plan["reps"], "--reps", integer=True) < 1:
        raise UsageError("--reps must be >= 1")
    rate = plan_value(plan["rate"], "--rate")
    if not 0 < rate < 1.0:
        raise UsageError(f"--rate must be in (0, 1) N m/s, got {rate:g}")
    if plan["side"] == "load" and not ctx.on_hil:
        raise UsageError("--side load needs the HIL's load actuator (no bus named)")
    lo, hi = ctx.args.angle_range
    if plan["angle_deg"] is not None and not lo < plan_value(plan["angle_deg"], "--angle") < hi:
        raise UsageError(f"--angle {plan['angle_deg']:g} deg is outside --angle-range")


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """Ramp k: positive on even k; quiet, ramp until motion, brake to rest."""
    d = 1.0 if k % 2 == 0 else -1.0
    load = plan["side"] == "load"
    ratio = rig.model.ratio
    rate = plan["rate"]

    if plan.get("angle_deg") is not None and k == 0:
        rig.phase = 2
        stroke(rig, SpeedPI(rig.model, rig.dt), math.radians(plan["angle_deg"]), 0.5, 4.0)

    def torques(extra: float) -> tuple[float, float]:
        g = rig.gravity_motor(rig.now.load_angle) + rig.cogging_motor()
        if load:  # motor unpowered, the load actuator holds gravity and ramps
            return 0.0, (g + extra) * ratio
        return rig.iq_for(g + extra), 0.0

    start = rig.iq_cmd
    n = round(0.2 / rig.dt)
    for j in range(n):  # from the last command to the holding torque
        iq, lt = torques(0.0)
        f = (j + 1) / n
        rig.step(start * (1 - f) + iq * f, lt * f)
    rig.phase = 1
    for _ in range(round(QUIET_S / rig.dt)):
        rig.step(*torques(0.0))
    moving = 0
    t = 0.0
    after = -1
    while after != 0:
        t += rig.dt
        now = rig.step(*torques(d * rate * t))
        moving = moving + 1 if d * now.motor_speed > 0 else 0
        if after < 0 and moving >= MOVING_TICKS:
            after = round(AFTER_S / rig.dt)
        elif after > 0:
            after -= 1
    rig.phase = 2
    pi = SpeedPI(rig.model, rig.dt)
    pi.integral = d * rate * t
    hold(rig, pi, 0.6)


def breakaways(model: Any, data: dict[str, np.ndarray], side: str, cog: Any = None
               ) -> tuple[list[fits.Breakaway | None], list[str]]:
    """The breakaway of every ramp (motor-side N m, gravity and cogging subtracted), None for
    a ramp whose onset cannot be found, and the notes on those."""
    out: list[fits.Breakaway | None] = []
    notes = []
    for seg, d in segments(data):
        m = d["phase"] == 1
        dm = {k: v[m] for k, v in d.items()}
        if side == "load":
            g = nominal_gravity(model, dm["load_angle"])
            tau = (dm["load_torque"] - g) / model.ratio
            if cog is not None and cog.active:
                tau = tau - cogging_torque(cog, dm["motor_angle"], dm["motor_speed"])
        else:
            tau = torque_motor(model, dm, cog)
        try:
            out.append(fits.breakaway(dm["t"], dm["motor_speed"], tau, quiet_s=QUIET_S,
                                      min_speed=0.5))
        except fits.FitError as exc:
            out.append(None)
            notes.append(f"ramp {seg} dropped: {exc}")
    return out, notes


def main(args: argparse.Namespace) -> int:
    ctx = context(args, "stiction")
    plan = {"side": args.side, "reps": args.reps, "rate": args.rate, "angle_deg": args.angle}
    path, plan = run_plan(ctx, plan, lambda p: 2 * p["reps"], run_segment, check_plan)
    model = ctx.cfg.model
    data = load_data(path, "stiction")
    found, notes = breakaways(model, data, plan["side"], ctx.cfg.cogging)
    bas = [b for b in found if b is not None]
    pos = np.array([b.tau for b in bas if b.tau > 0])
    neg = np.array([-b.tau for b in bas if b.tau < 0])
    if not (pos.size and neg.size):
        raise Implausible("stiction: no breakaway found in "
                          f"{'the positive' if not pos.size else 'the negative'} direction ("
                          + "; ".join(notes) + ")")
    # equal weight per direction, so that a gravity-model error cancels
    both = np.concatenate([pos, neg])
    mean = 0.5 * (pos.mean() + neg.mean())
    check_plausible("stiction", float(mean), float(both.std() / math.sqrt(both.size)), hi=1.0,
                    rel_se=0.1)
    results: dict[str, Any] = {
        "stiction": float(mean), "stiction_std": float(both.std()), "notes": notes,
        "positive_mean": float(pos.mean()) if pos.size else None,
        "positive_std": float(pos.std()) if pos.size else None,
        "negative_mean": float(neg.mean()) if neg.size else None,
        "negative_std": float(neg.std()) if neg.size else None,
        "stiction_load_side": float(mean * model.ratio), "side": plan["side"],
        "unit": "N m at the motor", "ramps": len(bas),
    }

    def draw(fig: Any) -> None:
        ax = fig.add_subplot(111)
        for (_, d), b in zip(segments(data), found, strict=True):  # the data fitted
            if b is None:
                continue
            m = d["phase"] == 1
            t = d["t"][m] - b.t0
            ax.plot(t, d["motor_speed"][m], lw=0.8)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xlabel("time from the fitted onset, s")
        ax.set_ylabel("motor speed, rad/s")
        ax.set_title(f"breakaway {results['stiction']:.4g} +- {results['stiction_std']:.2g} "
                     "N m at the motor")
        ax.grid(True)

    plot(ctx, "stiction", draw)
    truth = {"stiction": ctx.plant.gearbox.friction.stiction}
    text = [f"stiction ({plan['side']} side ramps, {len(bas)}): {results['stiction']:.5g} "
            f"+- {results['stiction_std']:.2g} N m at the motor "
            f"({results['stiction_load_side']:.4g} N m at the link)"]
    if pos.size and neg.size:
        text.append(f"  positive {pos.mean():.5g} +- {pos.std():.2g}, negative "
                    f"{neg.mean():.5g} +- {neg.std():.2g}")
    return report(ctx, results, truth, text)

