"""``jointsense analyze``: frequency-domain analysis of a plant and its configured controller
with python-control.

The plant's linear model comes from the plant parameters (the drive's first-order current
loop; two inertias on the twist spring k_s with damping c_s, the motor's viscous friction to
ground reflected, i^2 beta; the subject inertia added to the link; Coulomb friction and
cogging, nonlinear, are left out): seed 001 eq. 6 to 9, seed 003 eq. 9. Loops are analysed in
discrete time at the loop rate: the plant by zero-order hold, the controller by the bilinear
transform (as the step implements it) and one tick of delay (the set point acts one tick after
its feedback), so margins include the sample-and-hold delay.

- Torque loops: loop gain L = C P z^-1 and closed loop T = F P z^-1 / (1 + L) from the torque
  demand to the measured torque, link free and fixed (the worst case is reported). The DOB of
  ``dob_torque`` is taken as ideal below its cutoff (the loop sees the motor on the spring, as
  G_n); its robustness is ``dob_robustness_hinf``.
- The sensorless impedance controller: the estimate's bandwidth from the motor side,
  tau_d_hat / tau_d = Q(s) w_r^2 / (s^2 + w_r^2) (seed 000 eq. 2.9, motor torque held), and the
  margins of the position loop (type 2 law) on the two-mass plant.
- Decoupling (seed 003 eq. 17): the band from 0 Hz where |G| > 0.95 and |H| < 0.05, G the
  closed loop with the link fixed, H the closed-loop response of the measured torque to the
  link-motion disturbance T_d = k_s theta_L (eq. 9's Q(s) times the sensitivity).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import control
import numpy as np

from drive.report import headless_pyplot
from firmware_py.config import ControllerConfig
from firmware_py.controllers import loop_dead_time, make_torque_loop
from firmware_py.controllers.dob_torque import dob_robustness
from firmware_py.controllers.joint_torque import section_2_6
from firmware_py.observers.lpf_dob import q_filter
from hil.params import PlantParams

N_FREQ = 3000


def current_loop(p: PlantParams) -> control.TransferFunction:
    """The drive's first-order current loop (``motor.current_bandwidth_hz``)."""
    w = 2 * math.pi * p.motor.current_bandwidth_hz
    return control.tf([w], [1.0, w])


def mechanics(p: PlantParams, fixed: bool) -> control.StateSpace:
    """From the applied i*tau_M (N m at the link) to the twist torque; link fixed or free."""
    jm = p.gearbox.ratio**2 * p.motor.j_m
    cg = p.gearbox.ratio**2 * p.gearbox.friction.viscous
    k, c = p.gearbox.k_s, p.gearbox.c_s
    if fixed:  # states theta_1, omega_1
        a = [[0.0, 1.0], [-k / jm, -(c + cg) / jm]]
        return control.ss(a, [[0.0], [1.0 / jm]], [[k, c]], [[0.0]])
    jl = p.link.j_l + p.subject.j_s
    a = [[0.0, 1.0, 0.0, 0.0],
         [-k / jm, -(c + cg) / jm, k / jm, c / jm],
         [0.0, 0.0, 0.0, 1.0],
         [k / jl, c / jl, -k / jl, -c / jl]]
    return control.ss(a, [[0.0], [1.0 / jm], [0.0], [0.0]], [[k, c, -k, -c]], [[0.0]])


def plant_model(p: PlantParams, fixed: bool) -> control.StateSpace:
    """From the commanded i*tau_M to the twist torque, through the current loop."""
    return mechanics(p, fixed) * current_loop(p)


def position_law_plant(p: PlantParams, cfg: ControllerConfig) -> control.StateSpace:
    """The type 2 impedance law (seed 000 eq. 3.8) times the two-mass plant, as the step runs
    it: stiffness on the measured link angle (load encoder, else theta_M / i), damping on the
    motor speed / i; from i*tau_M to the law's output."""
    full = mechanics(p, fixed=False)
    j_d, c_d, k_d = cfg.impedance.gains(cfg.model.j)
    r_d = cfg.model.j / j_d
    pos = [0.0, 0.0, 1.0, 0.0] if cfg.loop.use_load_encoder else [1.0, 0.0, 0.0, 0.0]
    row = [r_d * (k_d * pos[i] + c_d * (1.0 if i == 1 else 0.0)) for i in range(4)]
    return control.ss(full.A, full.B, [row], [[0.0]]) * current_loop(p)


def open_loop(p: PlantParams) -> dict[str, float]:
    """Seed 001 eq. 6 to 9 (damping neglected) and the thesis's eq. 2.9 band."""
    jm = p.gearbox.ratio**2 * p.motor.j_m
    jl = p.link.j_l + p.subject.j_s
    k = p.gearbox.k_s
    w_free = math.sqrt(k * (1.0 / jl + 1.0 / jm))
    return {"k0_free": 1.0 / (1.0 + jm / jl), "k0_fixed": 1.0,
            "f0_free_hz": w_free / (2 * math.pi),
            "f0_fixed_hz": math.sqrt(k / jm) / (2 * math.pi),
            "eq_2_9_bandwidth_hz": w_free / (2 * math.pi)}  # w_r of eq. 2.9 is w0 free


