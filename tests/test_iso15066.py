"""ISO/TS 15066 limits (seed 000 eq. 3.1 to 3.5) against hand calculations, and the CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest

import drive.cli
import drive.cli.safety
from firmware_py.config import ControllerConfig, Safety
from firmware_py.errors import ConfigError, JointsenseError
from firmware_py.iso15066 import (
    LinkGeometry,
    body_region,
    damped_peak_factor,
    effective_mass,
    evaluate_force_record,
    link_speed_limit,
    reduced_mass,
    region_limits,
)

# Geometries chosen so the hand calculations come out round.
# ISO mass binds: M/2 + m_L = 4/2 + 1 = 3 kg > J/r^2 = 0.25/0.25 = 1 kg.
ISO_BINDS = LinkGeometry(moving_mass=4.0, payload=1.0, contact_radius=0.5,
                         contact_area_cm2=1.0, reflected_inertia=0.25)
# Reflected mass binds: J/r^2 = 10/0.25 = 40 kg > M/2 = 0.5 kg.
REFLECTED_40 = LinkGeometry(moving_mass=1.0, payload=0.0, contact_radius=0.5,
                            contact_area_cm2=1.0, reflected_inertia=10.0)
# J/r^2 = 0.3/0.25 = 1.2 kg > M/2 = 0.1 kg.
REFLECTED_1_2 = LinkGeometry(moving_mass=0.2, payload=0.0, contact_radius=0.5,
                             contact_area_cm2=1.0, reflected_inertia=0.3)


def test_hand_fingers_iso_mass() -> None:
    # hand: K = 75000 N/m, m_H = 0.6 kg, m_R = 3 kg -> mu = 1/(1/0.6 + 1/3) = 1/2 = 0.5 kg
    # sqrt(mu K) = sqrt(37500) = 193.6492; v_F = 280/193.6492, v_p = 380*1/193.6492
    lim = region_limits("hand_fingers", ISO_BINDS)
    assert lim.m_r_used == "iso_eq_3_3"
    assert lim.m_r_iso == pytest.approx(3.0)
    assert lim.m_r_reflected == pytest.approx(1.0)
    assert lim.mu == pytest.approx(0.5)
    assert lim.v_force == pytest.approx(1.445920, rel=1e-5)
    assert lim.v_pressure == pytest.approx(1.962320, rel=1e-5)
    assert lim.v_rel_max == pytest.approx(1.445920, rel=1e-5)
    assert lim.binding == "force"
    # E = 1/2 * 0.5 * 1.44592^2 = 0.52267 = 280^2 / (2 * 75000)
    assert lim.energy == pytest.approx(0.522667, rel=1e-5)


def test_chest_reflected_mass_pressure_then_force() -> None:
    # chest: K = 25000, m_H = 40, m_R = 40 -> mu = 20; sqrt(20*25000) = 707.1068
    # v_F = 280/707.1068 = 0.395980; v_p = 240*1/707.1068 = 0.339411 -> pressure binds at 1 cm^2
    lim = region_limits("chest", REFLECTED_40)
    assert lim.m_r_used == "reflected"
    assert lim.m_r_reflected == pytest.approx(40.0)
    assert lim.mu == pytest.approx(20.0)
    assert lim.v_force == pytest.approx(0.395980, rel=1e-5)
    assert lim.v_pressure == pytest.approx(0.339411, rel=1e-5)
    assert lim.binding == "pressure"
    assert lim.v_rel_max == pytest.approx(0.339411, rel=1e-5)
    # E = 1/2 * 20 * 0.339411^2 = 1.152 = 240^2 / (2 * 25000); F_T^2/(2K) = 78400/50000 = 1.568
    assert lim.energy == pytest.approx(1.152, rel=1e-5)
    assert lim.energy_force == pytest.approx(1.568, rel=1e-9)
    # 2 cm^2: v_p = 480/707.1068 = 0.678823 > v_F -> force binds
    wide = region_limits("chest", dataclasses.replace(REFLECTED_40, contact_area_cm2=2.0))
    assert wide.binding == "force"
    assert wide.v_rel_max == pytest.approx(0.395980, rel=1e-5)


def test_neck() -> None:
    # neck: K = 50000, m_H = 1.2, m_R = 1.2 -> mu = 0.6; sqrt(30000) = 173.2051
    # v_F = 300/173.2051 = sqrt(3) = 1.732051; v_p = 280/173.2051 = 1.616581
    lim = region_limits("neck", REFLECTED_1_2)
    assert lim.mu == pytest.approx(0.6)
    assert lim.v_force == pytest.approx(math.sqrt(3.0), rel=1e-9)
    assert lim.v_pressure == pytest.approx(1.616581, rel=1e-5)
    assert lim.binding == "pressure"
    assert lim.energy == pytest.approx(0.784, rel=1e-5)  # 280^2 / 100000
    assert lim.energy_force == pytest.approx(0.9, rel=1e-9)  # 300^2 / 100000


def test_the_body_model_energy_example() -> None:
    # back/shoulders 420 N, 35 N/mm: E = 420^2 / (2 * 35000) = 2.52 J ("2.5 J")
    for geom in (ISO_BINDS, REFLECTED_40):
        lim = region_limits("back_shoulders", geom)
        assert lim.energy_force == pytest.approx(2.52, rel=1e-9)
        assert lim.energy_force == pytest.approx(2.5, abs=0.05)
        # 1/2 mu v_F^2 equals F^2/(2K) whatever mu is (eq. 3.4 with eq. 3.1)
        assert 0.5 * lim.mu * lim.v_force**2 == pytest.approx(2.52, rel=1e-9)


@pytest.mark.parametrize("name", ["skull_forehead", "face"])
def test_no_transient_contact(name: str) -> None:
    lim = region_limits(name, REFLECTED_40)
    assert not lim.transient_permitted
    assert lim.v_rel_max == 0.0
    assert lim.v_force is None and lim.v_pressure is None and lim.binding is None
    assert "no transient contact" in lim.reason
    json.dumps(lim.as_dict())  # no NaN leaks into JSON


def test_binding_mass_is_the_larger() -> None:
    assert effective_mass(ISO_BINDS).used == "iso_eq_3_3"
    assert effective_mass(ISO_BINDS).value == pytest.approx(3.0)
    assert effective_mass(REFLECTED_40).used == "reflected"
    assert effective_mass(REFLECTED_40).value == pytest.approx(40.0)
    # the larger m_R gives the lower speed: with m_R = 1 kg instead of 3 kg,
    # mu = 1/(1/0.6 + 1) = 0.375, v_F = 280/sqrt(0.375*75000) = 1.669597 > 1.445920
    v_small_mass = 280.0 / math.sqrt(reduced_mass(0.6, 1.0) * 75000.0)
    assert v_small_mass == pytest.approx(1.669597, rel=1e-5)
    assert region_limits("hand_fingers", ISO_BINDS).v_rel_max < v_small_mass


def test_default_config_geometry_and_speed_limit() -> None:
    cfg = ControllerConfig()
    geom = LinkGeometry.from_config(cfg)
    # J = (2444/11)^2 * 2.09e-4 + 0.0833 = 10.400535; J/r^2 = 41.60214 kg; M/2 = 0.5 kg
    assert geom.reflected_inertia == pytest.approx(10.400535, rel=1e-6)
    assert effective_mass(geom).used == "reflected"
    # hand: mu = 1/(1/0.6 + 1/41.60214) = 0.591470; v = 280/sqrt(0.591470*75000) = 1.329417
    # link speed = 1.329417 / 0.5 = 2.658834 rad/s
    assert link_speed_limit(cfg) == pytest.approx(2.658834, rel=1e-5)
    # hand + chest: chest eq. 3.1 v = 240/sqrt(mu*25000), mu = 1/(1/40 + 1/41.60214)
    # = 20.392671, = 240/714.0146 = 0.336128 m/s; but the human damper C = 2*0.4*sqrt(25000*40)
    # = 800 N s/m has zeta_eff = 800/(2*714.0146) = 0.56 >= 0.5, so the peak is the jump C v:
    # v = 240/800 = 0.3 m/s -> 0.6 rad/s
    both = dataclasses.replace(cfg, safety=Safety(regions=("hand_fingers", "chest")))
    assert region_limits("chest", geom).v_rel_max == pytest.approx(0.336128, rel=1e-5)
    assert link_speed_limit(both) == pytest.approx(0.6, rel=1e-5)
    # payload 2 kg adds 2 * 0.5^2 = 0.5 kg m^2
    loaded = dataclasses.replace(cfg, safety=Safety(payload=2.0))
    assert LinkGeometry.from_config(loaded).reflected_inertia == pytest.approx(10.900535, rel=1e-6)


def _simulated_peak_factor(zeta: float) -> float:
    """Peak of K x + C x' over v sqrt(m K) for a unit mass hitting a spring and damper."""
    m, k, v = 1.0, 1.0e4, 1.0
    c = 2.0 * zeta * math.sqrt(k * m)
    dt = 1e-6
    x, xd, peak = 0.0, v, c * v
    f = peak
    while f >= 0.0:  # until the contact force would pull: the bodies separate
        peak = max(peak, f)
        xd -= dt * f / m
        x += dt * xd
        f = k * x + c * xd
    return peak / (v * math.sqrt(m * k))


