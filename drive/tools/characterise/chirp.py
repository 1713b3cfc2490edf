"""``jointsense characterise chirp``: swept-sine identification of the closed torque loop.

The configured torque loop (``[controller] kind``, not the impedance controller) runs on the
rig with the link held (the HIL clamps its output; on a real drive, clamp the link), and its
torque demand is a logarithmic chirp ``--f0`` to ``--f1`` Hz of ``--amplitude`` N m over
``--duration`` s. The FRF from demand to measured torque is the ratio of their spectra over the
sweep (averaged in log-spaced bins); its -3 dB bandwidth and peak are compared with the
prediction of ``jointsense analyze`` (link fixed). A bandwidth past both the sweep and the
prediction's grid (seed 001's ARTISAN loop at 1 kHz) is two lower bounds, not compared.
In the CSV, ``w_target`` carries the torque demand and ``pi`` the measured torque (N m at
the link). A model
K (tau_z s + 1) w^2 / (s^2 + 2 zeta w s + w^2) times the loop's dead time is fitted to the FRF
(scipy.optimize.least_squares) and plotted beside it and the prediction. A current that
saturates makes the loop nonlinear: the run warns above 0.5 % of the ticks.
"""

from __future__ import annotations

import argparse
import itertools
import math
from typing import Any

import numpy as np

from drive.errors import ConfigError, UsageError
from drive.tools.characterise import (
    Context,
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
)
from firmware_py.controllers import TorqueInput, loop_dead_time, make_torque_loop, sensors_missing
from firmware_py.friction import motor_feedforward
from firmware_py.fxmath import sat
from hil.presets import PRESETS, preset

SETTLE_S = 0.3  # s at zero demand before the sweep
# the default demand is at least this many breakaway torques: a sweep inside the friction
# band measures the friction, not the loop (seed 003's unit: 0.28 N m of Coulomb friction)
BREAKAWAY_MULTIPLE = 3.0


def register(subs: argparse._SubParsersAction) -> None:
    p = add_subcommand(subs, "chirp", "closed-loop torque FRF by a swept sine, link held", __doc__)
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="a seed paper's joint and its controller (HIL)")
    p.add_argument("--amplitude", type=float, help="N m at the link (default 1 %% of the "
                   "current limit's torque, and at least 3 breakaway torques of the "
                   "configured friction)")
    p.add_argument("--f0", type=float, default=0.5, help="start frequency, Hz (default 0.5)")
    p.add_argument("--f1", type=float, help="end frequency, Hz (default 0.4 x the loop rate)")
    p.add_argument("--chirp-duration", type=float, default=8.0,
                   help="sweep length, s (default 8)")
    # the link is held: the rig's speed limit (motor speed / ratio) only guards the motor
    p.set_defaults(func=main, max_speed=100.0)


def check_plan(ctx: Context, plan: dict[str, Any]) -> None:
    """The flags' checks, on the plan from the flags or from a CSV being resumed."""
    for name, key in (("--f0", "f0"), ("--f1", "f1"), ("--amplitude", "amplitude")):
        if not plan_value(plan[key], name) > 0:
            raise UsageError(f"{name} must be a finite number > 0")
    if not plan_value(plan["duration"], "--chirp-duration", most=600.0) > 0:
        raise UsageError("--chirp-duration must be in (0, 600] s")
    check_motor(ctx, plan["amplitude"] / ctx.cfg.model.ratio, 0.0, "--amplitude")
    fs = ctx.cfg.loop.rate_hz
    if not plan["f0"] < plan["f1"] <= 0.45 * fs:
        raise UsageError(f"need --f0 < --f1 <= {0.45 * fs:g} Hz (0.45 x the loop rate)")


