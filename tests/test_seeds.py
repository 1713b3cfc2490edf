"""The seed papers' joints and controllers (seeds 001 to 003), and ``jointsense analyze``."""

from __future__ import annotations

import dataclasses
import json
import math

import control
import numpy as np
import pytest

from drive.cli import main
from drive.tools.analyze import analyze, open_loop
from firmware_py.config import ControllerConfig
from firmware_py.controllers import two_mass
from firmware_py.controllers.filtered_pid import pole_placement
from firmware_py.errors import ConfigError
from firmware_py.step import Command, Controller, Feedback, Setpoint
from firmware_py.tomlconf import load_toml, replace
from hil.params import load_plant
from hil.plant import Plant, PlantInput, Sensors
from hil.presets import PRESETS

ANALYZE_KEYS = ("k0_free", "f0_free_hz", "f0_fixed_hz", "decoupling_band_hz", "bandwidth_hz",
                "gain_margin_db", "phase_margin_deg", "dob_robustness_hinf", "section_2_6",
                "eq_2_9_bandwidth_hz", "resonance_hz")


def _with(cfg: ControllerConfig, **controller: object) -> ControllerConfig:
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **controller))


# --- seed 001 ---------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "k0", "f_free", "f_fixed"),
                         [("artisan", 0.88, 699.0, 650.0), ("puma", 0.29, 41.0, 22.0)])
def test_seed001_table3_from_table2(name, k0, f_free, f_fixed) -> None:
    """Table 3 (the published open-loop gain and frequencies) from table 2's parameters, both
    from the plant preset and from its controller model. The prototype's printed k0 = 0.88 and
    f0 = 699 Hz are 1.6 % and 1.8 % from what eq. 6 to 9 give (0.894, 686 Hz)."""
    pr = PRESETS[name]
    for ol in (open_loop(pr.plant_params()), two_mass(pr.controller_config())):
        assert ol["k0_free"] == pytest.approx(k0, rel=0.02)
        assert ol["k0_fixed"] == 1.0
        assert ol["f0_free_hz"] == pytest.approx(f_free, rel=0.02)
        assert ol["f0_fixed_hz"] == pytest.approx(f_fixed, rel=0.01)


def test_seed001_section_2_6_rules_refuse_with_the_numbers() -> None:
    cfg = PRESETS["artisan"].controller_config()
    Controller(cfg)  # K_I = 2 pi 30 Hz passes
    with pytest.raises(ConfigError, match=r"section 2\.6.*sampling_hz >= 5 f_c"):
        Controller(_with(cfg, ki=2 * math.pi * 250.0))
    with pytest.raises(ConfigError, match=r"first_resonance_hz >= 3 f_c.*value 60"):
        Controller(_with(cfg, first_resonance_hz=60.0))
    with pytest.raises(ConfigError, match=r"dead_time_s < 1/\(3 f_c\)"):
        Controller(_with(cfg, sensor_delay_s=0.02))
    with pytest.raises(ConfigError, match="first_resonance_hz must be > 0"):
        _with(cfg, first_resonance_hz=0.0)


def test_seed001_paper_gain_is_refused_at_1_khz_with_one_tick_of_delay() -> None:
    """PUMA's K_p = 19 (sampled at 500 Hz in the paper, a second-order controller) gives an
    unstable eq. 11 loop here with the link free: the configuration refuses it."""
    cfg = PRESETS["puma"].controller_config()
    Controller(cfg)
    with pytest.raises(ConfigError, match=r"link free is unstable.*pole radius"):
        Controller(_with(cfg, kp=19.0, kv=0.045, derivative_filter_hz=100.0))


# --- seed 003 ---------------------------------------------------------------------------