@pytest.mark.parametrize("zeta", [0.0, 0.2, 0.4, 0.5, 0.7, 1.2])
def test_damped_peak_factor_matches_a_simulated_impact(zeta: float) -> None:
    assert damped_peak_factor(zeta) == pytest.approx(_simulated_peak_factor(zeta), rel=2e-3)


def test_damped_peak_factor_by_hand() -> None:
    assert damped_peak_factor(0.0) == 1.0
    # zeta 0.4: exp(-0.4 (pi/2 - 3 asin 0.4) / sqrt(0.84)) = exp(-0.4*0.336245/0.916515)
    assert damped_peak_factor(0.4) == pytest.approx(math.exp(-0.146750), rel=1e-5)
    assert damped_peak_factor(0.8) == pytest.approx(1.6)  # the jump C v at contact


def test_speed_limit_refuses_face() -> None:
    cfg = dataclasses.replace(ControllerConfig(), safety=Safety(regions=("hand_fingers", "face")))
    with pytest.raises(ConfigError, match="region face permits no transient contact"):
        link_speed_limit(cfg)


# --- pass rule ---------------------------------------------------------------------------------

T = np.arange(0, 1501) * 1e-3  # 1.5 s at 1 kHz


def half_sine(peak: float, start: float = 0.0, width: float = 0.05) -> np.ndarray:
    x = (T - start) / width
    return np.where((x >= 0) & (x <= 1), peak * np.sin(np.pi * np.clip(x, 0, 1)), 0.0)


