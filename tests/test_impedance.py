"""Impedance closed loop on the HIL: eq. 3.9 / 3.10 and stability against ISO contacts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drive.scenario import Scenario
from drive.tools.bench.accuracy import run
from firmware_py.config import ControllerConfig
from firmware_py.iso15066 import body_regions
from firmware_py.tomlconf import replace
from hil.params import PlantParams

PUSH = 5.0  # N m
A_D = 0.01  # rad/N m, soft so the deflection is well above encoder and noise
NO_FRICTION = {"gearbox": {"friction": {"coulomb": 0.0, "viscous": 0.0, "stiction": 0.0}}}


def _cfg(imp_type: int, zeta: float, r_d: float = 4.0) -> ControllerConfig:
    return replace(ControllerConfig(), {
        "impedance": {"type": imp_type, "a_d": A_D, "r_d": r_d, "zeta_d": zeta},
        "friction": {"enabled": False},
        "collision": {"reaction": "none"},  # the law under test must not be switched
    })


def _push_response(imp_type: int, zeta: float, r_d: float = 4.0) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Link angle (rad, true) after a near-step push of PUSH N m at 0.3 s, held 1.6 s."""
    plant = replace(PlantParams(), NO_FRICTION)
    sc = Scenario("push_step", 2.0, plant={"push": {"torque": PUSH, "start_s": 0.3,
                                                     "hold_s": 1.6, "ramp_s": 0.005}})
    r = run(plant, _cfg(imp_type, zeta, r_d), sc)
    m = r.t >= 0.3
    return r.t[m] - 0.3, r.true_angle[m]


@pytest.mark.parametrize("imp_type, r_d", [(1, 4.0), (2, 4.0)])
def test_static_deflection_is_tau_d_times_a_d(imp_type: int, r_d: float) -> None:
    # eq. 3.9 / 3.10 at rest: K_d * theta_tilde = tau_d (type 1), (J_d/J) tau_d (type 2)
    t, th = _push_response(imp_type, 0.99, r_d)
    hold = (t > 1.3) & (t < 1.6)
    deflection = -float(np.mean(th[hold]))  # positive tau_d opposes positive motion
    expected = PUSH * A_D * (1.0 if imp_type == 1 else 1.0 / r_d)
    assert deflection == pytest.approx(expected, rel=0.05)


def test_type1_step_response_has_damping_zeta_d() -> None:
    zeta = 0.5
    t, th = _push_response(1, zeta)
    defl = -th
    static = float(np.mean(defl[(t > 1.3) & (t < 1.6)]))
    overshoot = (float(np.max(defl[t < 1.6])) - static) / static
    assert overshoot > 0.02
    ln = math.log(overshoot)
    zeta_measured = -ln / math.sqrt(math.pi**2 + ln**2)
    assert zeta_measured == pytest.approx(zeta, abs=0.08)
    # and the static value is still tau_d * A_d
    assert static == pytest.approx(PUSH * A_D, rel=0.05)


REGIONS = sorted(body_regions().values(), key=lambda r: r.k)


A_CONTACT = 0.02  # rad/N m: the impedance gives 17.5 N m for 20 deg into the body


@pytest.mark.parametrize("imp_type", [1, 2])
def test_stable_and_yielding_against_every_iso_stiffness(imp_type: int) -> None:
    """The link, sent to 30 deg, meets a clamped body part at 10 deg (every region of the ISO
    table, 10 to 150 N/mm). It stays bounded, settles without a limit cycle, and yields: the
    contact torque at rest is the impedance's K_d in series with the body's spring (eq. 3.9
    at rest), below the region's quasi-static limit."""
    cfg = replace(_cfg(imp_type, 0.99, 1.0), {"impedance": {"a_d": A_CONTACT}})
    plant = replace(PlantParams(), NO_FRICTION)
    lever, target, surface = 0.5, math.radians(30.0), math.radians(10.0)
    failures = []
    for reg in REGIONS:
        sc = Scenario("clamp", 2.5, moves=((0.1, 30.0),),
                      plant={"contact": {"kind": "clamped", "region": reg.name,
                                         "surface_deg": 10.0, "lever": lever,
                                         "side": "above"}})
        r = run(plant, cfg, sc)
        th = r.true_angle
        assert np.all(np.isfinite(th)), reg.name
        k_body = reg.k * lever**2  # N m/rad at the joint
        k_d = 1.0 / A_CONTACT
        expected = (target - surface) / (1.0 / k_d + 1.0 / k_body)
        # the link bounces off the stiff body (10 kg m^2 reflected inertia at 0.5 rad/s),
        # then rings down: check the last 0.5 s against the first 0.5 s of contact
        touch = r.t10k[np.flatnonzero(np.abs(r.truth) > 0)[0]]
        first = (r.t10k >= touch) & (r.t10k < touch + 0.5)
        late = r.t10k >= r.t10k[-1] - 0.5
        tau = float(np.mean(np.abs(r.truth[late])))
        ring_late = float(np.ptp(r.truth[late]))
        ring_first = float(np.ptp(r.truth[first]))
        ok = (float(np.max(np.degrees(th))) < 20.0  # bounded: the body stops the link
              and ring_late < 0.5 * ring_first  # the oscillation decays (stable)
              and abs(tau - expected) < 0.2 * expected  # yields as the impedance says
              and float(np.max(np.abs(r.truth[late]))) / lever < reg.f_quasi_static)
        if not ok:
            failures.append((reg.name, reg.k, tau, expected, ring_first, ring_late))
    assert not failures, failures
