"""The seed 003 arm: kinematics, the eq. 19 law on the two-unit HIL plant, its checks.

A small lockstep harness (sense, step, advance, one tick of actuation delay as in the HIL) runs
the ArmController on the ArmPlant without a bus. The physics the assertions compare against
is written out here (finite differences, potential and kinetic energy from the links' centres
of mass), not taken from the code under test.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from firmware_py import arm
from firmware_py.arm import ArmGeometry
from firmware_py.config import ControllerConfig
from firmware_py.controllers.opspace import (
    ArmController,
    CartesianSetpoint,
    OpSpaceConfig,
    dls_force,
)
from firmware_py.errors import ConfigError
from firmware_py.observers.arm_momentum import ArmMomentumInput, ArmMomentumObserver
from firmware_py.step import ENABLED, FAULT, RUNNING, Command, Feedback
from firmware_py.tomlconf import replace
from hil.arm import ArmPlant
from hil.plant import PlantInput, Sensors
from hil.presets import ArmPreset, arm_preset

PRESET: ArmPreset = arm_preset("rdht2")
GEO = PRESET.geometry


@dataclass(frozen=True)
class System:
    """The part of firmware_py.config.SystemConfig the arm controller reads."""

    base: ControllerConfig
    axes: tuple[ControllerConfig, ...]
    names: tuple[str, ...]
    opspace: dict[str, Any]


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def system(opspace: dict[str, Any] | None = None,
           tables: dict[str, Any] | None = None) -> System:
    """The preset's mapping as a System: each [[axis]] table over the top-level tables
    (``tables`` overrides those)."""
    cfg = _merge(dict(PRESET.config), tables or {})
    axes_tables, table = cfg.pop("axis"), cfg.pop("opspace")
    names, axes = [], []
    for t in axes_tables:
        t = dict(t)
        names.append(t.pop("name"))
        node = t.pop("node")
        merged = _merge(_merge(cfg, t), {"loop": {"node_id": node}})
        axes.append(replace(ControllerConfig(), merged))
    base = {k: v for k, v in cfg.items() if k != "controller"}
    return System(base=replace(ControllerConfig(), base), axes=tuple(axes), names=tuple(names),
                  opspace=_merge(table, opspace or {}))


class Rig:
    """Plant and controller in lockstep; the set point of tick n acts during tick n + 1."""

    def __init__(self, plant_over: dict[str, Any] | None = None,
                 opspace: dict[str, Any] | None = None,
                 tables: dict[str, Any] | None = None) -> None:
        self.plant = ArmPlant(PRESET.arm_params(plant_over))
        self.x = self.plant.initial_state()
        self.ctl = ArmController(system(opspace, tables))
        self.cs = self.ctl.initial_state()
        self.sensors = [Sensors(), Sensors()]
        self.fbs = [Feedback(), Feedback()]
        self.cmds = [Command(), Command()]
        self.us = [PlantInput(), PlantInput()]
        self.sp = CartesianSetpoint(enable=True, run=True)
        self.sp.x, self.sp.y = self.x.p_e
        self.loadenc = [p.link.load_encoder for p in self.plant.params.joints]

    def tick(self) -> None:
        for j in (0, 1):
            s, fb = self.sensors[j], self.fbs[j]
            self.plant.sense(self.x, j, s)
            fb.tick = self.x.tick
            fb.motor_angle, fb.motor_speed, fb.iq = s.motor_angle, s.motor_speed, s.iq
            fb.load_angle = s.load_angle if self.loadenc[j] else math.nan
            fb.phase_current, fb.sensor_torque = s.phase_current, s.sensor_torque
        self.ctl.step(self.cs, self.fbs, self.sp, self.cmds)
        self.plant.advance(self.x, self.us)
        for u, c in zip(self.us, self.cmds, strict=True):  # applied from the next tick on
            u.iq_ref = c.iq_ref
            u.torque_on = c.mode in (ENABLED, RUNNING)

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / self.plant.tick_dt)):
            self.tick()

    @property
    def q(self) -> tuple[float, float]:
        return (self.x.joints[0].th_l, self.x.joints[1].th_l)


def pose(deg: tuple[float, float]) -> dict[str, Any]:
    return {"initial_deg": list(deg)}


# --- kinematics and the model, against independent calculations -------------------------------


def test_jacobian_matches_finite_differences() -> None:
    rng = random.Random(14)
    geo = ArmGeometry(l1=0.32, l2=0.27, m1=1.0, m2=0.5, c1=0.2, c2=0.1)
    h = 1e-6
    for _ in range(50):
        q = (rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi, math.pi))
        s = rng.choice((None, rng.uniform(0.0, geo.l2)))
        jac = np.array(arm.jacobian(geo, q, s))
        at = geo.l2 if s is None else s
        num = np.empty((2, 2))
        for k in (0, 1):
            dq = [0.0, 0.0]
            dq[k] = h
            plus = arm.point(geo, (q[0] + dq[0], q[1] + dq[1]), at)
            minus = arm.point(geo, (q[0] - dq[0], q[1] - dq[1]), at)
            num[:, k] = (np.array(plus) - np.array(minus)) / (2 * h)
        assert np.allclose(jac, num, atol=1e-8), (q, s)
        if s is None:
            assert arm.fk(geo, q) == arm.point(geo, q, geo.l2)


def _potential(geo: ArmGeometry, q: tuple[float, float]) -> float:
    """g times the height of every mass (links' centres of mass, the payload)."""
    y1 = geo.c1 * math.sin(q[0])
    y2 = geo.l1 * math.sin(q[0]) + geo.c2 * math.sin(q[0] + q[1])
    yt = geo.l1 * math.sin(q[0]) + geo.l2 * math.sin(q[0] + q[1])
    return geo.g * (geo.m1 * y1 + geo.m2 * y2 + geo.payload * yt)


def _kinetic(geo: ArmGeometry, q: tuple[float, float], dq: tuple[float, float]) -> float:
    """1/2 sum m |v_c|^2 + 1/2 i w^2 of both links and the payload."""
    s1, c1, s12, c12 = math.sin(q[0]), math.cos(q[0]), math.sin(sum(q)), math.cos(sum(q))
    w1, w12 = dq[0], dq[0] + dq[1]
    v1 = (geo.c1 * w1) ** 2

    def v2(r: float) -> float:  # |v|^2 of the point at r along link 2
        return (-geo.l1 * s1 * w1 - r * s12 * w12) ** 2 + (geo.l1 * c1 * w1 + r * c12 * w12) ** 2

    return 0.5 * (geo.m1 * v1 + geo.i1 * w1**2 + geo.m2 * v2(geo.c2) + geo.i2 * w12**2
                  + geo.payload * v2(geo.l2))


def test_gravity_and_mass_matrix_from_the_energies() -> None:
    rng = random.Random(3)
    geo = ArmGeometry(l1=0.32, l2=0.32, m1=1.0, m2=0.5, c1=0.27, c2=0.22, i1=0.008,
                      i2=0.005, payload=0.4)
    h = 1e-6
    for _ in range(30):
        q = (rng.uniform(-3, 3), rng.uniform(-3, 3))
        g = arm.gravity(geo, q)
        for k in (0, 1):
            e = (h, 0.0) if k == 0 else (0.0, h)
            dv = (_potential(geo, (q[0] + e[0], q[1] + e[1]))
                  - _potential(geo, (q[0] - e[0], q[1] - e[1]))) / (2 * h)
            assert g[k] == pytest.approx(dv, abs=1e-7)
        dq = (rng.uniform(-2, 2), rng.uniform(-2, 2))
        m = np.array(arm.mass_matrix(geo, q))
        v = np.array(dq)
        assert 0.5 * v @ m @ v == pytest.approx(_kinetic(geo, q, dq), rel=1e-12)
        # the HIL's folded eq. 4: M q'' + C q' + G = T
        tau = (rng.uniform(-5, 5), rng.uniform(-5, 5))
        acc = geo.dynamics.acceleration(*q, *dq, *tau)
        lhs = m @ np.array(acc) + np.array(arm.coriolis(geo, q, dq)) + np.array(g)
        assert np.allclose(lhs, tau, rtol=0, atol=1e-9)


def test_coriolis_transpose_from_the_mass_matrix_rate() -> None:
    """M' by finite differences along q', and C^T q' = M' q' - C q' (M' = C + C^T)."""
    rng = random.Random(9)
    geo = ArmGeometry(l1=0.32, l2=0.3, m1=1.0, m2=0.5, c1=0.27, c2=0.2, payload=0.3)
    h = 1e-6
    for _ in range(30):
        q = (rng.uniform(-3, 3), rng.uniform(-3, 3))
        dq = (rng.uniform(-2, 2), rng.uniform(-2, 2))
        mp = np.array(arm.mass_matrix(geo, (q[0] + h * dq[0], q[1] + h * dq[1])))
        mm = np.array(arm.mass_matrix(geo, (q[0] - h * dq[0], q[1] - h * dq[1])))
        rate = (mp - mm) / (2 * h)
        assert np.allclose(arm.mass_matrix_rate(geo, q, dq), rate, atol=1e-7)
        want = rate @ np.array(dq) - np.array(arm.coriolis(geo, q, dq))
        assert np.allclose(arm.coriolis_transpose(geo, q, dq), want, atol=1e-7)


# --- the law on the plant ----------------------------------------------------------------------


def _unlike_model(rng: random.Random) -> dict[str, float]:
    """A seeded arm unlike the model: masses, centres and inertias 0.9 to 1.1 times the
    model's, up to 0.1 kg at the tip (a ``geometry`` table for ``Rig``)."""
    geo = {k: getattr(GEO, k) * rng.uniform(0.9, 1.1) for k in ("m1", "m2", "c1", "c2", "i1",
                                                                 "i2")}
    return {**geo, "payload": rng.uniform(0.0, 0.1)}


def _mean_p_e(rig: Rig, ticks: int = 400) -> np.ndarray:
    """The end effector's mean position over the next ``ticks``."""
    got = []
    for _ in range(ticks):
        rig.tick()
        got.append(rig.x.p_e)
    return np.mean(got, axis=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("unlike", [False, True])
def test_static_cartesian_stiffness(seed: int, unlike: bool) -> None:
    """A constant end-effector force deflects it by K_e^-1 F (eq. 24), gravity on: from P_0
    on the model's arm; on an arm unlike the model, from where it settled before the push
    (the gravity error only moves that pose)."""
    rng = random.Random(seed + (200 if unlike else 0))
    geo = _unlike_model(rng) if unlike else {}
    deg = (rng.uniform(0.0, 60.0), rng.uniform(40.0, 110.0))
    ang = rng.uniform(0, 2 * math.pi)
    mag = rng.uniform(3.0, 6.0)
    f = np.array([mag * math.cos(ang), mag * math.sin(ang)])
    ke = [[150.0, 30.0], [30.0, 100.0]]
    rig = Rig({**pose(deg), "geometry": geo,
               "push": {"fx": f[0], "fy": f[1], "start_s": 2.5, "ramp_s": 0.5, "hold_s": 5.0}},
              {"k_e": ke})
    p0 = np.array([rig.sp.x, rig.sp.y])
    rig.run(2.1)
    before = _mean_p_e(rig)
    rig.run(2.0)
    dp = _mean_p_e(rig) - (before if unlike else p0)
    assert all(c.mode == RUNNING for c in rig.cmds)
    want = np.linalg.solve(np.array(ke), f)
    err = np.linalg.norm(dp - want) / np.linalg.norm(want)
    assert err < 0.05, (geo, deg, f, dp, want, err)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gravity_compensation_holds_a_random_pose(seed: int) -> None:
    rng = random.Random(100 + seed)
    deg = (rng.uniform(-30.0, 70.0), rng.uniform(20.0, 120.0))
    rig = Rig(pose(deg))
    rig.run(2.0)  # the start: the motors take the arm's weight from the springs
    worst = 0.0
    for _ in range(1000):
        rig.tick()
        worst = max(worst, *(abs(math.degrees(a) - d) for a, d in zip(rig.q, deg, strict=True)))
    assert all(c.mode == RUNNING and not c.collision for c in rig.cmds)
    assert worst < 0.5, (deg, worst)


@pytest.mark.parametrize("seed", [26, 3, 8])
def test_passive_at_the_end_effector_port(seed: int) -> None:
    """Storage (seed 003 eq. 25): H = 1/2 q'^T M_r q' + 1/2 (P_e - P_0)^T K_e (P_e - P_0).
    Over a random push (ramps of 0.2 s or more: inside the 0 to 6 Hz band where eq. 18 holds),
    H(t) - H(t0) minus the work the push did on the end effector stays below 5 % of that work
    (eq. 26, H' <= P_e'^T F, assumes T_r = T_s; the units' torque loops are not ideal and
    inject a little: 3.3 % at worst over 12 seeds, seed 3; 0 within noise for most)."""
    rng = random.Random(seed)
    ke = np.array([[120.0, 20.0], [20.0, 90.0]])
    pu = {"fx": rng.uniform(-8, 8), "fy": rng.uniform(-8, 8), "start_s": 0.8,
          "ramp_s": rng.uniform(0.2, 0.5), "hold_s": rng.uniform(0.2, 0.8)}
    # the ISO supervisor, which moves P_0 to an arm pushed past the speed limit, is off
    rig = Rig({**pose((20.0, 70.0)), "push": pu},
              {"k_e": ke.tolist(), "d_e": [[6.0, 1.0], [1.0, 5.0]]},
              {"safety": {"speed_limit": False}, "limits": {"load_speed": 20.0}})
    p0 = np.array([rig.sp.x, rig.sp.y])
    fvec = np.array([pu["fx"], pu["fy"]])
    dt = rig.plant.tick_dt

    def storage() -> float:
        q = rig.q
        dq = (rig.x.joints[0].w_l, rig.x.joints[1].w_l)
        e = np.array(rig.x.p_e) - p0
        return _kinetic(GEO, q, dq) + 0.5 * e @ ke @ e

    def push(t: float) -> float:
        s = t - pu["start_s"]
        ramp, hold = pu["ramp_s"], pu["hold_s"]
        return float(np.interp(s, [0, ramp, ramp + hold, 2 * ramp + hold], [0, 1, 1, 0],
                               left=0.0, right=0.0))

    rig.run(0.6)
    h0, work, worst, wmax = storage(), 0.0, -math.inf, 0.0
    for _ in range(round(2.4 / dt)):
        t, p = rig.x.t, np.array(rig.x.p_e)
        rig.tick()
        work += push(t + 0.5 * dt) * fvec @ (np.array(rig.x.p_e) - p)
        worst = max(worst, storage() - h0 - work)
        wmax = max(wmax, abs(work))
        assert not rig.cmds[0].speed_limited
    assert wmax > 0.05  # the push did work
    assert worst < 0.05 * wmax, (worst, wmax)


def _step_speed(deg: tuple[float, float], dx: float, dy: float, load_speed: float = 0.4,
                load_encoder: bool = True, seconds: float = 2.5,
                geometry: dict[str, float] | None = None,
                settle_m: float = 5e-3) -> tuple[float, Rig]:
    """A Cartesian step of (dx, dy) m from ``deg`` under ``limits.load_speed`` (on the true
    arm ``geometry``, the model's by default): the HIL's true end-effector speed at its peak,
    over the ISO limit of the contact point; the arm ends within ``settle_m`` of the goal."""
    rig = Rig({**pose(deg), "geometry": geometry or {}},
              tables={"limits": {"load_speed": load_speed},
                      "loop": {"use_load_encoder": load_encoder}})
    rig.run(0.3)
    rig.sp.x += dx
    rig.sp.y += dy
    worst = 0.0
    for _ in range(round(seconds / rig.plant.tick_dt)):
        p = rig.x.p_e
        rig.tick()
        v = math.hypot(rig.x.p_e[0] - p[0], rig.x.p_e[1] - p[1]) / rig.plant.tick_dt
        worst = max(worst, v)
    assert all(c.mode == RUNNING for c in rig.cmds), (deg, dx, dy, rig.cs.fault)
    off = math.hypot(rig.x.p_e[0] - rig.sp.x, rig.x.p_e[1] - rig.sp.y)
    assert off < settle_m, (deg, dx, dy, off)
    return worst / rig.ctl.v_lim, rig


def test_cartesian_reference_keeps_the_iso_speed_of_the_contact_point() -> None:
    """limits.load_speed = 0.4 rad/s caps each axis's ISO limit: the contact point may move at
    min(0.4 * 0.64, 0.4 * 0.32) m/s. A 12 cm step: the reference tops out at 0.8 of it
    (``speed_fraction``) under 0.3 m/s^2, and the arm's true speed peaks at 0.81 x the limit
    (1.17 x with 0.995, 1 m/s^2, the critically damped tracker and the P_0 = P_e backstop)."""
    ratio, rig = _step_speed((20.0, 80.0), -0.12, 0.0)
    assert rig.ctl.v_lim == pytest.approx(0.4 * 0.32)
    assert rig.ctl.v_max == pytest.approx(0.8 * 0.4 * 0.32)
    assert ratio <= 1.05, ratio


def _step_cases(n: int, seed: int) -> list[tuple[tuple[float, float], float, float]]:
    """n steps of 4 to 15 cm between seeded poses inside the joints' travel."""
    rng = random.Random(seed)
    out: list[tuple[tuple[float, float], float, float]] = []
    while len(out) < n:
        a = (rng.uniform(-10, 60), rng.uniform(40, 110))
        b = (a[0] + rng.uniform(-25, 25), a[1] + rng.uniform(-30, 30))
        if not (-20 <= b[0] <= 70 and 35 <= b[1] <= 120):
            continue
        pa = arm.fk(GEO, (math.radians(a[0]), math.radians(a[1])))
        pb = arm.fk(GEO, (math.radians(b[0]), math.radians(b[1])))
        if 0.04 <= math.hypot(pb[0] - pa[0], pb[1] - pa[1]) <= 0.15:
            out.append((a, pb[0] - pa[0], pb[1] - pa[1]))
    return out


@pytest.mark.parametrize("k", range(4))
def test_iso_speed_over_seeded_steps(k: int) -> None:
    """The true contact-point speed over seeded steps (alternately with and without the joint
    encoders) stays within 1.05 x the ISO limit, no fault: worst 1.011 x over the 16 of
    ``_step_cases(16, 7)`` with them, 1.005 x without. Before (top speed 0.995, 1 m/s^2,
    P_0 = P_e over the limit): 1.1 to 1.43 x, and the 1.5 x overspeed fault on the fourth."""
    ratio, _ = _step_speed(*_step_cases(4, 7)[k], load_encoder=k % 2 == 0)
    assert ratio <= 1.05, (k, ratio)


@pytest.mark.parametrize("k", [0, 5])
def test_iso_speed_on_arms_unlike_the_model(k: int) -> None:
    """The same bar on seeded arms whose masses, centres and inertias are 0.9 to 1.1 times the
    model's (up to 0.1 kg at the tip): worst 0.93 x over the 8 of ``_step_cases(8, 11)``; the
    gravity error leaves the arm up to 10 mm from the goal."""
    rng = random.Random(5)
    draws = [_unlike_model(rng) for _ in range(8)]
    ratio, _ = _step_speed(*_step_cases(8, 11)[k], load_encoder=k % 2 == 0,
                           geometry=draws[k], settle_m=0.015)
    assert ratio <= 1.05, (k, ratio)


@pytest.mark.parametrize("k", [1, 4])
def test_slow_iso_limit_is_not_a_false_overspeed(k: int) -> None:
    """load_speed = 0.2 rad/s (0.064 m/s at the end effector): the links' speed from the motor
    encoders less the sensed twist (eq. 5) holds these steps without the overspeed fault that
    the 4096-count joint encoders' quantisation raised. Below the feedforward's dead zone the
    units stick and surge: 1.14 x the limit at worst over ``_step_cases(8, 7)``."""
    ratio, _ = _step_speed(*_step_cases(5, 7)[k], load_speed=0.2, seconds=4.0)
    assert ratio < 1.2, (k, ratio)


# --- refusals and safe stops -------------------------------------------------------------------


@pytest.mark.parametrize("k_e, eig", [([[100.0, 0.0], [0.0, -5.0]], "-5"),
                                      ([[100.0, 200.0], [200.0, 100.0]], "-100")])
def test_indefinite_stiffness_is_refused_in_one_line(k_e: list[list[float]], eig: str) -> None:
    with pytest.raises(ConfigError) as e:
        ArmController(system({"k_e": k_e}))
    msg = str(e.value)
    assert "\n" not in msg and "opspace.k_e" in msg and f"eigenvalue {eig} " in msg


@pytest.mark.parametrize("table, what", [({"d_e": [[5.0, 1.0], [0.0, 5.0]]}, "symmetric"),
                                         ({"d_e": [[0.0, 0.0], [0.0, 5.0]]}, "eigenvalue 0 "),
                                         ({"k_e": [[1.0, 0.0]]}, "2x2"),
                                         ({"dls_damping": 0.0}, "dls_damping"),
                                         ({"speed_fraction": 1.2}, "speed_fraction"),
                                         ({"gain": 1.0}, "opspace.gain")])
def test_bad_opspace_tables_are_refused(table: dict[str, Any], what: str) -> None:
    with pytest.raises(ConfigError, match=what):
        OpSpaceConfig.from_table(table)


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("name", ["motor_angle", "motor_speed", "iq", "load_angle",
                                  "sensor_torque"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_feedback_is_a_safe_stop_of_every_axis(axis: int, name: str,
                                                          bad: float) -> None:
    rig = Rig(pose((30.0, 60.0)))
    rig.run(0.2)
    assert all(c.mode == RUNNING for c in rig.cmds)
    setattr(rig.fbs[axis], name, bad)
    rig.ctl.step(rig.cs, rig.fbs, rig.sp, rig.cmds)
    for c in rig.cmds:
        assert c.mode == FAULT and c.iq_ref == 0.0 and c.fault
    rig.tick()  # finite again: the fault is latched
    assert all(c.mode == FAULT and c.iq_ref == 0.0 for c in rig.cmds)


def test_one_axis_fault_stops_both() -> None:
    rig = Rig(pose((30.0, 60.0)))
    rig.run(0.2)
    rig.fbs[1].drive_fault = True
    rig.ctl.step(rig.cs, rig.fbs, rig.sp, rig.cmds)
    assert [(c.mode, c.iq_ref) for c in rig.cmds] == [(FAULT, 0.0), (FAULT, 0.0)]


# --- the force estimate near the singularity --------------------------------------------------


def test_force_estimate_inverts_the_jacobian_transpose_away_from_the_singularity() -> None:
    rng = random.Random(5)
    for _ in range(20):
        q = (rng.uniform(-1, 1), rng.uniform(0.5, 2.5))
        jac = arm.jacobian(GEO, q)
        tau = (rng.uniform(-3, 3), rng.uniform(-3, 3))
        got = dls_force(jac, tau, 0.01, arm.sigma_min(jac))
        assert np.allclose(got, np.linalg.solve(np.array(jac).T, tau), rtol=1e-9)


def test_stretched_arm_keeps_the_force_estimate_finite_and_reports_dls() -> None:
    sv = np.linalg.svd(np.array(arm.jacobian(GEO, (0.3, 0.0))), compute_uv=False)
    jac = arm.jacobian(GEO, (0.3, 0.0))
    assert arm.sigma_min(jac) == pytest.approx(sv.min(), abs=1e-12)
    f = dls_force(jac, (1.0, -2.0), 0.01, arm.sigma_min(jac))
    assert all(math.isfinite(v) for v in f) and math.hypot(*f) <= math.hypot(1.0, -2.0) / 0.01
    # in closed loop, held stretched and pulled along the arm (the direction J^T cannot see)
    pull = {"fx": 4.0 * math.cos(math.radians(10.0)), "fy": 4.0 * math.sin(math.radians(10.0)),
            "start_s": 0.3, "hold_s": 1.0}
    rig = Rig({**pose((10.0, 0.4)), "push": pull})
    seen = []
    for _ in range(900):
        rig.tick()
        tau = math.hypot(*rig.cs.tau_hat)
        seen.append((rig.cs.dls_active, rig.cs.sigma_min, *rig.cs.f_hat, tau))
    arr = np.array(seen, dtype=float)
    assert np.isfinite(arr).all()
    assert arr[:, 0].all() and (arr[:, 1] < 0.01).all()  # damped throughout, and reported
    assert (np.hypot(arr[:, 2], arr[:, 3]) <= arr[:, 4] / 0.01 + 1e-9).all()
    assert all(c.mode == RUNNING for c in rig.cmds)


@pytest.mark.parametrize("load_encoder", [True, False])
def test_force_estimate_while_a_push_is_held(load_encoder: bool) -> None:
    """F_hat against the HIL's force while a 3 to 6 N push is held, over 3 seeded poses and
    directions: mean |F_hat - F| under 0.4 N on each (the momentum observer: 0.11 to 0.32 N;
    J^-T of the rigid per-joint observers: 1.9 to 7.1 N)."""
    rng = random.Random(1)
    for _ in range(3):
        deg = (rng.uniform(0, 60), rng.uniform(40, 110))
        ang, mag = rng.uniform(0, 2 * math.pi), rng.uniform(3, 6)
        f = (mag * math.cos(ang), mag * math.sin(ang))
        rig = Rig({**pose(deg), "push": {"fx": f[0], "fy": f[1], "start_s": 0.8, "ramp_s": 0.2,
                                         "hold_s": 1.0}},
                  tables={"loop": {"use_load_encoder": load_encoder}})
        err = []
        for _ in range(2000):
            rig.tick()
            if math.hypot(*rig.x.f_ext) > 0.98 * mag:
                err.append(math.dist(rig.cs.f_hat, rig.x.f_ext))
        assert len(err) > 900 and all(c.mode == RUNNING for c in rig.cmds)
        assert np.mean(err) < 0.4, (deg, f, np.mean(err), max(err))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_force_estimate_on_an_arm_unlike_the_model_is_its_gravity_error(seed: int) -> None:
    """On a seeded arm whose masses, centres and inertias are 0.9 to 1.1 times the model's
    (up to 0.1 kg at the tip), F_hat at rest is the model's gravity error at the end
    effector, J^-T (G_model - G_true), within 0.05 N: the observer is right up to its model."""
    rng = random.Random(300 + seed)
    geo = _unlike_model(rng)
    rig = Rig({**pose((rng.uniform(0, 60), rng.uniform(40, 110))), "geometry": geo})
    rig.run(0.8)
    f_hat, qs = [], []
    for _ in range(700):
        rig.tick()
        f_hat.append(rig.cs.f_hat)
        qs.append(rig.q)
    assert all(c.mode == RUNNING and not c.collision for c in rig.cmds)
    q = tuple(np.mean(qs, axis=0))
    dg = np.subtract(arm.gravity(GEO, q), arm.gravity(replace(GEO, geo), q))
    want = np.linalg.solve(np.array(arm.jacobian(GEO, q)).T, dg)
    got = np.mean(f_hat, axis=0)
    assert np.linalg.norm(want) > 0.1  # the model is off by more than the tolerance
    assert np.linalg.norm(got - want) < 0.05, (geo, got, want)


@pytest.mark.parametrize("sensed", [True, False])
def test_momentum_observer_recovers_an_external_torque_on_moving_links(sensed: bool) -> None:
    """Rigid links (and, without the sensor, rigid transmissions with the motors' inertia)
    integrated here from the Lagrangian model, swung about a pose by a PD law: a step of external
    torque is recovered within 2 % once Q has settled, whatever the links' coupling."""
    sys_ = system()
    axes = sys_.axes
    obs = ArmMomentumObserver(GEO, axes, (sensed, sensed), 200.0)
    jm = np.array([0.0, 0.0]) if sensed else np.array([a.model.ratio * a.model.j_m for a in axes])
    n = np.array([a.model.ratio for a in axes])
    ks = np.array([a.model.k_s for a in axes]) if sensed else np.full(2, np.inf)
    q, dq = np.array([0.4, 1.2]), np.zeros(2)
    ext = np.array([0.8, -0.5])  # N m on the joints, from 0.5 s
    inp = ArmMomentumInput()
    dt, sub = 1e-3, 5
    worst, theta_m = 0.0, None
    for k in range(1100):
        t = k * dt
        ref = np.array([0.4 + 0.3 * math.sin(4 * t), 1.2 + 0.4 * math.sin(6 * t)])
        tau = np.array(arm.gravity(GEO, tuple(q))) + 20.0 * (ref - q) - 2.0 * dq  # T_r or N tau_m
        # the motor leads the link by the twist T_r / k_s (eq. 5); its speed a backward
        # difference over the tick, as the drive's
        th = n * (q + tau / ks)
        inp.q, inp.omega_m = tuple(q), tuple((th - theta_m) / dt if theta_m is not None else dq)
        theta_m = th
        inp.sensor_torque, inp.tau_m, inp.tau_f = tuple(tau), tuple(tau / n), (0.0, 0.0)
        if k == 0:
            st = obs.init_state(inp)
        hat = obs.update(st, inp)
        if t > 1.0:  # 0.7 s after the step: Q has settled
            worst = max(worst, float(np.max(np.abs(np.array(hat) + ext))))
        e = ext if t >= 0.3 else np.zeros(2)
        for _ in range(sub):
            m = np.array(arm.mass_matrix(GEO, tuple(q))) + np.diag(jm)
            c = np.array(arm.coriolis(GEO, tuple(q), tuple(dq)))
            g = np.array(arm.gravity(GEO, tuple(q)))
            dq = dq + dt / sub * np.linalg.solve(m, tau + e - c - g)
            q = q + dt / sub * dq
    assert worst < 0.02 * np.abs(ext).max(), worst


# --- the HIL arm's contact and its per-joint views ----------------------------------------------


def test_clamped_hand_takes_the_series_spring_force() -> None:
    """The reference moved 2 cm into a hand pinned above the end effector: at rest the force is
    that of K_e in series with the hand's ISO spring, and each joint's truth is -(J^T F)_j."""
    k_h = 75e3  # N/m, hand_fingers (ISO/TS 15066 table A.2)
    rig = Rig({**pose((20.0, 80.0)),
               "contact": {"kind": "clamped", "region": "hand_fingers", "direction_deg": -90.0}})
    rig.run(0.5)
    rig.sp.y += 0.02
    rig.run(3.0)
    fy = np.mean([(rig.tick(), rig.x.f_ext[1])[1] for _ in range(300)])
    want = -0.02 / (1.0 / 120.0 + 1.0 / k_h)
    assert fy == pytest.approx(want, rel=0.05)
    assert rig.x.joints[0].contact and rig.x.joints[1].force_peak > 0
    jac = arm.jacobian(GEO, rig.q)
    tau = -np.array(jac).T @ np.array(rig.x.f_ext)
    assert [x.tau_d for x in rig.x.joints] == pytest.approx(tau.tolist(), rel=1e-5)


def test_free_hand_strikes_and_leaves() -> None:
    """A free hand thrown at the held end effector pushes it along its direction, then
    bounces off: the force is along the hand's direction and ends."""
    rig = Rig({**pose((20.0, 80.0)),
               "contact": {"kind": "free", "direction_deg": 180.0, "speed": 0.2, "gap": 0.01,
                           "start_s": 0.3}})
    forces = []
    for _ in range(1500):
        rig.tick()
        forces.append(rig.x.f_ext)
    f = np.array(forces)
    assert f[:, 0].min() < -1.0 and f[:, 0].max() <= 0.0  # pushes along -x only
    assert np.allclose(f[:, 1], 0.0, atol=1e-9)
    assert not rig.x.joints[0].contact and np.allclose(f[-100:], 0.0)


def test_joint_views_drive_the_arm_as_one_plant() -> None:
    plant = ArmPlant(PRESET.arm_params())
    a, b = plant.initial_state(), plant.initial_state()
    views = plant.views(b)
    us = [PlantInput(iq_ref=1.0, torque_on=True), PlantInput(iq_ref=0.5, torque_on=True)]
    for _ in range(20):
        plant.advance(a, us)
        for v, u in zip(views, us, strict=True):
            x = v.initial_state()
            v.advance(x, u)
        plant.advance_stored(b)
    assert [x.th_l for x in a.joints] == [x.th_l for x in b.joints]
    s1, s2 = Sensors(), Sensors()
    plant.sense(a, 1, s1)
    views[1].sense(views[1].initial_state(), s2)
    assert s1.load_angle == s2.load_angle and s1.sensor_torque == s2.sensor_torque