def test_half_sine_impact_passes() -> None:
    res = evaluate_force_record(T, half_sine(200.0), "hand_fingers", 1.0)
    assert res.passed
    assert res.contact_start_s == pytest.approx(0.001)
    assert res.peak_force == pytest.approx(200.0, rel=1e-6)
    assert res.peak_margin_pct == pytest.approx((280 - 200) / 280 * 100, rel=1e-5)  # 28.57 %
    assert res.quasi_static_force == 0.0
    assert res.quasi_static_margin_pct == pytest.approx(100.0)
    # E = 200^2 / 150000 = 0.266667 J against 280^2 / 150000 = 0.522667 J -> 48.98 %
    assert res.energy == pytest.approx(0.266667, rel=1e-5)
    assert res.energy_limit == pytest.approx(0.522667, rel=1e-5)
    assert res.energy_margin_pct == pytest.approx(48.9796, rel=1e-4)


def test_impact_peak_fails() -> None:
    res = evaluate_force_record(T, half_sine(300.0), "hand_fingers", 1.0)
    assert not res.passed
    assert not res.peak_ok and res.quasi_static_ok and res.peak_binding == "force"
    assert res.peak_margin_pct == pytest.approx(-7.142857, rel=1e-5)  # (280-300)/280


def test_clamp_after_half_second_fails() -> None:
    clamp = np.where(T >= 0.05, 150.0, 0.0)
    res = evaluate_force_record(T, np.maximum(half_sine(250.0), clamp), "hand_fingers", 1.0)
    assert res.peak_ok
    assert not res.quasi_static_ok and not res.passed
    assert res.quasi_static_force == pytest.approx(150.0)
    assert res.quasi_static_margin_pct == pytest.approx(-7.142857, rel=1e-5)  # (140-150)/140
    # a 130 N clamp passes
    res_ok = evaluate_force_record(T, np.maximum(half_sine(250.0), clamp * 130 / 150),
                                   "hand_fingers", 1.0)
    assert res_ok.passed


def test_pressure_fails_what_force_alone_passes() -> None:
    """back_shoulders over 1 cm^2: p_T A = 320 N binds below F_T = 420 N, and p_qs A = 160 N
    below F_qs = 210 N; 350 N passes the force limit and fails the verdict."""
    res = evaluate_force_record(T, half_sine(350.0), "back_shoulders", 1.0)
    assert body_region("back_shoulders").f_transient > 350.0
    assert not res.passed and not res.peak_ok and res.peak_binding == "pressure"
    assert res.peak_limit == pytest.approx(320.0)
    assert res.peak_margin_pct == pytest.approx((320 - 350) / 320 * 100)
    assert res.energy_margin_pct > 0  # the energy form agrees with the force limit: info only
    # over 2 cm^2 the pressure limit is 640 N and the force limit binds: the same record passes
    wide = evaluate_force_record(T, half_sine(350.0), "back_shoulders", 2.0)
    assert wide.passed and wide.peak_binding == "force"
    clamp = np.where(T >= 0.05, 180.0, 0.0)  # under F_qs 210 N, over p_qs A 160 N
    res = evaluate_force_record(T, clamp, "back_shoulders", 1.0)
    assert not res.quasi_static_ok and res.quasi_static_binding == "pressure"
    assert res.quasi_static_limit == pytest.approx(160.0)


