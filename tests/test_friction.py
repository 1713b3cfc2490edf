"""Friction feedforward, results file, and the characterisation fits (drive/fits.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drive.tools.characterise.fits import (
    FitError,
    breakaway,
    fit_coulomb_viscous,
    fit_inertia_step,
    fit_info,
    fit_quadratic_spring,
    fit_stribeck,
    select_model,
    steady_plateaus,
)
from firmware_py.config import FrictionModel
from firmware_py.errors import ConfigError
from firmware_py.friction import (
    FrictionFeedforward,
    FrictionParams,
    exp_neg_sq,
    feedforward_from_config,
    load_results,
    read_results,
    write_results,
)

# config defaults (motor side)
TC, SIG, TS, WS = 0.0135, 4.0e-5, 0.018, 20.0


def speeds(n: int = 20, lo: float = 1.0, hi: float = 400.0) -> np.ndarray:
    a = np.geomspace(lo, hi, n)
    return np.concatenate([-a[::-1], a])


def stribeck(w, tc=TC, sig=SIG, ts=TS, ws=WS):
    w = np.asarray(w, float)
    return sig * w + (tc + (ts - tc) * np.exp(-((w / ws) ** 2))) * np.sign(w)


# --- exp table and feedforward ------------------------------------------------------------------


def test_exp_table_matches_math_exp():
    xs = np.linspace(0.0, 4.0, 40001)
    err = max(abs(exp_neg_sq(float(x)) - math.exp(-x * x)) for x in xs)
    assert err < 1e-3
    assert exp_neg_sq(0.0) == 1.0
    assert exp_neg_sq(3.0) == 0.0 and exp_neg_sq(50.0) == 0.0
    # interpolation, not nearest neighbour: mid-interval error is far below the step change
    assert abs(exp_neg_sq(0.505) - math.exp(-0.505**2)) < 5e-5


def ff(model="stribeck", dz=2.0, **kw):
    p = {"coulomb": TC, "viscous": SIG, "stiction": TS, "stribeck_speed": WS}
    p.update(kw)
    return FrictionFeedforward(model=model, dead_zone=dz, **p)


def test_feedforward_full_value_outside_dead_zone():
    f = ff(dz=2.0)
    for w in (4.0, 10.0, 25.0, 59.0, 300.0, -4.0, -33.0):
        assert f.torque(w) == pytest.approx(float(stribeck(w)), abs=1e-3 * (TS - TC) + 1e-12)
    cv = ff(model="coulomb_viscous", dz=2.0)
    assert cv.torque(5.0) == pytest.approx(TC + SIG * 5.0, rel=1e-12)
    q = ff(model="quadratic", dz=0.0, quadratic=1e-7)
    assert q.torque(100.0) == pytest.approx(TC + SIG * 100 + 1e-7 * 100 * 100, rel=1e-12)
    assert q.torque(-100.0) == pytest.approx(-q.torque(100.0), rel=1e-12)


def test_dead_zone_zero_inside_blend_continuous_odd():
    d = 2.0
    f = ff(dz=d)
    for w in (0.0, 1e-9, 0.5, 1.999, 2.0, -1.0, -2.0):
        assert f.torque(w) == 0.0
    # linear blend: half way through the blend is half the full value
    assert f.torque(3.0) == pytest.approx(0.5 * float(stribeck(3.0)), rel=1e-3)
    assert f.torque(4.0) == pytest.approx(float(stribeck(4.0)), rel=1e-3)
    ws = np.linspace(-10, 10, 200001)
    tau = np.array([f.torque(float(w)) for w in ws])
    # continuous: no step anywhere (max jump per 1e-4 rad/s is tiny)
    assert np.max(np.abs(np.diff(tau))) < 1e-5
    # odd symmetry
    neg = np.array([f.torque(-float(w)) for w in ws])
    assert np.array_equal(neg, -tau)
    # monotonic ramp-up through the blend
    blend = (ws > d) & (ws < 2 * d)
    assert np.all(np.diff(tau[blend]) > 0)


def test_no_dead_zone_and_disabled():
    f = ff(dz=0.0)
    assert f.torque(0.0) == 0.0
    assert f.torque(1e-6) == pytest.approx(TS, rel=1e-4)
    assert f.torque(-1e-6) == pytest.approx(-TS, rel=1e-4)
    off = FrictionFeedforward(model="stribeck", coulomb=TC, stiction=TS, stribeck_speed=WS,
                              enabled=False)
    assert off.torque(50.0) == 0.0 and off.spring_torque(1.0) == 0.0


def test_feedforward_rejects_bad_values():
    with pytest.raises(ConfigError):
        ff(dz=-1.0)
    with pytest.raises(ConfigError):
        ff(coulomb=-0.1)
    with pytest.raises(ConfigError):
        ff(model="stribeck", quadratic=1e-6)
    with pytest.raises(ConfigError):
        ff(stribeck_speed=0.0)


def test_feedforward_from_config_defaults():
    cfg = FrictionModel()
    f = feedforward_from_config(cfg)
    assert f.model == "stribeck" and f.dead_zone == cfg.dead_zone
    assert f.torque(30.0) == pytest.approx(float(stribeck(30.0)), rel=1e-3)


# --- results file -------------------------------------------------------------------------------


def test_results_roundtrip_and_config_file(tmp_path):
    p = FrictionParams(model="stribeck", coulomb=0.0134, viscous=4.1e-5, stiction=0.0179,
                       stribeck_speed=21.5, side="motor", ratio=222.18)
    info = {"n": 40, "k": 4, "r2": 0.9991, "rmse": 1.2e-4, "aic": -731.25,
            "stderr": {"coulomb": 2e-5, "viscous": 1e-7, "stiction": 3e-4,
                       "stribeck_speed": math.inf},
            "candidates": {"coulomb_viscous": {"n": 40, "k": 2, "r2": 0.99, "rmse": 3e-4,
                                               "aic": -690.0}}}
    path = tmp_path / "friction.toml"
    write_results(path, p, info, meta={"source": 'run "7".csv'})
    assert load_results(path) == p
    p2, info2 = read_results(path)
    assert p2 == p
    assert info2["stderr"]["stribeck_speed"] == math.inf
    assert info2["candidates"]["coulomb_viscous"]["aic"] == -690.0
    assert info2["meta"]["source"] == 'run "7".csv' and info2["meta"]["date"]
    f = feedforward_from_config(FrictionModel(file="friction.toml", dead_zone=1.0),
                                base_dir=tmp_path)
    assert f.coulomb == 0.0134 and f.stribeck_speed == 21.5 and f.dead_zone == 1.0


def test_load_side_file_is_reflected_to_motor(tmp_path):
    i = 222.18
    p = FrictionParams(model="quadratic", coulomb=3.0, viscous=2.0, quadratic=0.21,
                       spring_rate=0.28, theta_0=0.047, side="load", ratio=i)
    path = tmp_path / "load.toml"
    write_results(path, p, {})
    f = feedforward_from_config(FrictionModel(file=str(path), dead_zone=0.0))
    w_l, th_l = 1.3, 0.4
    # motor-side torque times i equals the load-side torque at the same motion
    tau_l = 3.0 + 2.0 * w_l + 0.21 * w_l * w_l
    assert f.torque(w_l * i) * i == pytest.approx(tau_l, rel=1e-12)
    assert f.spring_torque(th_l * i) * i == pytest.approx(0.28 * (th_l - 0.047), rel=1e-12)


GOOD = """[friction]
model = "stribeck"
side = "motor"
ratio = 222.18
coulomb = 0.0135
viscous = 4e-05
stiction = 0.018
stribeck_speed = 20.0
"""


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (GOOD + "extra = 1.0\n", "unknown parameter 'friction.extra'"),
        (GOOD.replace("0.0135", "-0.0135"), "coulomb must be >= 0"),
        (GOOD.replace("stribeck_speed = 20.0", "stribeck_speed = 0.0"), "stribeck_speed"),
        (GOOD.replace('"stribeck"', '"lugre"'), "friction.model"),
        (GOOD.replace("stiction = 0.018\n", ""), "missing parameter 'friction.stiction'"),
        (GOOD.replace("coulomb = 0.0135", 'coulomb = "a lot"'), "must be a number"),
        (GOOD + "quadratic = 1e-7\n", "must be 0 unless"),
        (GOOD + "[fitt]\nn = 3\n", "unknown table 'fitt'"),
        (GOOD + "[fit]\nr2 = 1.5\n", "r2"),
        (GOOD + "[fit]\nrmse = -1.0\n", "rmse"),
        (GOOD + "[fit.stderr]\nfoo = 1.0\n", "fit.stderr.foo"),
        (GOOD + "[meta]\ndate = 2024-01-01\n", "meta.date"),
        ("[friction\nmodel=", "not valid TOML"),
        ("[meta]\nsource = \"x\"\n", "missing table [friction]"),
        (GOOD.replace('side = "motor"', 'side = "load"').replace("ratio = 222.18\n", ""),
         "friction.ratio"),
    ],
)
def test_bad_results_files_raise_one_line_config_error(tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_results(path)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg and str(path) in msg


def test_missing_results_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        feedforward_from_config(FrictionModel(file=str(tmp_path / "nope.toml")))


def test_write_refuses_unloadable(tmp_path):
    p = FrictionParams(model="coulomb_viscous", coulomb=0.01, viscous=1e-5)
    with pytest.raises(ConfigError):
        write_results(tmp_path / "x.toml", p, {"r2": 2.0})
    assert not (tmp_path / "x.toml").exists()


# --- friction fits ------------------------------------------------------------------------------


def test_fit_coulomb_viscous_recovers_parameters():
    rng = np.random.default_rng(1)
    w = speeds()
    tau = TC * np.sign(w) + SIG * w + rng.normal(0, 1e-4, w.size)
    r = fit_coulomb_viscous(w, tau)
    assert r.params["coulomb"] == pytest.approx(TC, rel=0.02)
    assert r.params["viscous"] == pytest.approx(SIG, rel=0.02)
    assert abs(r.params["coulomb"] - TC) < 4 * r.stderr["coulomb"]
    assert r.r2 > 0.99 and r.n == w.size and r.k == 2
    assert r.rmse == pytest.approx(1e-4, rel=0.35)


def test_fit_stribeck_recovers_parameters():
    rng = np.random.default_rng(2)
    w = speeds(30)
    tau = stribeck(w) + rng.normal(0, 5e-5, w.size)
    r = fit_stribeck(w, tau)
    assert r.params["coulomb"] == pytest.approx(TC, rel=0.02)
    assert r.params["viscous"] == pytest.approx(SIG, rel=0.02)
    assert r.params["stiction"] == pytest.approx(TS, rel=0.05)
    assert r.params["stribeck_speed"] == pytest.approx(WS, rel=0.10)
    for k, true in (("coulomb", TC), ("stiction", TS), ("stribeck_speed", WS)):
        assert abs(r.params[k] - true) < 4 * r.stderr[k]
    # the Stribeck fit beats Coulomb-viscous by a wide AIC margin on Stribeck data
    assert r.aic < fit_coulomb_viscous(w, tau).aic - 10


def test_fit_stribeck_seed002_negative_stribeck():
    # seed 002's own identification has tau_st < tau_CL
    rng = np.random.default_rng(3)
    w = speeds(30, 5.0, 2000.0)
    p = {"tc": 2.384e-3, "sig": 8.022e-7, "ts": 1.425e-3, "ws": 130.75}
    tau = stribeck(w, **p) + rng.normal(0, 2e-5, w.size)
    r = fit_stribeck(w, tau, allow_dip=True)
    assert r.params["coulomb"] == pytest.approx(p["tc"], rel=0.02)
    assert r.params["viscous"] == pytest.approx(p["sig"], rel=0.05)
    assert r.params["stiction"] == pytest.approx(p["ts"], rel=0.10)
    assert r.params["stribeck_speed"] == pytest.approx(p["ws"], rel=0.15)


def test_fit_stribeck_invents_no_dip_on_a_grid_above_the_stribeck_speed():
    # a Coulomb-viscous drivetrain measured only well above any Stribeck speed
    rng = np.random.default_rng(8)
    w = speeds(8, 44.0, 444.0)
    tau = 0.0137 * np.sign(w) + 4.4e-5 * w + rng.normal(0, 1e-4, w.size)
    fits = {"coulomb_viscous": fit_coulomb_viscous(w, tau), "stribeck": fit_stribeck(w, tau)}
    assert fits["stribeck"].params["stiction"] >= fits["stribeck"].params["coulomb"]
    chosen = fits[select_model(fits)]
    assert chosen.params["coulomb"] == pytest.approx(0.0137, rel=0.03)


def test_fit_quadratic_spring_recovers_seed003():
    rng = np.random.default_rng(4)
    n = 600
    w = rng.choice([-1, 1], n) * rng.uniform(0.1, 3.0, n)
    theta = rng.uniform(-1.13, 1.13, n)  # +-65 degrees
    cv, ce, cu, th0 = 0.21, 0.28, 0.28, 0.047
    tau = cv * np.abs(w) * w + ce * (theta - th0) + cu * np.sign(w) + rng.normal(0, 0.01, n)
    r = fit_quadratic_spring(w, theta, tau)
    assert r.params["quadratic"] == pytest.approx(cv, rel=0.02)
    assert r.params["spring_rate"] == pytest.approx(ce, rel=0.02)
    assert r.params["coulomb"] == pytest.approx(cu, rel=0.02)
    assert r.params["theta_0"] == pytest.approx(th0, abs=0.005)
    assert abs(r.params["theta_0"] - th0) < 4 * r.stderr["theta_0"]
    assert r.k == 4 and r.params["viscous"] == 0.0  # the viscous term does not help here
    # with a real viscous term it is kept
    tau2 = tau + 0.3 * w
    r2 = fit_quadratic_spring(w, theta, tau2)
    assert r2.k == 5 and r2.params["viscous"] == pytest.approx(0.3, rel=0.05)


def _candidates(w, theta, tau):
    return {"coulomb_viscous": fit_coulomb_viscous(w, tau), "stribeck": fit_stribeck(w, tau),
            "quadratic": fit_quadratic_spring(w, theta, tau)}


@pytest.mark.parametrize("true", ["coulomb_viscous", "stribeck", "quadratic"])
def test_select_model_picks_true_model(true):
    rng = np.random.default_rng(5)
    w = speeds(40)
    theta = rng.uniform(-3.0, 3.0, w.size)
    if true == "coulomb_viscous":
        tau = TC * np.sign(w) + SIG * w
    elif true == "stribeck":
        tau = stribeck(w)
    else:
        tau = TC * np.sign(w) + 2e-7 * np.abs(w) * w + 1e-3 * theta
    tau = tau + rng.normal(0, 1e-4, w.size)
    results = _candidates(w, theta, tau)
    assert select_model(results) == true
    assert select_model(list(results.values())) == true


def test_select_model_prefers_simpler_within_margin():
    from drive.tools.characterise.fits import FitResult

    def fr(name, k, aic):
        return FitResult(name, {}, {}, 0.9, 0.1, 50, k, aic, 1.0)

    assert select_model([fr("coulomb_viscous", 2, -100.0), fr("stribeck", 4, -101.9)]) \
        == "coulomb_viscous"
    assert select_model([fr("coulomb_viscous", 2, -100.0), fr("stribeck", 4, -102.1)]) \
        == "stribeck"
    with pytest.raises(FitError):
        select_model([fr("a", 2, 0.0), FitResult("b", {}, {}, 0, 0, 49, 3, 0.0, 1.0)])


def test_fit_result_to_params_and_file(tmp_path):
    rng = np.random.default_rng(6)
    w = speeds()
    tau = stribeck(w) + rng.normal(0, 5e-5, w.size)
    res = _candidates(w, np.zeros_like(w), tau)
    name = select_model(res)
    path = tmp_path / "f.toml"
    write_results(path, res[name].to_params(side="motor", ratio=222.18),
                  fit_info(res[name], res))
    p, info = read_results(path)
    assert p.model == "stribeck" and p.coulomb == pytest.approx(TC, rel=0.02)
    assert set(info["candidates"]) == set(res)


# --- plateaus -----------------------------------------------------------------------------------


def test_steady_plateaus():
    rng = np.random.default_rng(7)
    dt = 1e-3
    levels = [0.0, 50.0, 100.0, -50.0, -200.0, 0.0]
    hold = 2.0
    t = np.arange(0, hold * len(levels), dt)
    target = np.array([levels[int(x // hold)] for x in t])
    # first-order speed response, tau_s = 0.1 s, plus noise; torque has an inertia term
    w = np.zeros_like(t)
    for k in range(1, t.size):
        w[k] = w[k - 1] + (target[k] - w[k - 1]) * dt / 0.1
    acc = np.gradient(w, dt)
    wn = w + rng.normal(0, 0.2, t.size)
    tau = stribeck(w) + 2.09e-4 * acc + rng.normal(0, 1e-4, t.size)
    theta = np.cumsum(w) * dt
    # an oscillation in the middle of the 100 rad/s stroke splits it
    bump = (t > 5.4) & (t < 5.6)
    wn[bump] += 15.0 * np.sin(2 * np.pi * 30 * t[bump])
    p = steady_plateaus(t, wn, tau, target, theta, settle_s=1.0, window_s=0.1)
    assert list(p.w_target) == [50.0, 100.0, 100.0, -50.0, -200.0]
    assert np.all(p.t_start >= np.array([3.0, 5.0, 5.6, 7.0, 9.0]))
    assert p.t_end[0] < 4.0 and p.t_end[1] < 5.4 and p.t_start[2] > 5.6
    assert np.allclose(p.w_mean, p.w_target, atol=0.1)
    # means are the steady friction torque, not polluted by acceleration
    assert np.allclose(p.tau_mean, stribeck(p.w_target), atol=5e-5)
    assert np.all(p.n >= 20) and np.all(np.isfinite(p.theta_mean))
    # no settle time: a transient would be kept, std test still rejects the steep part
    loose = steady_plateaus(t, wn, tau, target, settle_s=0.0, window_s=0.1, std_abs=1e9,
                            std_rel=1e9, tol_abs=1e9, tol_rel=0.0)
    assert loose.t_start[0] == pytest.approx(2.0, abs=0.06)


# --- inertia ------------------------------------------------------------------------------------


def _step_record(j, beta, tc, tau1, tau2, t_step, dt=1e-3, T=2.0, cpr=16384, seed=8):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, T, dt)
    tau = np.where(t < t_step, tau1, tau2)
    w = np.empty_like(t)
    w[0] = (tau1 - tc) / beta
    theta = np.empty_like(t)
    theta[0] = 0.0
    sub = 20
    h = dt / sub
    wk, thk = w[0], 0.0
    for k in range(1, t.size):
        for _ in range(sub):
            wk += (tau[k - 1] - tc - beta * wk) / j * h
            thk += wk * h
        w[k] = wk
        theta[k] = thk
    q = 2 * np.pi / cpr
    counts = np.floor(theta / q) + rng.integers(-1, 2, t.size) * (rng.random(t.size) < 0.2)
    w_meas = np.concatenate([[w[0]], np.diff(counts) * q / dt])
    tau_meas = tau + rng.normal(0, 2e-4, t.size)
    return t, w_meas, tau_meas


def test_fit_inertia_step_recovers_j_beta():
    j, beta, tc = 2.09e-4, 1.0e-3, 0.0135
    t, w, tau = _step_record(j, beta, tc, 0.03, 0.06, t_step=0.5)
    r = fit_inertia_step(t, w, tau)
    assert r.params["j"] == pytest.approx(j, rel=0.01)
    assert r.params["beta"] == pytest.approx(beta, rel=0.01)
    assert r.params["tau_c"] == pytest.approx(tc, rel=0.05)
    assert abs(r.params["j"] - j) < 5 * r.stderr["j"]
    assert 0 < r.stderr["j"] < 0.02 * j
    # tau_c known: a step from rest-speed record at one torque level is enough
    t, w, tau = _step_record(j, beta, tc, tc, 0.05, t_step=0.0, T=1.0)
    r2 = fit_inertia_step(t, w, tau, tau_c=tc)
    assert r2.params["j"] == pytest.approx(j, rel=0.01)
    assert r2.params["beta"] == pytest.approx(beta, rel=0.01)
    with pytest.raises(FitError, match="not separable"):
        fit_inertia_step(t, w, np.full_like(t, 0.05))


# --- breakaway ----------------------------------------------------------------------------------


def karnopp_ramp(ts, tc, ws, rate=0.01, j=2.09e-4, sig=4e-5, T=3.0, dt=1e-3, cpr=16384,
                 jitter=0.3, seed=9):
    """Karnopp stick-slip on a torque ramp tau = rate*t, sampled with a quantised encoder."""
    rng = np.random.default_rng(seed)
    sub = 20
    h = dt / sub
    dv = 1e-3
    t = np.arange(0.0, T, dt)
    theta = np.empty_like(t)
    wk = thk = 0.0
    for k in range(t.size):
        for s in range(sub):
            tau = rate * (t[k] + s * h)
            if abs(wk) < dv:
                if abs(tau) <= ts:
                    wk = 0.0
                    continue
                f = math.copysign(ts, tau)
            else:
                f = math.copysign(tc + (ts - tc) * math.exp(-((wk / ws) ** 2)), wk) + sig * wk
            wk += (tau - f) / j * h
            thk += wk * h
        theta[k] = thk
    q = 2 * np.pi / cpr
    counts = np.floor(theta / q) + rng.integers(-1, 2, t.size) * (rng.random(t.size) < jitter)
    w = np.concatenate([[0.0], np.diff(counts) * q / dt])
    tau_meas = rate * t + rng.normal(0, 1e-4, t.size)
    return t, w, tau_meas


# ws = 1e-3: classic Karnopp, friction drops to Coulomb as soon as the stick band is left;
# ws = 20: a wide Stribeck curve (parabolic start); ts = tc: no stiction peak at all.
@pytest.mark.parametrize(("ts", "ws"), [(0.018, 1e-3), (0.018, 20.0), (0.0135, 20.0)])
def test_breakaway_on_karnopp_ramp(ts, ws):
    t, w, tau = karnopp_ramp(ts, 0.0135, ws)
    b = breakaway(t, w, tau)
    assert b.tau == pytest.approx(ts, rel=0.05)
    assert b.noise > 0 and b.t_detect > b.t0
    # the naive answer (torque when speed first exceeds the threshold) is later
    assert b.t_detect - b.t0 > 0.005


def test_breakaway_negative_ramp_and_no_motion():
    t, w, tau = karnopp_ramp(0.018, 0.0135, 20.0)
    b = breakaway(t, -w, -tau)
    assert b.tau == pytest.approx(-0.018, rel=0.05)
    t, w, tau = karnopp_ramp(0.05, 0.04, 20.0)  # never breaks away in 3 s (max 0.03)
    with pytest.raises(FitError, match="never rises"):
        breakaway(t, w, tau)