@pytest.mark.parametrize(("xi", "f", "f_t"), [(0.15, 29.7, 16.0), (0.11, 25.2, 14.0)])
def test_seed003_pole_placement_gives_the_target_closed_loop(xi, f, f_t) -> None:
    """Eq. 14's gains for both joints: the closed loop C P / (1 + C P) has exactly the target
    poles (xi_t = sqrt(2)/2, w_t) besides the cancelled plant poles, and unit DC gain."""
    w, w_t, xi_t = 2 * math.pi * f, 2 * math.pi * f_t, math.sqrt(2) / 2
    g = pole_placement(xi, w, xi_t, w_t)
    assert g["kbar_d"] == pytest.approx(g["k_d"] + g["k_p"] * g["tau_d"])
    assert g["kbar_p"] == pytest.approx(g["k_p"] + g["k_i"] * g["tau_d"])
    c = (control.tf([g["k_p"]], [1]) + control.tf([g["k_i"]], [1, 0])
         + control.tf([g["k_d"], 0], [g["tau_d"], 1]))
    p = control.tf([w * w], [1, 2 * xi * w, w * w])
    t = control.feedback(c * p, 1)
    poles = np.sort_complex(control.poles(t))
    target = np.sort_complex(np.roots([1, 2 * xi_t * w_t, w_t * w_t]))
    plant = np.sort_complex(np.roots([1, 2 * xi * w, w * w]))
    assert np.allclose(np.sort_complex(np.r_[target, plant]), poles, rtol=1e-6)
    assert control.dcgain(t) == pytest.approx(1.0)


def test_rdht_bandwidth_is_the_target_within_the_loop_delay() -> None:
    res = analyze(PRESETS["rdht"].plant_params(), PRESETS["rdht"].controller_config())
    assert res["bandwidth_hz"] == pytest.approx(14.0, rel=0.15)  # w_t2 = 14 Hz, xi_t 0.707
    assert res["phase_margin_deg"] > 45.0
    lo, hi = res["decoupling_band_hz"]
    assert lo == 0.0 and 2.0 < hi < 8.0  # the paper: about 0 to 6 Hz


# --- seed 002 ---------------------------------------------------------------------------


def _zero_torque_rms(j_s: float, seed: int, controlled: bool = True) -> float:
    """True spring torque RMS with the subject moving +-30 deg at 0.5 Hz, after 1 s."""
    pr = PRESETS["rsea"]
    pp = replace(pr.plant_params(), {"subject": {"j_s": j_s}, "simulation": {"seed": seed}})
    plant, ctl = Plant(pp), Controller(pr.controller_config())
    x, s, u = plant.initial_state(), Sensors(), PlantInput(torque_on=True)
    cx, cmd, fb = ctl.initial_state(), Command(), Feedback()
    sp = Setpoint(enable=controlled, run=controlled)
    applied, taus = 0.0, []
    for k in range(3500):
        plant.sense(x, s)
        fb.motor_angle, fb.motor_speed, fb.iq = s.motor_angle, s.motor_speed, s.iq
        fb.load_angle = s.load_angle
        ctl.step(cx, fb, sp, cmd)
        assert cmd.fault == 0
        u.iq_ref = applied
        plant.advance(x, u)
        applied = cmd.iq_ref
        if k >= 1000:
            taus.append(x.tau_s)
    return float(np.sqrt(np.mean(np.square(taus))))


def test_seed002_zero_torque_mode_keeps_the_spring_torque_small() -> None:
    """Zero-torque mode with the subject moving: RMS <= 0.01 N m (the paper: 0.0096 N m) over
    subject inertias 2e-5 (critical) and 3.3e-3 kg m^2 and two noise seeds, worst case; with
    the drive off the same motion gives many times that (the geared motor resists)."""
    worst = max(_zero_torque_rms(j, seed) for j in (2.0e-5, 3.3e-3) for seed in (1, 2))
    assert worst <= 0.01
    assert _zero_torque_rms(3.3e-3, 1, controlled=False) > 5 * worst


def test_seed002_dob_robustness_and_its_refusal() -> None:
    cfg = PRESETS["rsea"].controller_config()
    assert 0.5 < Controller(cfg).torque_loop.hinf < 1.0
    # the low-speed beta_M as the nominal: Delta^-1 crosses Q (seed 002 fig. 9a)
    with pytest.raises(ConfigError, match=r"\|\|Delta Q\|\|_inf = .* >= 1"):
        Controller(_with(cfg, dob_beta=5.4e-6))