def _freqs(fs: float) -> np.ndarray:
    return np.logspace(-2, math.log10(0.49 * fs), N_FREQ)


def _mag(sys: Any, f: np.ndarray) -> np.ndarray:
    return np.abs(np.asarray(sys(np.exp(2j * np.pi * f * sys.dt)) if sys.dt else
                             sys(2j * np.pi * f))).ravel()


def bandwidth_3db(mag: np.ndarray, f: np.ndarray) -> float:
    """First frequency where |T| falls 3 dB below its low-frequency value; when it never does
    below the grid's top (0.49 x the loop rate), that top, a lower bound (``bandwidth_limited``)."""
    below = np.nonzero(mag < mag[0] / math.sqrt(2.0))[0]
    return float(f[below[0]]) if len(below) else float(f[-1])


def resonance_peak(mag: np.ndarray, f: np.ndarray) -> float:
    """Frequency of the closed-loop peak, when it rises 0.5 dB above the low-frequency value."""
    k = int(np.argmax(mag))
    return float(f[k]) if mag[k] > mag[0] * 10 ** (0.5 / 20) else math.nan


def _margins(loop: Any) -> tuple[float, float]:
    """Gain and phase margins from the frequency response between 0.1 Hz and Nyquist (a
    link left free adds integrators whose crossings below that are not the loop's)."""
    fs = 1.0 / loop.dt
    w = 2 * np.pi * np.logspace(-1, math.log10(0.499 * fs), N_FREQ)
    gm, pm, *_ = control.stability_margins(control.frd(loop, w))
    gm_db = 20 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    return float(gm_db), float(pm) if np.isfinite(pm) else math.inf


def _decoupling_band(g: np.ndarray, h: np.ndarray, f: np.ndarray) -> list[float]:
    ok = (g > 0.95) & (h < 0.05)
    if not ok[0]:
        return [0.0, 0.0]
    bad = np.nonzero(~ok)[0]
    return [0.0, float(f[bad[0] - 1]) if len(bad) else float(f[-1])]


def torque_loop_analysis(p: PlantParams, cfg: ControllerConfig) -> dict[str, Any]:
    """Bandwidth, resonance, margins, decoupling and checks of a torque loop on plant ``p``."""
    loop = make_torque_loop(cfg)
    assert loop is not None
    fs = cfg.loop.rate_hz
    dt = 1.0 / fs
    z1 = control.tf([1.0], [1.0, 0.0], dt)
    c_d = control.c2d(control.tf(*loop.feedback_tf()), dt, "tustin")
    f_d = control.c2d(control.tf(*loop.forward_tf()), dt, "tustin")
    f = _freqs(fs)
    cases: dict[str, dict[str, Any]] = {}
    for fixed in (False, True):
        p_d = control.c2d(plant_model(p, fixed), dt, "zoh")
        lg = c_d * p_d * z1
        t_cl = control.feedback(p_d * z1, c_d) * f_d
        mag = _mag(t_cl, f)
        gm, pm = _margins(lg)
        cases["link_fixed" if fixed else "link_free"] = {
            "bandwidth_hz": bandwidth_3db(mag, f), "resonance_hz": resonance_peak(mag, f),
            "gain_margin_db": gm, "phase_margin_deg": pm,
            # a free link's drift (|z| = 1, untouched by torque feedback) is not instability;
            # its double pole splits numerically by about sqrt(eps), hence the 1e-6
            "stable": bool(np.all(np.abs(control.poles(t_cl)) < 1.0 + 1e-6)),
            "_t": t_cl, "_l": lg}
        if fixed:  # eq. 17: G = T, H = Q_d S with Q_d the link-motion path of eq. 9
            jm = p.gearbox.ratio**2 * p.motor.j_m
            cg = p.gearbox.ratio**2 * p.gearbox.friction.viscous
            k, c = p.gearbox.k_s, p.gearbox.c_s
            q_d = control.c2d(control.tf([-jm, -cg, 0.0], [jm, cg + c, k]), dt, "zoh")
            h = control.feedback(q_d, c_d * p_d * z1)
            cases["link_fixed"]["decoupling_band_hz"] = _decoupling_band(mag, _mag(h, f), f)
    fixed_case = cases["link_fixed"]
    out: dict[str, Any] = {  # tracking with the link fixed; margins: the worse of the two
        "bandwidth_hz": fixed_case["bandwidth_hz"],
        "resonance_hz": fixed_case["resonance_hz"],
        "f_c_hz": getattr(loop, "f_c", fixed_case["bandwidth_hz"]),
        "gain_margin_db": min(d["gain_margin_db"] for d in cases.values()),
        "phase_margin_deg": min(d["phase_margin_deg"] for d in cases.values()),
        "stable": all(d["stable"] for d in cases.values()),
        "decoupling_band_hz": fixed_case["decoupling_band_hz"],
        "cases": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")}
                  for k, v in cases.items()},
        "_figures": cases,
    }
    gains = getattr(loop, "gains", None)
    if gains is not None:
        out["gains"] = gains
    return out


