"""Disturbance observers: convergence on the plant, discretisation, HOSM differentiator,
single-phase torque, and the twist-aware observer against the rigid LPF DOB on an impact."""

from __future__ import annotations

import dataclasses
import math
import typing
from array import array

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import signal

from firmware_py.config import ControllerConfig, ObserverKind
from firmware_py.errors import ConfigError
from firmware_py.fixed.observers import FixedInput
from firmware_py.fixed.q import ANG_L, ANG_M, SPD_M, TQ_L, TQ_M, Alu, gain, to_word
from firmware_py.observers import ObserverInput, make_observer
from firmware_py.observers.backlash import BacklashTorque
from firmware_py.observers.flex_kf import FlexKf
from firmware_py.observers.hosm import LevantDifferentiator, LevantState
from firmware_py.observers.lpf_dob import LpfDob
from firmware_py.observers.medob import Medob
from firmware_py.observers.phase_current import PhaseCurrentTorque
from firmware_py.step import BRIDGE_TICKS, Command, Controller, Feedback, Setpoint
from hil.params import Contact, Friction, PlantParams
from hil.plant import SIX_STEP_A, Plant, PlantInput, Sensors

FS = 1000.0
CFG = ControllerConfig()


def cfg_with(kind: str = "lpf_dob", use_load_encoder: bool = True, **observer: object) -> \
        ControllerConfig:
    return dataclasses.replace(
        CFG, observer=dataclasses.replace(CFG.observer, kind=kind, **observer),
        loop=dataclasses.replace(CFG.loop, use_load_encoder=use_load_encoder))


def quiet_plant(fine_encoders: bool = True) -> PlantParams:
    """No current noise or quantisation, no friction, no backlash, no gravity; with
    ``fine_encoders`` the encoders resolve 24/26 bits so only the dynamics remain."""
    p = PlantParams()
    motor = dataclasses.replace(p.motor, current_noise_rms=0.0, current_lsb=0.0,
                                encoder_cpr=(1 << 24) if fine_encoders else p.motor.encoder_cpr)
    link = dataclasses.replace(p.link, gravity=0.0,
                               load_encoder_cpr=(1 << 26) if fine_encoders else
                               p.link.load_encoder_cpr)
    gearbox = dataclasses.replace(p.gearbox, backlash=0.0,
                                  friction=Friction(coulomb=0.0, viscous=0.0, stiction=0.0))
    return dataclasses.replace(p, motor=motor, link=link, gearbox=gearbox)


def fine_cfg(cfg: ControllerConfig) -> ControllerConfig:
    """The controller's view of ``quiet_plant``: the same encoder resolution."""
    return dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, motor_cpr=1 << 24, load_cpr=1 << 26))


def feed(inp: ObserverInput, sen: Sensors, tau_g: float, use_load: bool = True) -> None:
    inp.tau_m = CFG.model.kt * sen.iq
    inp.theta_m, inp.omega_m = sen.motor_angle, sen.motor_speed
    inp.theta_l = sen.load_angle if use_load else math.nan
    inp.tau_f, inp.tau_g = 0.0, tau_g


# --- construction -----------------------------------------------------------------------

@pytest.mark.parametrize("kind, cls", [("lpf_dob", LpfDob), ("medob", Medob),
                                       ("flex_kf", FlexKf)])
def test_make_observer_returns_each_kind(kind: str, cls: type) -> None:
    obs = make_observer(cfg_with(kind))
    assert isinstance(obs, cls)
    assert obs.name == kind


def test_make_observer_hosm() -> None:
    assert make_observer(cfg_with("hosm")).name == "hosm"


def test_medob_and_backlash_need_the_load_encoder() -> None:
    with pytest.raises(ConfigError, match="load encoder"):
        make_observer(cfg_with("medob", use_load_encoder=False))
    with pytest.raises(ConfigError, match="load encoder"):
        BacklashTorque(cfg_with(use_load_encoder=False))


# --- convergence on the noiseless plant ---------------------------------------------------

T0 = 0.1  # s, disturbance and motor current step on
TAU_D = 5.0  # N m at the link
IQ = 0.3  # A: i K_t i_q = 4.67 N m, the link creeps slowly


def q_settle(order: int, bandwidth_hz: float, tol: float = 0.02) -> float:
    """Time the continuous Q takes to settle to tol (s), from scipy, tau = 1/w_c."""
    wc = 2.0 * math.pi * bandwidth_hz
    tau = 1.0 / wc
    num, den = {1: ([1.0], [tau, 1.0]), 2: ([1.0], [tau * tau, 2.0 * tau, 1.0]),
                3: ([3.0 * tau, 1.0], [tau**3, 3.0 * tau**2, 3.0 * tau, 1.0])}[order]
    t = np.linspace(0.0, 40.0 / wc, 20001)
    _, y = signal.step((num, den), T=t)
    return float(t[np.nonzero(np.abs(y - 1.0) > tol)[0][-1]])