def run_segment(rig: Rig, plan: dict[str, Any], k: int) -> None:
    """The sweep: the torque loop closed on the held link, the demand a log chirp."""
    from scipy import signal  # imported where used: the CLI loads this module at start
    del k
    loop = plan["_loop"]
    cfg = plan["_cfg"]
    m = cfg.model
    spring = cfg.controller.torque_source == "spring"
    rig.client.use_sensor = not spring  # the rig's client also decodes SensorTorque
    if rig.hil is not None:
        rig.hil.u.hold_output = True
    rig.step(0.0)  # one tick so that the feedback includes the sensed torque
    s = loop.init_state()
    tin = TorqueInput()
    ff = plan["_feedforward"]
    lim = rig.limits.current
    n_settle = round(SETTLE_S / rig.dt)
    n = n_settle + round(plan["duration"] / rig.dt)
    t_sweep = np.arange(n - n_settle) * rig.dt
    demand = np.r_[np.zeros(n_settle), plan["amplitude"] * signal.chirp(
        t_sweep, plan["f0"], plan["duration"], plan["f1"], method="logarithmic", phi=-90)]
    rig.phase = 1
    for j in range(n):
        fb = rig.client.fb
        tau = (m.k_s * (fb.motor_angle / m.ratio - fb.load_angle) if spring
               else fb.sensor_torque)
        if not math.isfinite(tau):
            raise ConfigError("the measured torque is not finite (no torque sensor?)")
        tin.tau_des, tin.tau_meas = float(demand[j]), tau
        tin.tau_m, tin.omega_m = m.kt * fb.iq, fb.motor_speed
        tin.tau_f = ff.torque(fb.motor_angle, fb.motor_speed)  # as the step does
        if j == 0:
            loop.reset(s, tin)
        out = loop.update(s, tin)
        rig.w_target, rig.pi = tin.tau_des, tau
        iq = out / (m.ratio * m.kt)
        if not -lim < iq < lim:
            plan["_saturated"][0] += 1
        rig.step(sat(iq, -lim, lim))
    if rig.hil is not None:
        rig.hil.u.hold_output = False


def _model(x: np.ndarray, s: np.ndarray, dead: float) -> np.ndarray:
    k, tz, w, z = x
    return k * (tz * s + 1) * w * w / (s * s + 2 * z * w * s + w * w) * np.exp(-s * dead)