def impedance_analysis(p: PlantParams, cfg: ControllerConfig) -> dict[str, Any]:
    """The sensorless loop: estimate bandwidth (eq. 2.9 with Q) and the position-loop margins."""
    fs = cfg.loop.rate_hz
    dt = 1.0 / fs
    f = _freqs(fs)
    w_r = 2 * math.pi * open_loop(p)["f0_free_hz"]
    q = control.tf(*q_filter(cfg.observer.q_order, cfg.observer.bandwidth_hz))
    feel = control.tf([w_r**2], [1.0, 0.0, w_r**2])  # what the motor side feels, eq. 2.9
    est = q * feel
    mag = _mag(est, f)
    p_d = control.c2d(position_law_plant(p, cfg), dt, "zoh")
    lg = p_d * control.tf([1.0], [1.0, 0.0], dt)
    gm, pm = _margins(lg)
    t_est = control.c2d(q, dt, "tustin") * control.c2d(feel, dt, "tustin")  # well conditioned
    t_pos = control.feedback(lg, 1)
    return {"bandwidth_hz": bandwidth_3db(mag, f), "resonance_hz": resonance_peak(mag, f),
            "f_c_hz": bandwidth_3db(mag, f), "gain_margin_db": gm, "phase_margin_deg": pm,
            "stable": bool(np.all(np.abs(control.poles(t_pos)) < 1.0)),
            "decoupling_band_hz": None,
            "_figures": {"estimate": {"_t": t_est, "_l": lg}}}


def analyze(p: PlantParams, cfg: ControllerConfig) -> dict[str, Any]:
    """Every figure of ``jointsense analyze`` (keys starting with '_' are for the plots)."""
    kind = cfg.controller.kind
    res: dict[str, Any] = {"controller": kind, "loop_hz": cfg.loop.rate_hz,
                           "dead_time_s": loop_dead_time(cfg), **open_loop(p)}
    res.update(impedance_analysis(p, cfg) if kind == "impedance"
               else torque_loop_analysis(p, cfg))
    res["bandwidth_limited"] = res["bandwidth_hz"] >= 0.49 * cfg.loop.rate_hz * 0.999
    res["dob_robustness_hinf"] = dob_robustness(cfg)[0] if kind == "dob_torque" else None
    f_c = res["f_c_hz"]
    rules = [{"rule": n, "value": v, "limit": lim, "passed": ok}
             for n, v, lim, ok in section_2_6(cfg, f_c)] if math.isfinite(f_c) else []
    for r in rules:  # no unmodelled resonance named: that rule is not evaluated
        if r["rule"].startswith("first_resonance") and not cfg.controller.first_resonance_hz:
            r["passed"] = None
    res["section_2_6"] = rules
    return res


def plot(res: dict[str, Any], out: Path) -> list[Path]:
    """bode.png (loop gain and closed loop) and step.png (closed-loop step response)."""
    plt = headless_pyplot()
    figs = res["_figures"]
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    fig2, ax_s = plt.subplots(figsize=(8, 4))
    for name, d in figs.items():
        for key, label in (("_l", "loop gain L"), ("_t", "closed loop T")):
            sys = d[key]
            f = _freqs(1.0 / sys.dt) if sys.dt else np.logspace(-2, 3, N_FREQ)
            resp = control.frequency_response(sys, 2 * np.pi * f)
            mag = np.abs(np.squeeze(resp.complex))
            ph = np.degrees(np.unwrap(np.angle(np.squeeze(resp.complex))))
            ax_m.semilogx(f, 20 * np.log10(np.maximum(mag, 1e-12)), label=f"{label}, {name}")
            ax_p.semilogx(f, ph, label=f"{label}, {name}")
        t_cl = d["_t"]
        n = round(0.5 / t_cl.dt) if t_cl.dt else 500
        resp = control.step_response(t_cl, T=np.arange(n) * (t_cl.dt or 1e-3))
        ax_s.step(resp.time, np.squeeze(resp.outputs), where="post", label=name)
    ax_m.set_ylabel("magnitude, dB")
    ax_p.set_ylabel("phase, deg")
    ax_p.set_xlabel("frequency, Hz")
    ax_m.grid(True, which="both", alpha=0.3)
    ax_p.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=7)
    ax_m.set_title(f"{res['controller']}: bandwidth {res['bandwidth_hz']:.3g} Hz, "
                   f"PM {res['phase_margin_deg']:.3g} deg")
    ax_s.set_xlabel("time, s")
    ax_s.set_ylabel("response to a unit step")
    ax_s.grid(True, alpha=0.3)
    ax_s.legend(fontsize=7)
    paths = [out / "bode.png", out / "step.png"]
    fig.savefig(paths[0], dpi=100)
    fig2.savefig(paths[1], dpi=100)
    plt.close(fig)
    plt.close(fig2)
    return paths