def run_step(obs: object, use_load: bool = True, seconds: float = 0.6) -> np.ndarray:
    plant = Plant(quiet_plant())
    x = plant.initial_state()
    sen, inp, u = Sensors(), ObserverInput(), PlantInput(torque_on=True)
    out = np.zeros(round(seconds * FS))
    state = None
    for k in range(out.size):
        on = k >= round(T0 * FS)
        u.iq_ref, u.load_torque = (IQ, -TAU_D) if on else (0.0, 0.0)  # tau_d = -load_torque
        plant.sense(x, sen)
        feed(inp, sen, 0.0, use_load)
        if state is None:
            state = obs.init_state(inp)
        out[k] = obs.update(state, inp)
        plant.advance(x, u)
    return out


CONVERGENCE = [
    # name, config, settle time the bandwidth implies (s), tolerance on the 20 ms mean
    ("lpf_dob q1", cfg_with("lpf_dob", q_order=1), 5.0 / (2 * math.pi * 20.0), 0.03),
    ("lpf_dob q3", cfg_with("lpf_dob", q_order=3), q_settle(3, 20.0), 0.03),
    ("medob q1", cfg_with("medob", q_order=1), q_settle(2, 20.0), 0.03),
    ("medob q3", cfg_with("medob", q_order=3), q_settle(3, 20.0), 0.03),
    # HOSM: double Luenberger pole at w_o; the rigid model sees the 55 Hz twist mode, so 10 %
    ("hosm implicit", cfg_with("hosm", hosm_m=600.0, hosm_variant="implicit"),
     8.0 / (2 * math.pi * 20.0), 0.10),
    # explicit Euler at 1 kHz is slower and chatters (M = 30 is its best compromise here)
    ("hosm euler", cfg_with("hosm", hosm_m=30.0, hosm_variant="euler"), 0.3, 0.10),
]


@pytest.mark.parametrize("name, cfg, settle, tol", CONVERGENCE, ids=[c[0] for c in CONVERGENCE])
def test_converges_to_a_constant_disturbance(name: str, cfg: ControllerConfig, settle: float,
                                             tol: float) -> None:
    est = run_step(make_observer(fine_cfg(cfg)))
    assert np.all(est[: round(T0 * FS)] == pytest.approx(0.0, abs=1e-6))
    start = round((T0 + settle) * FS)
    means = [float(np.mean(est[k:k + 20])) for k in range(start, est.size - 20, 10)]
    worst = max(abs(m - TAU_D) for m in means)
    assert worst < tol * TAU_D, f"{name}: 20 ms mean off by {worst:.3f} N m after {settle:.3f} s"
    early = float(np.mean(est[round(T0 * FS) + 2: round(T0 * FS) + 7]))
    assert abs(early - TAU_D) > tol * TAU_D  # it had something to converge from


@pytest.mark.parametrize("use_load", [True, False])
def test_flex_kf_converges_within_its_error_poles(use_load: bool) -> None:
    # the quiet plant has no play: the observer's model says so too
    obs = FlexKf(fine_cfg(cfg_with("flex_kf")), load_encoder=use_load, backlash=0.0)
    settle = obs.settle_time()
    assert settle < 0.2
    est = run_step(obs, use_load=use_load)
    start = round((T0 + settle) * FS)
    means = [float(np.mean(est[k:k + 20])) for k in range(start, est.size - 20, 10)]
    worst = max(abs(m - TAU_D) for m in means)
    assert worst < 0.03 * TAU_D, f"20 ms mean off by {worst:.3f} N m after {settle:.3f} s"


# --- discretisation against scipy -----------------------------------------------------------

