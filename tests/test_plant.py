"""Plant physics: gear ratio, energy, static equilibrium, integrator stability, parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.errors import ConfigError, JointsenseError
from firmware_py.iso15066 import body_regions
from firmware_py.tomlconf import replace
from hil.params import PlantParams, load_plant, wolfrom_ratio
from hil.plant import Plant, PlantInput


def test_gear_ratio_matches_hand_calculation() -> None:
    # sun 11, planet Ps 36, planet Pa 16, fixed ring Ra 63, planet Pb 15, output ring Rb 63:
    # i0 = 1 + 63*36/(16*11) = 1 + 2268/176 = 13.88636..., iw = 1/(1 - 15*63/(16*63)) = 16
    assert wolfrom_ratio(11, 36, 16, 63, 15, 63) == pytest.approx(13.886363636 * 16, rel=1e-9)
    assert PlantParams().gearbox.ratio == pytest.approx(222.1818, abs=1e-4)


def _lossless(**over) -> PlantParams:
    base = {"gearbox": {"c_s": 0.0, "backlash": 0.0,
                        "friction": {"coulomb": 0.0, "viscous": 0.0, "stiction": 0.0}},
            "motor": {"current_noise_rms": 0.0}}
    base.update(over)
    return replace(PlantParams(), base)


def _energy(p: PlantParams, x) -> float:
    i = p.gearbox.ratio
    tw = x.th_m / i - x.th_l
    return (0.5 * p.motor.j_m * x.w_m**2 + 0.5 * p.link.j_l * x.w_l**2
            + 0.5 * p.gearbox.k_s * tw**2
            + p.link.mass * p.link.gravity * p.link.com * math.sin(x.th_l))


def test_energy_is_conserved_without_friction_and_damping() -> None:
    """Symplectic Euler: the energy oscillates by O(w dt) around a constant and does not drift."""
    p = _lossless()
    plant = Plant(p)
    x = plant.initial_state()
    x.w_l = 2.0  # kick the link: it swings under gravity against the gearbox spring
    kick = 0.5 * p.link.j_l * x.w_l**2
    e0 = _energy(p, x)
    u = PlantInput(torque_on=False)
    dev = []
    for _ in range(5000):  # 5 s
        plant.advance(x, u)
        dev.append(_energy(p, x) - e0)
    first, last = np.mean(dev[:500]), np.mean(dev[-500:])
    assert abs(last - first) < 1e-3 * kick
    assert max(map(abs, dev)) < 0.05 * kick


def test_friction_dissipates_energy() -> None:
    p = PlantParams()
    plant = Plant(p)
    x = plant.initial_state()
    x.w_m = 50.0
    e0 = _energy(p, x)
    for _ in range(500):
        plant.advance(x, PlantInput())
    assert _energy(p, x) < e0


@pytest.mark.parametrize("deg", [0.0, 30.0, 60.0])
def test_static_equilibrium_under_gravity(deg: float) -> None:
    p = replace(PlantParams(), {"simulation": {"initial_deg": deg},
                                "motor": {"current_noise_rms": 0.0}})
    plant = Plant(p)
    x = plant.initial_state()
    for _ in range(2000):  # the motor is held by stiction, the link settles on the spring
        plant.advance(x, PlantInput(torque_on=False))
    m_g_l_cos = p.link.mass * p.link.gravity * p.link.com * math.cos(x.th_l)
    assert x.w_l == pytest.approx(0.0, abs=1e-6)
    assert x.tau_s == pytest.approx(m_g_l_cos, rel=1e-4)


def test_motor_holds_only_below_stiction() -> None:
    p = PlantParams()
    plant = Plant(p)
    x = plant.initial_state()
    gravity_iq = p.gravity_torque(0.0) / p.gearbox.ratio / p.motor.kt
    below = (p.gearbox.friction.stiction * 0.9) / p.motor.kt
    for _ in range(200):
        plant.advance(x, PlantInput(iq_ref=gravity_iq + below, torque_on=True))
    assert x.w_m == 0.0
    above = (p.gearbox.friction.stiction * 1.1) / p.motor.kt
    for _ in range(200):
        plant.advance(x, PlantInput(iq_ref=gravity_iq + above, torque_on=True))
    assert x.w_m > 0.0


def _spectral_radius(k: float, c: float, m: float, dt: float) -> float:
    """Of one semi-implicit Euler step of m x'' + c x' + k x = 0 (v first, then x)."""
    a = np.array([[1.0 - dt * c / m, -dt * k / m],
                  [dt * (1.0 - dt * c / m), 1.0 - dt * dt * k / m]])
    return float(max(abs(np.linalg.eigvals(a))))