def fit_frf(t_des: np.ndarray, t_meas: np.ndarray, fs: float, dead: float,
            f0: float, f1: float, bins: int = 150) -> dict[str, Any]:
    """FRF of the sweep: the spectra of the whole record (a chirp is deterministic), averaged
    in log-spaced bins as sum(Y U*) / sum(|U|^2), its -3 dB bandwidth and peak; and the model
    fitted on the complex log of the FRF (magnitude in dB and phase weighted alike)."""
    from scipy import optimize

    from drive.tools.analyze import bandwidth_3db, resonance_peak
    n = len(t_des)
    f = np.fft.rfftfreq(n, 1.0 / fs)
    u, y = np.fft.rfft(t_des), np.fft.rfft(t_meas)
    edges = np.geomspace(1.2 * f0, 0.9 * f1, bins + 1)
    fb, hb = [], []
    for lo, hi in itertools.pairwise(edges):
        m = (f >= lo) & (f < hi)
        pu = float(np.sum(np.abs(u[m]) ** 2))
        if m.any() and pu > 0:
            fb.append(math.sqrt(lo * hi))
            hb.append(complex(np.sum(y[m] * np.conj(u[m])) / pu))
    if len(fb) < 8:
        raise ConfigError("the sweep is too short to resolve the FRF: lengthen "
                          "--chirp-duration or widen --f0 .. --f1")
    fr, h = np.array(fb), np.array(hb)
    s = 2j * np.pi * fr

    def resid(x: np.ndarray) -> np.ndarray:
        e = np.log(_model(x, s, dead) / h)
        return np.r_[e.real, np.angle(np.exp(1j * e.imag))]

    h0 = float(np.median(np.abs(h[: max(3, len(h) // 20)])))
    best = None
    for f_n in np.geomspace(fr[0], fr[-1], 8):
        for z0 in (0.2, 0.5, 1.0, 2.0):
            r = optimize.least_squares(resid, [h0, 0.0, 2 * np.pi * f_n, z0],
                                       bounds=([1e-6, -1, 1e-3, 1e-3], [np.inf, 1, np.inf, 20]))
            if best is None or r.cost < best.cost:
                best = r
    fg = np.logspace(math.log10(f0 / 10), math.log10(0.49 * fs), 3000)
    mag = np.abs(h)
    return {"f": fr, "h": h, "x": best.x, "bandwidth_hz": bandwidth_3db(mag, fr),
            "resonance_hz": resonance_peak(mag, fr),
            "fit_f": fg, "fit_mag": np.abs(_model(best.x, 2j * np.pi * fg, dead))}


def main(args: argparse.Namespace) -> int:
    from drive.tools.analyze import analyze
    ctx = context(args, "chirp")
    if args.preset:
        if ctx.bus_cfg is not None:
            raise UsageError("--preset describes the HIL; it cannot be used with a named bus")
        if args.plant:
            raise UsageError("--preset is the HIL's plant: give --preset or --plant, not both")
        chosen = preset(args.preset)
        ctx.plant = chosen.plant_params()
        if not args.config:
            ctx.cfg = chosen.controller_config()
    cfg = ctx.cfg
    if cfg.controller.kind == "impedance":
        raise UsageError("chirp identifies a torque loop: set [controller] kind (the "
                         "configured controller is the sensorless impedance law)")
    if ctx.on_hil:
        missing = sensors_missing(cfg, ctx.plant.torque_sensor.present,
                                  ctx.plant.link.load_encoder)
        if missing:
            raise ConfigError(missing)
    fs = cfg.loop.rate_hz
    fr = cfg.friction
    amp = args.amplitude if args.amplitude is not None else max(
        0.01 * cfg.model.ratio * cfg.model.kt * cfg.limits.current,
        BREAKAWAY_MULTIPLE * cfg.model.ratio * max(fr.coulomb, fr.stiction))
    loop = make_torque_loop(cfg)
    plan = {"amplitude": amp, "f0": args.f0, "f1": args.f1 if args.f1 is not None else 0.4 * fs,
            "duration": args.chirp_duration}
    run = dict(_loop=loop, _cfg=cfg, _feedforward=motor_feedforward(cfg), _saturated=[0])
    path, plan = run_plan(ctx, plan, lambda p: 1,
                          lambda rig, p, k: run_segment(rig, {**p, **run}, k), check_plan)
    amp, f1 = plan["amplitude"], plan["f1"]
    _, d = next(segments(load_data(path, "chirp")))
    m = d["phase"] == 1
    start = round(SETTLE_S * fs)
    t_des, t_meas = d["w_target"][m][start:], d["pi"][m][start:]
    fit = fit_frf(t_des, t_meas, fs, loop_dead_time(cfg), plan["f0"], f1)
    pred = analyze(ctx.plant, cfg) if ctx.on_hil else None
    results: dict[str, Any] = {
        "bandwidth_hz": fit["bandwidth_hz"], "resonance_hz": fit["resonance_hz"],
        "fit": {"gain": fit["x"][0], "tau_z_s": fit["x"][1],
                "f_n_hz": fit["x"][2] / (2 * np.pi), "zeta": fit["x"][3]},
        "amplitude": amp, "f0": plan["f0"], "f1": f1,
        "saturated_pct": 100.0 * run["_saturated"][0] / max(1, len(t_des)),
        # the FRF stays above -3 dB to the sweep's last bin: the bandwidth is a lower bound
        "bandwidth_limited": bool(fit["bandwidth_hz"] >= 0.999 * fit["f"][-1]),
    }
    truth = None
    if pred is not None:
        truth = {}
        if not (results["bandwidth_limited"] and pred["bandwidth_limited"]):
            truth["bandwidth_hz"] = pred["bandwidth_hz"]  # two lower bounds: not compared
        if math.isfinite(pred["resonance_hz"]) and math.isfinite(fit["resonance_hz"]):
            truth["resonance_hz"] = pred["resonance_hz"]

    def draw(fig: Any) -> None:
        ax = fig.add_subplot(111)
        ax.loglog(fit["f"], np.abs(fit["h"]), lw=0.7, color="0.6", label="chirp FRF")
        ax.loglog(fit["fit_f"], fit["fit_mag"], "k-", label="fitted model")
        if pred is not None:
            t_cl = pred["_figures"]["link_fixed"]["_t"]
            fg = fit["fit_f"]
            pm = np.abs(np.squeeze(t_cl(np.exp(2j * np.pi * fg * t_cl.dt))))
            ax.loglog(fg, pm, "r--", label="analyze prediction")
        ax.axvline(fit["bandwidth_hz"], color="k", lw=0.5)
        ax.set_xlabel("frequency, Hz")
        ax.set_ylabel("|measured torque / demand|")
        ax.set_title(f"closed torque loop, link held: bandwidth {fit['bandwidth_hz']:.3g} Hz")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()

    plot(ctx, "chirp", draw)
    above = " or more (past the sweep)" if results["bandwidth_limited"] else ""
    text = [f"chirp ({cfg.controller.kind}): closed-loop bandwidth {fit['bandwidth_hz']:.4g} Hz"
            f"{above}, resonance {fit['resonance_hz']:.4g} Hz"]
    if truth is not None and "bandwidth_hz" not in truth:
        text.append(f"  bandwidth: past the sweep and past analyze's grid "
                    f"({pred['bandwidth_hz']:.4g} Hz or more): not compared")
    if results["saturated_pct"] > 0.5:  # a saturated loop is not the linear loop analysed
        text.append(f"warning: the current saturated in {results['saturated_pct']:.1f} % of "
                    "the ticks; lower --amplitude")
    return report(ctx, results, truth, text)