def test_contact_start_moves_the_quasi_static_window() -> None:
    # impact at 0.2 s, then 150 N from 0.3 s to 0.6 s only
    f = np.maximum(half_sine(200.0, start=0.2), np.where((T >= 0.3) & (T < 0.6), 150.0, 0.0))
    assert evaluate_force_record(T, f, "hand_fingers", 1.0).passed  # window starts at ~0.7 s
    early = evaluate_force_record(T, f, "hand_fingers", 1.0, contact_start_s=0.0)
    assert not early.passed and early.quasi_static_force == pytest.approx(150.0)


def test_no_contact_and_empty_records_pass() -> None:
    for t, f in (([], []), (T, np.zeros_like(T))):
        res = evaluate_force_record(t, f, "hand_fingers", 1.0)
        assert res.passed
        assert res.peak_margin_pct == res.quasi_static_margin_pct == res.energy_margin_pct == 100.0
    assert evaluate_force_record([], [], "face", 1.0).passed


def test_face_contact_fails_and_bad_record_raises() -> None:
    res = evaluate_force_record(T, half_sine(20.0), "face", 1.0)
    assert not res.passed and not res.peak_ok
    assert any("no transient contact" in n for n in res.notes)
    json.dumps(res.as_dict())
    with pytest.raises(ConfigError):
        evaluate_force_record([0.0, 0.001], [1.0], "hand_fingers", 1.0)
    with pytest.raises(ConfigError, match="unknown body region"):
        evaluate_force_record(T, half_sine(20.0), "elbow", 1.0)


# --- CLI ---------------------------------------------------------------------------------------


def run_cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    drive.cli.safety.register(sub)
    args = p.parse_args(argv)
    return args.func(args)


def test_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_cli(["safety", "limits", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["effective_mass"]["used"] == "reflected"
    assert out["effective_mass"]["iso_eq_3_3"] == pytest.approx(0.5)
    assert out["effective_mass"]["reflected"] == pytest.approx(41.60214, rel=1e-6)
    assert out["inputs"]["contact_radius"] == pytest.approx(0.5)
    assert len(out["regions"]) == 12
    assert out["regions"]["hand_fingers"]["v_rel_max"] == pytest.approx(1.329417, rel=1e-5)
    assert out["regions"]["face"]["v_rel_max"] == 0.0


def test_cli_payload_and_region(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_cli(["safety", "limits", "--region", "chest", "--payload", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out["regions"]) == ["chest"]
    assert out["inputs"]["payload"] == 2.0
    # M/2 + m_L = 2.5 kg; J/r^2 = 10.900535/0.25 = 43.60214 kg
    assert out["effective_mass"]["iso_eq_3_3"] == pytest.approx(2.5)
    assert out["effective_mass"]["reflected"] == pytest.approx(43.60214, rel=1e-6)


def test_cli_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_cli(["safety", "limits"]) == 0
    text = capsys.readouterr().out
    hand = next(line for line in text.splitlines() if line.startswith("hand_fingers"))
    assert "1.329 (F)" in hand and "0.523" in hand
    face = next(line for line in text.splitlines() if line.startswith("face"))
    assert face.endswith("no transient contact (ISO)")
    assert "used: reflected" in text


def test_cli_bad_region(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(JointsenseError, match="hand_fingers"):
        run_cli(["safety", "limits", "--region", "elbow"])


def test_main_exit_code(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(drive.cli, "SUBCOMMANDS", ("safety",))
    assert drive.cli.main(["safety", "limits", "--region", "elbow"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "unknown body region 'elbow'" in err and "neck" in err
    assert drive.cli.main(["safety", "limits", "--payload", "-1"]) == 2
    assert drive.cli.main(["safety", "limits", "--config", "/nonexistent.toml"]) == 2


def test_add_action() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    drive.cli.safety.register(sub)
    extra = drive.cli.safety.add_action("probe", "a further action")
    extra.add_argument("--n", type=int)
    extra.set_defaults(func=lambda a: a.n)
    args = p.parse_args(["safety", "probe", "--n", "3"])
    assert args.func(args) == 3