# --- analyze, presets, bad input --------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_prints_as_toml_that_loads_back(name, tmp_path, capsys) -> None:
    assert main(["hil", "--preset", name, "--print-plant"]) == 0
    path = tmp_path / "plant.toml"
    path.write_text(capsys.readouterr().out)
    assert load_plant(path) == PRESETS[name].plant_params()
    assert load_toml(path)["gearbox"]["fixed_ratio"] > 0


@pytest.mark.parametrize("name", [*sorted(PRESETS), None])
def test_analyze_json_has_every_figure(name, tmp_path, capsys) -> None:
    args = ["analyze", "--json", "--out", str(tmp_path)] + (["--preset", name] if name else [])
    assert main(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(ANALYZE_KEYS) <= set(res)
    assert res["bandwidth_hz"] > 0 and res["gain_margin_db"] > 0 and res["phase_margin_deg"] > 0
    assert res["stable"] is True
    assert (res["dob_robustness_hinf"] is None) == (res["controller"] != "dob_torque")
    assert (tmp_path / "bode.png").stat().st_size > 0 and (tmp_path / "step.png").exists()


@pytest.mark.parametrize(("name", "extra"), [("puma", []), ("rdht", []),
                                             ("rsea", ["--amplitude", "0.01", "--f1", "100"])])
def test_chirp_agrees_with_analyze_on_bandwidth(name, extra, tmp_path, capsys) -> None:
    assert main(["characterise", "chirp", "--preset", name, "--json", "--no-plot",
                 "--out", str(tmp_path), *extra]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["results"]["saturated_pct"] < 0.5
    assert abs(out["error_pct"]["bandwidth_hz"]) < 10.0


def test_artisan_chirp_bandwidth_is_past_the_grid_and_its_resonance_agrees(tmp_path,
                                                                          capsys) -> None:
    """ARTISAN's loop (seed 001) is faster than a 1 kHz loop resolves: both the sweep and
    analyze give only lower bounds for its bandwidth, so the closed-loop peak is compared."""
    assert main(["characterise", "chirp", "--preset", "artisan", "--json", "--no-plot",
                 "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["results"]["bandwidth_limited"] and out["results"]["saturated_pct"] < 0.5
    assert "bandwidth_hz" not in out["error_pct"]
    assert abs(out["error_pct"]["resonance_hz"]) < 10.0


def _one_line_exit_2(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_controller_without_its_sensor_refuses(tmp_path, capsys) -> None:
    cfg = tmp_path / "pd.toml"
    cfg.write_text('[controller]\nkind = "joint_torque_pd"\nkp = 1.0\nfirst_resonance_hz = 50.0\n')
    err = _one_line_exit_2(["demo", "--config", str(cfg), "--out", str(tmp_path)], capsys)
    assert "needs a torque sensor" in err
    spring = tmp_path / "spring.toml"
    spring.write_text('[controller]\nkind = "dob_torque"\ntorque_source = "spring"\n'
                      '[loop]\nuse_load_encoder = false\n')
    err = _one_line_exit_2(["analyze", "--config", str(spring)], capsys)
    assert "needs the load encoder" in err
    err = _one_line_exit_2(["characterise", "chirp", "--out", str(tmp_path)], capsys)
    assert "identifies a torque loop" in err


def test_bad_controller_values_refuse(tmp_path, capsys) -> None:
    for body, what in (('kind = "joint_torque_i"\nki = -1.0', "ki"),
                       ('kind = "dob_torque"\nq_cutoff_hz = nan', "finite"),
                       ('kind = "dob_torque"\ndob_beta_range = [1e-6]', "dob_beta_range"),
                       ('kind = "bogus"', "controller.kind")):
        cfg = tmp_path / "c.toml"
        cfg.write_text(f"[controller]\n{body}\n")
        assert what in _one_line_exit_2(["analyze", "--config", str(cfg)], capsys)
    err = _one_line_exit_2(["characterise", "chirp", "--preset", "puma", "--f1", "600",
                            "--out", str(tmp_path)], capsys)
    assert "--f1" in err


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_runs_the_demo_in_process(name, tmp_path) -> None:
    assert main(["demo", "--preset", name, "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["ticks"] == 5000 and report["missed_ticks"] == 0
    if name != "rsea":  # rsea runs in zero-torque mode: the subject, not the set point, leads
        assert abs(report["final_position_error_deg"]) < 2.0


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_across_processes_is_the_in_process_run(name, tmp_path, request) -> None:
    """Each preset's frames (artisan's and rdht's SensorTorque, rsea's two encoders) cross the
    bus: the same run as in-process, bit for bit."""
    from test_crossprocess import _demo

    report = _demo(request, tmp_path / "xp", "--preset", name)
    assert "separate process" in report["clock"] and report["ticks"] == 5000
    assert main(["demo", "--preset", name, "--out", str(tmp_path / "ip")]) == 0
    assert (tmp_path / "xp" / "signals.csv").read_bytes() == (
        tmp_path / "ip" / "signals.csv").read_bytes()


@pytest.mark.parametrize("draw", [0, 1])
def test_chirp_agrees_with_analyze_on_random_plants(draw, tmp_path, capsys) -> None:
    """puma's controller on seeded draws of the plant (k_s, J_m, J_l, c_s each within -20 %
    to +25 %, another noise seed): the prediction for the drawn plant holds within 10 %."""
    from firmware_py.tomlconf import as_dict, dumps

    rng = np.random.default_rng(draw)
    pr = PRESETS["puma"]
    base = pr.plant_params()
    k = rng.uniform(0.8, 1.25, 4)
    plant = replace(base, {"gearbox": {"k_s": base.gearbox.k_s * k[0],
                                       "c_s": base.gearbox.c_s * k[3]},
                           "motor": {"j_m": base.motor.j_m * k[1]},
                           "link": {"j_l": base.link.j_l * k[2]},
                           "simulation": {"seed": 10 + draw}})
    (tmp_path / "plant.toml").write_text(dumps(as_dict(plant)))
    (tmp_path / "cfg.toml").write_text(dumps(as_dict(pr.controller_config())))
    assert main(["characterise", "chirp", "--plant", str(tmp_path / "plant.toml"), "--config",
                 str(tmp_path / "cfg.toml"), "--json", "--no-plot", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["results"]["saturated_pct"] < 0.5
    assert abs(out["error_pct"]["bandwidth_hz"]) < 10.0


def test_chirp_json_reports_a_missing_resonance_as_null(tmp_path, capsys) -> None:
    """A linear rdht unit (no friction, no cogging) has no closed-loop peak: the resonance is
    null in the JSON, never a traceback."""
    from firmware_py.tomlconf import as_dict, dumps

    plant = as_dict(PRESETS["rdht"].plant_params())
    for k in ("coulomb", "stiction", "quadratic", "spring_rate"):
        plant["gearbox"]["friction"][k] = 0.0
    plant["motor"]["cogging_table"] = []
    cfg = as_dict(PRESETS["rdht"].controller_config())
    cfg["friction"]["enabled"] = False
    (tmp_path / "plant.toml").write_text(dumps(plant))
    (tmp_path / "cfg.toml").write_text(dumps(cfg))
    assert main(["characterise", "chirp", "--plant", str(tmp_path / "plant.toml"), "--config",
                 str(tmp_path / "cfg.toml"), "--amplitude", "1", "--json", "--no-plot",
                 "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["results"]["resonance_hz"] is None
    assert abs(out["error_pct"]["bandwidth_hz"]) < 10.0


# --- seed 003 cogging table ---------------------------------------------------------------


def test_cogging_feedforward_is_the_plants_cogging_at_any_angle() -> None:
    """The step's table (seed 003 T_c) and the HIL's cogging are two implementations of the
    same table over one of 48 periods per revolution."""
    from firmware_py.config import Cogging
    from firmware_py.friction import CoggingFeedforward

    params = PRESETS["rdht"].plant_params()
    plant = Plant(params)
    ff = CoggingFeedforward(Cogging(periods=params.motor.cogging_periods,
                                    table=params.motor.cogging_table))
    rng = np.random.default_rng(3)
    for th in rng.uniform(-20.0, 20.0, 2000):
        assert ff.torque(float(th), 0.0) == pytest.approx(plant.cogging(float(th)), abs=1e-12)
    fast = 2 * math.pi * 60.0 / params.motor.cogging_periods  # a 60 Hz ripple aliases at 1 kHz
    assert ff.torque(0.05, fast) == 0.0 and ff.torque(0.05, -fast) == 0.0


def test_cogging_file_loads_resampled_and_refuses_a_bad_one(tmp_path) -> None:
    from firmware_py.config import load_config

    periods, n = 48, 32
    span = 2 * math.pi / periods
    centres = (np.arange(n) + 0.5) * span / n
    rows = "\n".join(f"{a:.17g},{0.1 * math.sin(2 * math.pi * a / span):.17g}" for a in centres)
    (tmp_path / "cogging_table.csv").write_text("motor_angle_rad,torque_nm_at_motor\n" + rows)
    (tmp_path / "c.toml").write_text('[cogging]\nperiods = 48\nfile = "cogging_table.csv"\n')
    tab = load_config(tmp_path / "c.toml").cogging.table
    want = 0.1 * np.sin(2 * math.pi * np.arange(n) / n)
    assert np.max(np.abs(np.array(tab) - want)) < 0.1 * (1 - math.cos(math.pi / n)) + 1e-12
    (tmp_path / "c.toml").write_text('[cogging]\nperiods = 96\nfile = "cogging_table.csv"\n')
    with pytest.raises(ConfigError, match="one of 96 periods"):
        load_config(tmp_path / "c.toml")  # the table spans more than one period of 96


def test_characterised_cogging_table_lowers_the_rdht_tracking_error(tmp_path, capsys) -> None:
    """seed 003's loop with the cogging table that ``characterise cogging`` measures on a joint
    with strong cogging (8x the preset's): the free move's position error drops by a third."""
    from firmware_py.tomlconf import as_dict, dumps

    plant = as_dict(PRESETS["rdht"].plant_params())
    plant["motor"]["cogging_table"] = [8 * v for v in plant["motor"]["cogging_table"]]
    cfg = as_dict(PRESETS["rdht"].controller_config())
    (tmp_path / "plant.toml").write_text(dumps(plant))
    (tmp_path / "cfg.toml").write_text(dumps(cfg))
    assert main(["characterise", "cogging", "--plant", str(tmp_path / "plant.toml"),
                 "--config", str(tmp_path / "cfg.toml"), "--periods", "48", "--revs", "0.2",
                 "--speed", "0.1", "--no-plot", "--json", "--out", str(tmp_path)]) == 0
    res = json.loads(capsys.readouterr().out)["results"]
    assert res["cogging_periods"] == 48
    cfg["cogging"] = {"periods": 48, "file": "cogging_table.csv"}
    (tmp_path / "cfg_cog.toml").write_text(dumps(cfg))
    rms = {}
    for name in ("cfg", "cfg_cog"):
        out = tmp_path / name
        assert main(["demo", "--plant", str(tmp_path / "plant.toml"), "--config",
                     str(tmp_path / f"{name}.toml"), "--out", str(out)]) == 0
        d = np.genfromtxt(out / "signals.csv", delimiter=",", names=True)
        m = (d["t"] > 0.3) & (d["t"] < 1.9)  # the move and the hold, before the hand
        rms[name] = float(np.sqrt(np.mean(d["cmd_position_error"][m] ** 2)))
    assert rms["cfg_cog"] < 0.8 * rms["cfg"], rms