def independent_q(order: int, f_c: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear coefficients of Q(s) s^k, written out here independently of the module."""
    tau = 1.0 / (2.0 * math.pi * f_c)
    if order == 1:
        num, den = np.array([1.0]), np.array([tau, 1.0])
    elif order == 2:
        num, den = np.array([1.0]), np.array([tau * tau, 2.0 * tau, 1.0])
    else:
        num = np.array([3.0 * tau, 1.0])
        den = np.array([tau**3, 3.0 * tau**2, 3.0 * tau, 1.0])
    num = np.polymul(num, np.r_[1.0, np.zeros(k)])
    return signal.bilinear(num, den, fs=FS)


def excitation(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.zeros(n)
    x[5] = 1.0  # impulse
    x[50:] += 1.0  # step
    x[200:] += rng.normal(0.0, 1.0, n - 200)
    return x


@pytest.mark.parametrize("q_order", [1, 3])
def test_lpf_dob_matches_scipy_bilinear(q_order: int) -> None:
    cfg = cfg_with("lpf_dob", q_order=q_order, bandwidth_hz=35.0)
    obs = LpfDob(cfg)
    n = 400
    tau_m, omega_m = excitation(n, 1), 30.0 * excitation(n, 2)
    inp = ObserverInput()
    s = obs.init_state(inp)
    got = np.zeros(n)
    for k in range(n):
        inp.tau_m, inp.omega_m = float(tau_m[k]), float(omega_m[k])
        got[k] = obs.update(s, inp)
    m = cfg.model
    bq, aq = independent_q(q_order, 35.0, 0)
    bd, ad = independent_q(q_order, 35.0, 1)
    want = signal.lfilter(bq, aq, m.ratio * tau_m) - signal.lfilter(bd, ad, m.j * omega_m / m.ratio)
    want = np.clip(want, -500.0, 500.0)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("q_order, order_used", [(1, 2), (3, 3)])
def test_medob_and_backlash_match_scipy_bilinear(q_order: int, order_used: int) -> None:
    cfg = cfg_with("medob", q_order=q_order)
    m = cfg.model
    n = 400
    th_m = 40.0 * excitation(n, 3)
    th_l = 0.2 * excitation(n, 4)
    tau_m = excitation(n, 5)
    obs, bl = Medob(cfg), BacklashTorque(cfg)
    inp = ObserverInput(theta_l=0.0)
    s, sb = obs.init_state(inp), bl.init_state(inp)
    got, got_bl = np.zeros(n), np.zeros(n)
    for k in range(n):
        inp.tau_m, inp.theta_m, inp.theta_l = float(tau_m[k]), float(th_m[k]), float(th_l[k])
        got[k] = obs.update(s, inp)
        got_bl[k] = bl.update(sb, inp)
    bq, aq = independent_q(order_used, 20.0, 0)
    b2, a2 = independent_q(order_used, 20.0, 2)
    want = signal.lfilter(bq, aq, m.ratio * tau_m) - signal.lfilter(
        b2, a2, m.ratio * m.j_m * th_m + m.j_l * th_l)
    want = np.clip(want, -500.0, 500.0)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-7)
    want_bl = np.clip(signal.lfilter(b2, a2, m.j_l * (th_m / m.ratio - th_l)), -500.0, 500.0)
    np.testing.assert_allclose(got_bl, want_bl, rtol=1e-9, atol=1e-7)


@pytest.mark.parametrize("friction_state", [False, True])
def test_flex_kf_prediction_matches_cont2discrete(friction_state: bool) -> None:
    """With the gain zeroed and no play, the filter is the model: compare it to signal.dlsim."""
    cfg = cfg_with("flex_kf")
    obs = FlexKf(cfg, backlash=0.0, friction_rate=None if friction_state else 0.0)
    m = cfg.model
    i, jm, jl, ks = m.ratio, m.j_m, m.j_l, m.k_s
    n_x = 6 if friction_state else 5
    assert obs.n == n_x
    a = np.zeros((n_x, n_x))
    a[:5, :5] = [[0, 1, 0, 0, 0], [-ks / (i * i * jm), 0, ks / (i * jm), 0, 0],
                 [0, 0, 0, 1, 0], [ks / (i * jl), 0, -ks / jl, 0, -1 / jl], [0] * 5]
    if friction_state:
        a[1, 5] = -1 / jm  # the friction feedforward's error acts on the motor
    b = np.zeros((n_x, 2))
    b[1, 0], b[3, 1] = 1 / jm, -1 / jl
    sysd = signal.cont2discrete((a, b, np.eye(n_x), np.zeros((n_x, 2))), 1.0 / FS)
    n = 200
    u = np.c_[0.02 * excitation(n, 6), 0.5 * excitation(n, 7)]
    x0 = np.zeros(n_x)
    x0[4] = 1.5
    if friction_state:
        x0[5] = 0.01
    _, _, want = signal.dlsim(sysd, u, x0=x0)
    obs.gain = tuple((0.0, 0.0) for _ in range(n_x))
    inp = ObserverInput(theta_l=0.0)
    s = obs.init_state(inp)
    for k in range(n_x):
        s.x[k] = x0[k]
    got = np.zeros((n, n_x))
    for k in range(n):
        got[k] = s.x
        inp.tau_m, inp.tau_g = float(u[k, 0]), float(u[k, 1])
        obs.update(s, inp)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10)


def hold_run(obs: FlexKf, plant_params: PlantParams, iq: float, tau_d: float,
             seconds: float = 0.8) -> np.ndarray:
    """Constant current and constant tau_d on a noiseless plant; the observer is told
    tau_f = 0 and the true gravity."""
    plant = Plant(plant_params)
    x = plant.initial_state()
    sen, inp = Sensors(), ObserverInput()
    u = PlantInput(torque_on=True, iq_ref=iq, load_torque=-tau_d)
    out = np.zeros(round(seconds * FS))
    state = None
    for k in range(out.size):
        plant.sense(x, sen)
        feed(inp, sen, plant_params.gravity_torque(x.th_l))
        if state is None:
            state = obs.init_state(inp)
        out[k] = obs.update(state, inp)
        plant.advance(x, u)
    return out


@pytest.mark.parametrize("backlash", [0.0, None])
def test_flex_kf_reads_no_torque_from_the_play(backlash: float | None) -> None:
    """Gravity held through the gearbox's play: the twist is tau_g / K_s plus half the play,
    and only the first part carries torque. Without the play in its model the filter reads
    K_s b / 2 (1.45 N m) of phantom disturbance."""
    base = quiet_plant(fine_encoders=False)
    p = dataclasses.replace(base, link=dataclasses.replace(base.link, gravity=9.81),
                            gearbox=dataclasses.replace(base.gearbox,
                                                        backlash=PlantParams().gearbox.backlash))
    cfg = cfg_with("flex_kf")
    iq = p.gravity_torque(0.0) / (p.gearbox.ratio * p.motor.kt)
    est = hold_run(FlexKf(cfg, backlash=backlash), p, iq, 0.0)
    bias = float(np.mean(est[200:]))
    phantom = 0.5 * p.gearbox.backlash * p.gearbox.k_s
    if backlash is None:  # the nominal play
        assert abs(bias) < 0.1 * phantom, bias
    else:
        assert abs(bias - phantom) < 0.1 * phantom, bias


def test_flex_kf_separates_a_friction_error_from_the_disturbance() -> None:
    """The motor slides against Coulomb friction the observer is not told of (tau_f = 0).
    With both encoders the filter tells the motor-side torque from the link-side one: its
    friction state reads the Coulomb torque and tau_d hat the true disturbance."""
    base = quiet_plant(fine_encoders=False)
    fr = PlantParams().gearbox.friction
    p = dataclasses.replace(base, gearbox=dataclasses.replace(
        base.gearbox, friction=Friction(coulomb=fr.coulomb, viscous=0.0, stiction=fr.coulomb)))
    obs = FlexKf(cfg_with("flex_kf"), backlash=0.0)
    assert obs.i_f == 5
    tau_d = 2.0
    plant = Plant(p)
    x = plant.initial_state()
    sen, inp = Sensors(), ObserverInput()
    u = PlantInput(torque_on=True, iq_ref=0.5, load_torque=-tau_d)
    s = None
    est, fric = [], []
    for _ in range(800):
        plant.sense(x, sen)
        feed(inp, sen, 0.0)
        s = obs.init_state(inp) if s is None else s
        est.append(obs.update(s, inp))
        fric.append(s.x[5])
        plant.advance(x, u)
    assert x.w_m > 10.0  # it slid all along
    offset = p.gearbox.ratio * fr.coulomb  # 3 N m at the link
    assert abs(float(np.mean(est[400:])) - tau_d) < 0.05 * offset
    assert abs(float(np.mean(fric[400:])) - fr.coulomb) < 0.1 * fr.coulomb


def motor_pd_gains() -> tuple[float, float]:
    """A 20 Hz critically damped PD on the motor with the nominal reflected inertia."""
    m = CFG.model
    j_motor = m.j / m.ratio**2
    wc = 2.0 * math.pi * 20.0
    return j_motor * wc * wc, 2.0 * wc * j_motor


def test_hosm_reads_no_torque_in_free_motion() -> None:
    """A PD with acceleration feedforward moves the noiseless plant (fine encoders, no friction,
    no play) at 4 rad/s^2: no disturbance acts. The HOSM must take the torque measured at tick
    k as the one that acted over the tick before it; with a tick of misalignment its third
    derivative chain read about 27 N m peaks here."""
    cfg = fine_cfg(cfg_with("hosm"))
    obs = make_observer(cfg)
    plant = Plant(quiet_plant())
    x = plant.initial_state()
    sen, inp, u = Sensors(), ObserverInput(), PlantInput(torque_on=True)
    m = CFG.model
    kp, kd = motor_pd_gains()
    ref = vref = 0.0
    state = None
    est = np.zeros(600)
    for k in range(est.size):
        plant.sense(x, sen)
        feed(inp, sen, 0.0)
        state = obs.init_state(inp) if state is None else state
        est[k] = obs.update(state, inp)
        aref = 4.0 if 100 <= k < 225 else 0.0
        vref += aref / FS
        ref += vref / FS
        tau = kp * (m.ratio * ref - sen.motor_angle) + kd * (m.ratio * vref - sen.motor_speed)
        u.iq_ref = (tau + m.j / m.ratio * aref) / m.kt
        plant.advance(x, u)
    assert x.w_l > 0.4  # it moved
    assert float(np.max(np.abs(est[50:]))) < 5.0
    assert float(np.std(est[50:])) < 1.0


# --- HOSM differentiator -------------------------------------------------------------------

@pytest.mark.parametrize("variant, bounds", [
    ("implicit", (0.001, 0.01, 0.03)),  # |v1 - f|/A, |v2 - f'|/(A w), |v3 - f''|/(A w^2)
    ("euler", (0.02, 0.03, 0.08)),
])
def test_levant_differentiator_tracks_a_sine(variant: str, bounds: tuple[float, ...]) -> None:
    amp, w, h = 1.0e-3, 4.0 * math.pi, 1.0e-3
    d = LevantDifferentiator(2.0 * amp * w**3, h, variant, 1.0)  # M = 2 max|f'''|
    s = LevantState()
    err = np.zeros((5000, 3))
    for k in range(5000):
        t = k * h
        d.step(s, amp * math.sin(w * t))
        err[k] = (s.v1 - amp * math.sin(w * t), s.v2 - amp * w * math.cos(w * t),
                  s.v3 + amp * w * w * math.sin(w * t))
    worst = np.max(np.abs(err[2000:]), axis=0) / np.array([amp, amp * w, amp * w * w])
    assert np.all(worst < np.array(bounds)), worst


def test_implicit_hosm_does_not_chatter_on_a_constant_disturbance() -> None:
    """On an exact rigid plant the implicit form settles exactly; explicit Euler chatters."""
    spread = {}
    for variant in ("implicit", "euler"):
        cfg = cfg_with("hosm", hosm_m=600.0, hosm_variant=variant)
        obs = make_observer(cfg)
        j, i = cfg.model.j, cfg.model.ratio
        th = w = 0.0
        inp = ObserverInput()
        s = obs.init_state(inp)
        est = []
        for k in range(600):
            u, tau_d = (4.67, TAU_D) if k >= 100 else (0.0, 0.0)
            inp.tau_m, inp.theta_m, inp.omega_m = u / i, th * i, w * i
            est.append(obs.update(s, inp))
            for _ in range(10):
                w += 1e-4 * (u - tau_d) / j
                th += 1e-4 * w
        tail = np.array(est[300:])
        spread[variant] = float(np.ptp(tail))
        assert abs(float(np.mean(tail)) - TAU_D) < 0.05 * TAU_D
    assert spread["implicit"] < 1e-3
    assert spread["euler"] > 100.0 * spread["implicit"]


# --- single-phase torque ---------------------------------------------------------------------

def six_step(iq: float, n: int, ticks_per_sector: int = 3) -> list[float]:
    return [SIX_STEP_A[(k // ticks_per_sector) % 6] * iq for k in range(n)]


@pytest.mark.parametrize("iq", [2.0, -1.5])
def test_phase_current_torque_with_half_fill_is_exact_on_six_step(iq: float) -> None:
    cfg = cfg_with(phase_current_n=18)
    est = PhaseCurrentTorque(cfg)
    s = est.init_state()
    out = [est.update(s, ip, iq) for ip in six_step(iq, 300)]
    np.testing.assert_allclose(out[200:], cfg.model.kt * iq, rtol=1e-3)


def test_phase_current_torque_as_printed_reads_four_thirds_on_six_step() -> None:
    cfg = cfg_with(phase_current_n=18)
    est = PhaseCurrentTorque(cfg, fill=0.75)
    s = est.init_state()
    out = np.array([est.update(s, ip, 2.0) for ip in six_step(2.0, 600)])
    tau = cfg.model.kt * 2.0
    tail = out[312:600]  # 16 whole electrical periods of 18 ticks
    assert np.mean(tail) == pytest.approx(4.0 / 3.0 * tau, rel=1e-3)
    assert set(np.round(tail / tau, 3)) == {1.0, 2.0}


def test_phase_current_torque_stays_bounded_at_standstill_on_a_dead_sector() -> None:
    cfg = cfg_with(phase_current_n=5)
    est = PhaseCurrentTorque(cfg, fill=0.75)
    s = est.init_state(0.2)
    out = [est.update(s, 0.0, 1.0) for _ in range(500)]
    assert max(out) <= cfg.model.kt * cfg.limits.current


def test_phase_current_from_the_plant() -> None:
    p = dataclasses.replace(quiet_plant(fine_encoders=False))
    plant = Plant(p)
    x = plant.initial_state()
    sen, u = Sensors(), PlantInput(torque_on=True, iq_ref=1.0, load_torque=-15.0)
    cfg = cfg_with(phase_current_n=12)
    est = PhaseCurrentTorque(cfg)
    s = est.init_state()
    out = []
    for _ in range(400):
        plant.sense(x, sen)
        out.append(est.update(s, sen.phase_current, u.iq_ref))
        plant.advance(x, u)
    assert np.mean(out[200:]) == pytest.approx(cfg.model.kt * 1.0, rel=0.05)


# --- backlash add-on -------------------------------------------------------------------------

def test_backlash_estimate_reads_the_twist_acceleration() -> None:
    cfg = cfg_with()
    bl = BacklashTorque(cfg)
    m = cfg.model
    amp, w = 1.0e-3, 2.0 * math.pi * 2.0
    inp = ObserverInput(theta_l=0.0)
    s = bl.init_state(inp)
    got, want = [], []
    for k in range(2000):
        t = k / FS
        inp.theta_l = 0.1 * t
        inp.theta_m = m.ratio * (inp.theta_l + amp * math.sin(w * t))
        got.append(bl.update(s, inp))
        want.append(-m.j_l * amp * w * w * math.sin(w * t))
    # a 2 Hz twist through the 20 Hz Q: the amplitude passes (|Q| = 0.99), delayed by ~11 deg
    assert np.max(np.abs(got[1000:])) == pytest.approx(np.max(np.abs(want[1000:])), rel=0.03)


# --- impact on a free hand: twist-aware vs rigid ------------------------------------------------

def impact_run(observers: dict[str, object], use_load: dict[str, bool]) -> \
        tuple[np.ndarray, dict[str, np.ndarray]]:
    """A PD on the motor (with gravity compensation) drives the link at 0.5 rad/s (0.25 m/s at
    0.5 m) into a free ISO hand at 10 degrees. Realistic current noise and quantisation, 14-bit
    motor and 19-bit load encoders, backlash; friction off so no friction model enters."""
    p = PlantParams()
    p = dataclasses.replace(
        p, gearbox=dataclasses.replace(p.gearbox, friction=Friction(coulomb=0.0, viscous=0.0,
                                                                    stiction=0.0)),
        contact=Contact(kind="free", region="hand_fingers", surface_deg=10.0, lever=0.5))
    plant = Plant(p)
    x = plant.initial_state()
    sen, inp, u = Sensors(), ObserverInput(), PlantInput(torque_on=True)
    m = CFG.model
    kp, kd = motor_pd_gains()
    ref = vref = 0.0
    n = 600
    truth = array("d")
    est = {name: np.zeros(n) for name in observers}
    states: dict[str, object] = {}
    for k in range(n):
        plant.sense(x, sen)
        tau_g = p.gravity_torque(sen.load_angle)
        for name, obs in observers.items():
            feed(inp, sen, tau_g, use_load[name])
            if name not in states:
                states[name] = obs.init_state(inp)
            est[name][k] = obs.update(states[name], inp)
        vref = min(0.5, vref + 5.0e-3)
        ref += vref / FS
        tau = kp * (m.ratio * ref - sen.motor_angle) + kd * (m.ratio * vref - sen.motor_speed)
        u.iq_ref = (tau + tau_g / m.ratio) / m.kt
        plant.advance(x, u, trace=truth)
    return np.asarray(truth).reshape(n, -1), est


def first_touch(truth: np.ndarray) -> int:
    """The first tick whose 10 kHz truth carries contact."""
    return int(np.nonzero(np.abs(truth).max(axis=1) > 0.05)[0][0])


def impact_error(truth: np.ndarray, est: np.ndarray, ticks: int = 30) -> tuple[float, float]:
    """(rms error against the tick-mean truth, impulse ratio over the first 10 ticks) from the
    first touch. The estimate at tick k + 1 is the first computed from a state that has seen
    tick k, so it is set against tick k's mean: the one sample a 1 kHz estimator can resolve
    (docs/metrics.md)."""
    tm = truth.mean(axis=1)
    k0 = first_touch(truth)
    err = est[k0 + 1:k0 + 1 + ticks] - tm[k0:k0 + ticks]
    impulse = float(est[k0 + 1:k0 + 11].sum() / tm[k0:k0 + 10].sum())
    return float(np.sqrt(np.mean(err**2))), impulse


def test_twist_aware_observer_beats_the_rigid_dob_on_a_free_hand_impact() -> None:
    cfg_nl = cfg_with("flex_kf", use_load_encoder=False)
    observers = {"lpf_dob": make_observer(cfg_with("lpf_dob")),
                 "flex_kf": make_observer(cfg_with("flex_kf")),
                 "flex_kf no load encoder": make_observer(cfg_nl)}
    use_load = {"lpf_dob": False, "flex_kf": True, "flex_kf no load encoder": False}
    truth, est = impact_run(observers, use_load)
    assert 10.0 < float(np.abs(truth).max()) < 60.0  # a real hand impact happened
    res = {name: impact_error(truth, e) for name, e in est.items()}
    report = ", ".join(f"{k}: rms {v[0]:.2f} N m, impulse x{v[1]:.2f}" for k, v in res.items())
    print(f"\nfree-hand impact against the tick-mean truth: {report}")
    (rms_lpf, _), (rms_kf, imp_kf), (rms_nl, _) = (res[k] for k in observers)
    assert rms_kf < 0.5 * rms_lpf, report
    assert abs(imp_kf - 1.0) < 0.1, report  # the contact's first 10 ms, within 10 %
    # without the load encoder the twist is not observable at 1 kHz: the gain is the encoder's
    assert rms_nl > 2.0 * rms_kf, report


def test_the_load_encoders_count_pattern_at_a_steady_speed_is_no_disturbance() -> None:
    """At 0.5 rad/s the load encoder's counts per tick repeat in a short pattern. Weighed as
    white quantisation (0.29 counts rms) the filter reads it as a link acceleration of
    +-2.5 N m; at LOAD_NOISE_COUNTS it must not. No contact yet and no friction: the true
    disturbance is 0."""
    cfg = cfg_with("flex_kf")
    rms = {}
    for name, counts in (("default", None), ("white", 1.0 / math.sqrt(12.0))):
        truth, est = impact_run({name: FlexKf(cfg, load_noise=counts)}, {name: True})
        k0 = first_touch(truth)
        steady = est[name][150:k0]  # the speed ramp ends at tick 100
        assert steady.size > 100
        rms[name] = float(np.sqrt(np.mean(steady**2)))
    assert rms["default"] < 1.0, rms
    assert rms["default"] < 0.6 * rms["white"], rms


def test_every_configurable_kind_builds_and_steps() -> None:
    for kind in typing.get_args(ObserverKind):
        ctl = Controller(dataclasses.replace(
            ControllerConfig(), observer=dataclasses.replace(ControllerConfig().observer,
                                                             kind=kind)))
        x, cmd = ctl.initial_state(), Command()
        for _ in range(3):
            ctl.step(x, Feedback(motor_angle=1.0, iq=0.2, load_angle=1.0 / 222.18),
                     Setpoint(enable=True), cmd)
        assert math.isfinite(cmd.tau_d_hat), kind


def test_backlash_addon_runs_in_the_step_and_needs_the_load_encoder() -> None:
    cfg = ControllerConfig()
    on = dataclasses.replace(cfg, observer=dataclasses.replace(cfg.observer, backlash_addon=True))
    ctl = Controller(on)
    x, cmd = ctl.initial_state(), Command()
    for k in range(5):
        ctl.step(x, Feedback(motor_angle=1.0 + 1e-3 * k, iq=0.2, load_angle=1.0 / 222.18),
                 Setpoint(enable=True), cmd)
    assert math.isfinite(cmd.tau_d_hat) and x.bl is not None
    blind = dataclasses.replace(on, loop=dataclasses.replace(on.loop, use_load_encoder=False))
    with pytest.raises(ConfigError):
        Controller(blind)


@pytest.mark.parametrize("arithmetic", ["float", "fixed"])
@pytest.mark.parametrize("error", [-1.2, 1.2])
def test_a_load_encoder_flickering_at_rest_is_no_collision(arithmetic: str, error: float) -> None:
    """A link at rest on a load-encoder count edge flickers between two counts. The filter read
    each one-tick flicker as a link acceleration (a 3.6 N m swing), so with 1.2 N m of model
    error at rest (a 10 % mismatched plant's) the estimate crossed the 4 N m threshold."""
    from firmware_py.step import make_controller
    from firmware_py.tomlconf import replace

    cfg = replace(cfg_with("flex_kf"), {"loop": {"arithmetic": arithmetic}})
    ctl = make_controller(cfg)
    m = cfg.model
    lsb = 2.0 * math.pi / m.load_cpr
    held = m.gravity_gain + error  # N m through the gearbox: its twist, and the current
    fb = Feedback(motor_angle=m.ratio * (held / m.k_s + 0.5 * m.backlash), motor_speed=0.0,
                  load_angle=0.0, iq=held / (m.ratio * m.kt))
    sp, cmd, x = Setpoint(position=0.0, enable=True, run=True), Command(), ctl.initial_state()
    rng = np.random.default_rng(5)
    est, flagged = [], []
    for k in range(3000):
        fb.load_angle = -lsb if k >= 1000 and rng.random() < 0.3 else 0.0
        ctl.step(x, fb, sp, cmd)
        est.append(cmd.tau_d_hat)
        flagged.append(cmd.collision)
    assert abs(est[999] - error) < 0.05  # the model error, read as a disturbance
    assert not any(flagged)
    assert max(abs(e - est[999]) for e in est[1000:]) < 2.2  # at most one count's step


def test_flex_kf_designs_for_a_direct_drive_with_a_tiny_rotor() -> None:
    """ratio 1, j_m 1e-8, j_l 1e-6: Van Loan's Q came out asymmetric by rounding and
    scipy's DARE refused it with a ValueError traceback."""
    from firmware_py.tomlconf import replace

    cfg = replace(ControllerConfig(), {"observer": {"kind": "flex_kf"},
                                       "model": {"ratio": 1.0, "j_m": 1e-8, "j_l": 1e-6},
                                       # below the 0.7 N m this direct drive exerts
                                       "collision": {"threshold": 0.5, "hysteresis": 0.1}})
    obs = make_observer(cfg)
    assert all(math.isfinite(v) for row in obs.gain for v in row)


def _kinematics(t: float, th0: float, w0: float, acc: float, twist: float,
                ratio: float) -> ObserverInput:
    """A lost tick's true input under a constant motor acceleration and a constant twist."""
    th = th0 + w0 * t + 0.5 * acc * t * t
    return ObserverInput(tau_m=0.3 - 50.0 * t, theta_m=th, omega_m=w0 + acc * t,
                         theta_l=th / ratio - twist, tau_f=0.01 * t, tau_g=2.0 + t)


@given(th0=st.floats(-300.0, 300.0), w0=st.floats(-400.0, 400.0),
       acc=st.floats(-2e4, 2e4), twist=st.floats(-0.01, 0.01), n=st.integers(2, 32))
def test_a_lost_tick_is_rebuilt_exactly_under_a_constant_acceleration(th0, w0, acc, twist,
                                                                      n) -> None:
    """The bridged input: the angles on the Hermite curve through both ends' angles and
    speeds, the speed, the torque and the estimates linear, float and fixed (within a few
    words' lsb)."""
    ratio, dt = 222.18, 1e-3
    a = _kinematics(0.0, th0, w0, acc, twist, ratio)
    b = _kinematics(n * dt, th0, w0, acc, twist, ratio)
    fa, fb, fm = (FixedInput() for _ in range(3))
    alu = Alu()
    for f, v in ((fa, a), (fb, b)):
        f.tau_m, f.theta_m = to_word(v.tau_m, TQ_M.frac, alu), to_word(v.theta_m, ANG_M.frac, alu)
        f.omega_m = to_word(v.omega_m, SPD_M.frac, alu)
        f.theta_l, f.has_l = to_word(v.theta_l, ANG_L.frac, alu), True
        f.tau_f, f.tau_g = to_word(v.tau_f, TQ_M.frac, alu), to_word(v.tau_g, TQ_L.frac, alu)
    tick_m, tick_l = gain(dt, SPD_M.frac, ANG_M.frac), gain(dt / ratio, SPD_M.frac, ANG_L.frac)
    mid = ObserverInput()
    for j in range(1, n):
        true = _kinematics(j * dt, th0, w0, acc, twist, ratio)
        mid.set_between(a, b, j / n, n * dt, ratio)
        for name, tol in (("tau_m", 1e-12), ("theta_m", 1e-9), ("omega_m", 1e-9),
                          ("theta_l", 1e-11), ("tau_f", 1e-12), ("tau_g", 1e-12)):
            assert abs(getattr(mid, name) - getattr(true, name)) <= tol * (1 + abs(
                getattr(true, name))), name
        fm.set_between(alu, fa, fb, j, n, tick_m, tick_l)
        assert fm.has_l and abs(fm.tau_m - true.tau_m * (1 << TQ_M.frac)) <= 4
        assert abs(fm.theta_m - true.theta_m * (1 << ANG_M.frac)) <= 4
        assert abs(fm.omega_m - true.omega_m * (1 << SPD_M.frac)) <= 4
        assert abs(fm.theta_l - true.theta_l * (1 << ANG_L.frac)) <= 64  # 0.24 nrad
    assert alu.overflows == 0


def test_a_gap_longer_than_the_bridge_restarts_the_observer_at_the_measurement() -> None:
    """Up to BRIDGE_TICKS the observer advances one update per drive tick; a longer gap
    (beyond any feedback timeout the loop allows to run on) restarts it at this
    measurement, detection waiting its warm-up as after an enable: no tick's cost grows
    with the gap beyond BRIDGE_TICKS updates."""
    ctl = Controller(ControllerConfig())
    calls = {"init": 0, "update": 0}
    init, update = ctl.observer.init_state, ctl.observer.update

    class Counted:
        def init_state(self, inp):
            calls["init"] += 1
            return init(inp)

        def update(self, s, inp):
            calls["update"] += 1
            return update(s, inp)

    ctl.observer = Counted()  # type: ignore[assignment]
    x, cmd, sp = ctl.initial_state(), Command(), Setpoint(position=0.5, enable=True, run=True)
    fb = Feedback(motor_angle=1.0, iq=0.2, load_angle=1.0 / ctl.ratio)
    for _ in range(200):
        ctl.step(x, fb, sp, cmd)
    assert x.enabled_ticks > ctl.warmup_ticks and calls == {"init": 1, "update": 200}
    fb.gap = BRIDGE_TICKS
    ctl.step(x, fb, sp, cmd)
    assert calls == {"init": 1, "update": 200 + BRIDGE_TICKS}
    fb.gap = BRIDGE_TICKS + 1
    ctl.step(x, fb, sp, cmd)
    assert calls == {"init": 2, "update": 201 + BRIDGE_TICKS}
    assert x.enabled_ticks == 1 and not cmd.collision