def test_integrator_is_stable_for_the_stiffest_contact() -> None:
    """Every contact mode of the ISO table is a contraction at the internal rate."""
    p = PlantParams()
    dt = 1.0 / p.simulation.rate_hz
    lever = p.contact.lever
    for region in body_regions().values():
        for zeta in (0.0, 0.4):
            c_h = region.damping(zeta)
            # the link on the gearbox spring and the body spring, body side held
            k_rot = region.k * lever**2 + p.gearbox.k_s
            c_rot = c_h * lever**2 + p.gearbox.c_s
            assert _spectral_radius(k_rot, c_rot, p.link.j_l, dt) <= 1.0 + 1e-12, region.name
            # the free body part on its spring against the held link
            assert _spectral_radius(region.k, c_h, region.m_h, dt) <= 1.0 + 1e-12, region.name
    # and a run into the stiffest device (skull, 150 N/mm) stays bounded and ends at rest
    stiff = replace(p, {"contact": {"kind": "device", "region": "skull_forehead",
                                    "surface_deg": 0.5, "start_s": 0.0}})
    plant = Plant(stiff)
    x = plant.initial_state()
    for _ in range(1000):
        plant.advance(x, PlantInput(iq_ref=0.5, torque_on=True))
        assert abs(x.w_l) < 10.0 and x.force_peak < 5000.0
    assert x.force_peak > 0.0


def test_the_plant_adds_no_energy_bouncing_in_the_stiffest_contact() -> None:
    """The plant's own integrator, not a matrix built here: an undamped, frictionless joint
    bouncing on the stiffest device (skull, 150 N/mm) keeps its energy to within 1 % over
    2 s (semi-implicit Euler; explicit Euler grows it by ten orders of magnitude)."""
    p = replace(PlantParams(), {
        "contact": {"kind": "device", "region": "skull_forehead", "surface_deg": 0.5,
                    "zeta": 0.0, "start_s": 0.0},
        "gearbox": {"c_s": 0.0, "backlash": 0.0,
                    "friction": {"coulomb": 1e-9, "stiction": 2e-9, "viscous": 0.0}},
        "link": {"gravity": 0.0}})
    plant = Plant(p)
    x = plant.initial_state()
    ratio, lever = p.gearbox.ratio, p.contact.lever
    x.w_l, x.w_m = 0.5, 0.5 * ratio

    def energy() -> float:
        twist = x.th_m / ratio - x.th_l
        pen = max(0.0, lever * (x.th_l - math.radians(p.contact.surface_deg)))
        return 0.5 * (p.motor.j_m * x.w_m**2 + p.link.j_l * x.w_l**2 + p.gearbox.k_s * twist**2
                      + plant.k_h * pen**2)

    e0, touched = energy(), False
    for _ in range(2000):
        plant.advance(x, PlantInput(iq_ref=0.0, torque_on=False))
        touched |= x.contact
        assert abs(energy() - e0) <= 0.01 * e0
    assert touched


def test_plant_file_rejects_unknown_keys_and_impossible_values(tmp_path) -> None:
    bad = tmp_path / "p.toml"
    bad.write_text("[motor]\nkt = 0.07\ntorque_konstant = 1\n")
    with pytest.raises(ConfigError, match=r"unknown parameter 'motor\.torque_konstant'"):
        load_plant(bad)
    bad.write_text("[gearbox]\nk_s = -5.0\n")
    with pytest.raises(ConfigError, match=r"k_s must be in \(0, 1e9\]"):
        load_plant(bad)
    bad.write_text("[contact]\nregion = 'elbow'\n")
    with pytest.raises(ConfigError, match="unknown body region"):
        load_plant(bad)
    bad.write_text("[motor\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_plant(bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_plant(tmp_path / "missing.toml")


def test_controller_nominal_model_defaults_match_the_default_plant(cfg) -> None:
    p = PlantParams()
    m = cfg.model
    assert m.ratio == pytest.approx(p.gearbox.ratio, rel=1e-12)
    assert (m.kt, m.j_m, m.k_s, m.j_l) == (p.motor.kt, p.motor.j_m, p.gearbox.k_s, p.link.j_l)
    assert m.backlash == p.gearbox.backlash
    assert (m.link_mass, m.link_com, m.gravity) == (p.link.mass, p.link.com, p.link.gravity)
    f = cfg.friction
    pf = p.gearbox.friction
    assert (f.coulomb, f.viscous, f.stiction, f.stribeck_speed) == (
        pf.coulomb, pf.viscous, pf.stiction, pf.stribeck_speed)


def test_mismatch_draw_changes_every_listed_parameter_both_ways() -> None:
    """16 seeded plants: every parameter of the issue's list is changed, each within its
    range and on both sides of nominal (Latin hypercube strata)."""
    from hil import mismatch

    listed = {"j_m", "j_l", "coulomb", "viscous", "stiction", "kt", "k_s", "gravity",
              "backlash"}
    assert set(mismatch.PARAMS) == listed
    nominal = PlantParams()
    fs = mismatch.factors(16, seed=3)
    assert fs == mismatch.factors(16, seed=3) and fs != mismatch.factors(16, seed=4)
    plants = [replace(nominal, o) for o in mismatch.draws(16, seed=3)]
    for name, path in mismatch.PARAMS.items():
        lo, hi = (0.5, 2.0) if name == "backlash" else (0.9, 1.1)
        vals = [f[name] for f in fs]
        assert all(lo <= v <= hi for v in vals), name
        assert sum(v < 1.0 for v in vals) == sum(v > 1.0 for v in vals) == 8, name

        def get(p: PlantParams, path: tuple[str, ...] = path) -> float:
            for key in path:
                p = getattr(p, key)
            return float(p)

        assert all(get(p) != get(nominal) for p in plants), name
        assert [get(p) / get(nominal) for p in plants] == pytest.approx(vals), name


@pytest.mark.parametrize(("body", "message"), [
    ("[simulation]\nrate_hz = 1e12\n", "at most 1000 internal steps per loop tick"),
    ("[gearbox]\nk_s = 1e9\n", r"twist mode .* too fast for simulation.rate_hz 10000: raise "
     r"rate_hz to at least 111000"),
    ("[motor]\nj_m = 1e-15\n", "motor.j_m must be in"),
    ("[gearbox]\nc_s = 1e5\n", "gearbox.c_s damps the twist faster"),
    ("[gearbox]\nbacklash = 10.0\n", "gearbox.backlash must be in 0..0.1 rad"),
    ("[gearbox]\nfixed_ratio = 1e300\n", "'gearbox.fixed_ratio' is out of range"),
    ("[gearbox]\nfixed_ratio = 20000.0\n", "fixed_ratio must be in 1..10000"),
    ("[drive]\nbus_voltage = -24.0\n", "bus_voltage must be in"),
    ("[gearbox.friction]\ncoulomb = 2.0\n", "coulomb 2 N m is not below the motor's 0.7 N m"),
    ("[motor]\ncurrent_noise_rms = 1e9\n", "current_noise_rms must be in 0..motor.current"),
    ("[motor]\ncurrent_lsb = 5.0\n", "current_lsb must be in 0..0.1 x"),
    ("[motor]\ncogging_table = [1.0, -1.0, 1.0]\n", "cogging_table entries must be below"),
    ("[motor]\ncurrent_bandwidth_hz = 1e9\n", "current_bandwidth_hz must be in"),
    ("[push]\ntorque = 1e9\n", "push.torque must be within"),
    ("[subject]\nfrequency_hz = 1e9\n", "subject.frequency_hz must be in"),
    ("[[faults]]\nkind = \"drop\"\n", "'faults.start_s' is required"),
    ("[[faults]]\nkind = \"drop\"\nstart_s = 1e9\n", "at most 1e\\+06 s"),
    ("[[faults]]\nkind = \"flood\"\nstart_s = 1.0\nvalue = 1e9\n", "value must be in 0..100"),
    ("[[faults]]\nkind = \"delay\"\nstart_s = 1.0\nvalue = -5.0\n", "value must be in 0..1000"),
])
def test_a_plant_the_integrator_cannot_follow_or_no_joint_has_is_refused(
        tmp_path, body, message) -> None:
    """Values that made the simulation diverge (a math domain error after seconds), hang
    (10^9 steps a tick, a flood of 10^9 frames), overflow, or run 'clean' with a 10 rad play
    or a link that never moves are refused when loaded."""
    bad = tmp_path / "p.toml"
    bad.write_text(body)
    with pytest.raises(JointsenseError, match=message):  # a fault's own check: a UsageError
        load_plant(bad)


def test_a_stiff_gearbox_runs_once_the_rate_follows_it(tmp_path) -> None:
    good = tmp_path / "p.toml"
    good.write_text("[gearbox]\nk_s = 1e9\n[simulation]\nrate_hz = 111000.0\n")
    assert load_plant(good).simulation.substeps == 111
