"""``jointsense commission`` and the robustness of ``characterise``: non-finite flags, law
outputs and saturated feedback, odd/even fits, plausibility, config tables, floors, and a
seeded small draw of unknown plants (one with strong cogging, one with gravity above
stiction)."""

from __future__ import annotations

import concurrent.futures
import json
import math
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drive.cli import main
from drive.protocol import NodeProtocol
from drive.tools import characterise as ch
from drive.tools.characterise import fits
from drive.tools.characterise.gravity import fit_gravity
from drive.tools.commission import bench, model_toml
from drive.tools.commission.floors import K_RMS, residual_floor
from firmware_py.config import ControllerConfig, Model, load_config
from firmware_py.errors import ConfigError
from firmware_py.observers import resolved_kind
from firmware_py.step import Controller
from firmware_py.tomlconf import from_mapping, replace
from hil.params import load_plant

SUBS = ("gravity", "stiction", "friction", "inertia", "backlash", "link", "cogging")
FLAGS = {  # each subcommand's own float flags (the common ones are tested for every one)
    "gravity": ["--sweep", "--speed"], "stiction": ["--rate", "--angle"],
    "friction": ["--cruise", "--accel", "--verify"], "inertia": ["--speed", "--step",
                                                                 "--duration"],
    "backlash": ["--torque", "--speed"], "link": ["--freq", "--accel", "--angle"],
    "cogging": ["--revs", "--speed"]}
CASES = [(s, f, v) for s in SUBS for f in ["--max-speed", "--max-current", "--start-timeout",
                                           *FLAGS[s]] for v in ("nan", "inf")]


@pytest.fixture
def no_rig(monkeypatch: pytest.MonkeyPatch) -> None:
    """Building a rig (and so commanding any current) fails the test."""
    def refuse(*a: object, **k: object) -> None:
        raise AssertionError("a rig was built: a current could have been commanded")
    monkeypatch.setattr(ch.Rig, "__init__", refuse)


@pytest.mark.parametrize("sub, flag, value", CASES)
def test_non_finite_flag_is_one_line_exit_2_and_never_current(
        sub: str, flag: str, value: str, tmp_path: Path, no_rig: None,
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["characterise", sub, flag, value, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "finite" in err and "\n" not in err and "Traceback" not in err, err


@pytest.mark.parametrize("argv", [["--angle-range", "nan", "90"], ["--speeds", "0.1", "inf"]])
def test_non_finite_pair_flags(argv: list[str], tmp_path: Path, no_rig: None,
                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["characterise", "friction", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "finite" in err and "\n" not in err, err


def test_commission_refuses_a_non_finite_flag(tmp_path: Path, no_rig: None,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["commission", "--floors-seconds", "nan", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "finite" in err and "\n" not in err, err
    assert not (tmp_path / "model.toml").exists()


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("out", ["__FILE__", "/dev/null", "/proc/x"])
@pytest.mark.parametrize("cmd", [["commission"], *(["characterise", s] for s in (*SUBS, "chirp"))])
def test_an_out_that_cannot_be_a_folder_is_one_line_and_never_current(
        cmd: list[str], out: str, tmp_path: Path, no_rig: None,
        capsys: pytest.CaptureFixture[str]) -> None:
    if out == "__FILE__":
        out = str(tmp_path / "afile")
        Path(out).write_text("kept\n")
    assert main([*cmd, "--out", out]) == 2
    assert f"cannot create output folder {out}" in _one_line(capsys)


@pytest.mark.parametrize("results", ["/proc/x/f.toml", "__DIR__"])
def test_friction_results_is_checked_before_the_sweep(
        results: str, tmp_path: Path, no_rig: None, capsys: pytest.CaptureFixture[str]) -> None:
    results = str(tmp_path) if results == "__DIR__" else results
    assert main(["characterise", "friction", "--results", results, "--verify", "0", "--out",
                 str(tmp_path / "out")]) == 2
    assert results in _one_line(capsys)


def test_a_results_file_that_cannot_be_written_keeps_the_data(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from drive.tools.characterise import friction

    def disk_full(*a: object, **k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(friction, "write_results", disk_full)
    assert main(["characterise", "friction", "--speeds", "0.2", "2", "--n-speeds", "3",
                 "--cruise", "0.8", "--verify", "0", "--no-plot", "--out", str(tmp_path)]) == 2
    err = _one_line(capsys)
    csv_path = tmp_path / "friction.csv"
    assert "No space left on device" in err and str(csv_path) in err, err
    assert set(ch.load_data(csv_path, "friction")["seg"]) == set(range(6))  # every stroke kept


@pytest.mark.parametrize("content", [b"[]", b"{}", b"\xff\xfe\x00garbage", None,
                                     b'{"results": {}}', b'{"results": {"link_mass": NaN, '
                                     b'"gravity_gain_stderr": 0.001, "offset_deg": 0.0}}'])
def test_a_damaged_stored_step_result_is_one_line_naming_it(
        content: bytes | None, tmp_path: Path, no_rig: None,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A stored result is never used nor replaced unless it is one: the step is not rerun
    over it (nothing measured is lost); the line says to delete it to rerun the step."""
    stored = tmp_path / "gravity" / "result.json"
    stored.parent.mkdir()
    if content is None:
        stored.mkdir()
    else:
        stored.write_bytes(content)
    assert main(["commission", "--out", str(tmp_path), "--no-plot"]) == 2
    err = _one_line(capsys)
    assert f"{stored}: damaged step result" in err and "delete it" in err, err
    assert stored.is_dir() if content is None else stored.read_bytes() == content
    assert not (tmp_path / "model.toml").exists()


def _stored_csv(path: Path, sub: str, plan: str, rows: list[str]) -> Path:
    """A characterise CSV: ``plan`` (JSON text) on its first line, then the header, ``rows``."""
    path.write_text(f"# jointsense characterise {sub} plan={plan}\n" + ",".join(ch.COLUMNS)
                    + "\n" + "".join(f"{r}\n" for r in rows), encoding="utf-8")
    return path


ROW = "{},0.001,1,0,0.1,0.2,0.01,0.5,0.5,0,0,0"
END = "{},,,,,,,,,,,1"
DONE = [ROW.format(0), END.format(0), ROW.format(1), END.format(1)]  # segments 0 and 1 stored
GRAVITY = '{"sweep_deg": 75.0, "speed": 0.3, "cycles": %s}'


@pytest.mark.parametrize("sub, plan, needle", [
    ("gravity", "3", "damaged plan line"),
    ("gravity", GRAVITY % "1.5", "--cycles"),
    ("gravity", GRAVITY % "1e8", "--cycles"),
    ("gravity", GRAVITY % "true", "--cycles"),
    ("gravity", '{"sweep_deg": 75.0, "speed": NaN, "cycles": 1}', "--speed"),
    ("gravity", '{"sweep_deg": 75.0, "speed": -0.3, "cycles": 1}', "--speed"),
    ("gravity", '{"sweep_deg": 95.0, "speed": 0.3, "cycles": 1}', "--sweep"),
    ("friction", '{"speeds": [0.2, NaN, 2.0], "stroke_deg": 65.0, "cruise_s": 1.5, '
                 '"accel": 8.0}', "--speeds"),
    ("friction", '{"speeds": [0.2, 1.0, 9.0], "stroke_deg": 65.0, "cruise_s": 1.5, '
                 '"accel": 8.0}', "--max-speed"),
    ("friction", '{"speeds": 3, "stroke_deg": 65.0, "cruise_s": 1.5, "accel": 8.0}',
     "--n-speeds"),
    ("stiction", '{"side": "sideways", "reps": 1, "rate": 0.01, "angle_deg": null}', "--side"),
    ("stiction", '{"side": "motor", "reps": 1, "rate": 0.01, "angle_deg": 200.0}', "--angle"),
    ("inertia", '{"reps": 1, "speed": 0.3, "step": 5.0, "duration": 0.8}', "--step"),
    ("backlash", '{"cycles": 1, "torque": -0.1, "speed": 0.5}', "--torque"),
    ("link", '{"reps": 2, "cycles": 8, "freq": NaN, "accel": 3.0, "angle_deg": 0.0}',
     "--freq"),
    ("link", '{"reps": 2, "cycles": 8, "freq": 3.0, "accel": 900.0, "angle_deg": 0.0}',
     "--accel"),
    ("cogging", '{"revs": 1.0, "speed": 0.25, "bins": "8", "periods": 1}', "--bins"),
    ("chirp", '{"amplitude": Infinity, "f0": 0.5, "f1": 400.0, "duration": 8.0}',
     "--amplitude"),
])
def test_a_stored_plan_passes_the_flags_checks_before_any_current(
        sub: str, plan: str, needle: str, tmp_path: Path, no_rig: None,
        capsys: pytest.CaptureFixture[str]) -> None:
    """With --resume the plan stored in the CSV replaces the flags: it is refused as the same
    value in a flag would be, even when every segment is already stored."""
    stored = _stored_csv(tmp_path / "x.csv", sub, plan, DONE)
    extra = ["--preset", "puma"] if sub == "chirp" else []
    assert main(["characterise", sub, "--resume", str(stored), "--out", str(tmp_path),
                 *extra]) == 2
    err = _one_line(capsys)
    assert f"{stored} line 1" in err and needle in err, err


@pytest.mark.parametrize("rows, needle", [
    ([ROW.format(0), "0,abc,1,0,0.1,0.2,0.01,0.5,0.5,0,0,0", END.format(0)], "line 4"),
    ([ROW.format(0), END.format("inf")], "line 4"),
    ([*DONE, ROW.format(7), END.format(7)], "segment 7 is not in its plan"),
])
def test_a_damaged_stored_row_is_one_line_naming_it(
        rows: list[str], needle: str, tmp_path: Path, no_rig: None,
        capsys: pytest.CaptureFixture[str]) -> None:
    stored = _stored_csv(tmp_path / "x.csv", "gravity", GRAVITY % "1", rows)
    before = stored.read_bytes()
    assert main(["characterise", "gravity", "--resume", str(stored), "--out",
                 str(tmp_path)]) == 2
    err = _one_line(capsys)
    assert str(stored) in err and needle in err, err
    assert stored.read_bytes() == before


def _rig(limits: ch.RigLimits | None = None) -> ch.Rig:
    return ch.Rig(None, load_plant(), ControllerConfig(),
                  limits or ch.RigLimits(10.0, 3.0, -1.5, 1.5))


def test_a_non_finite_law_output_is_a_safe_stop_never_a_command() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        rig = _rig()
        sent: list[float] = []
        send = rig.client.send_setpoint
        rig.client.send_setpoint = (  # type: ignore[method-assign]
            lambda iq, sent=sent, send=send: (sent.append(iq), send(iq))[1])
        with pytest.raises(ch.LimitExceeded, match="non-finite"), rig.session():
            for _ in range(50):
                ch.hold(rig, ch.SpeedPI(rig.model, rig.dt), rig.dt)
            rig.step(bad)
        assert sent and all(math.isfinite(v) and abs(v) <= 10.0 for v in sent)
        assert rig.iq_cmd == 0.0 and rig.hil is not None and abs(rig.hil.x.w_l) < 0.01


def test_speed_at_the_feedback_field_limit_is_a_limit_trip() -> None:
    rig = _rig(ch.RigLimits(10.0, 1e3, -1.5, 1.5))  # the link-speed limit alone never trips
    rig.speed_field = 20.0  # as if the frame saturated at 20 rad/s of motor speed
    with pytest.raises(ch.LimitExceeded, match="saturated"), rig.session():
        for _ in range(2000):
            rig.step(2.0)


def test_feedback_speed_field_covers_the_overspeed_fault() -> None:
    lo, hi = NodeProtocol(1).signal_range("Feedback", "MotorSpeed")
    cfg = ControllerConfig()
    overspeed = 1.5 * cfg.limits.load_speed * cfg.model.ratio  # the step faults above this
    assert min(-lo, hi) > overspeed and NodeProtocol(1).message("Feedback").length == 8


def test_plausibility_refusals_name_their_reason() -> None:
    with pytest.raises(ch.Implausible, match="outside the physical range"):
        ch.check_plausible("backlash", -6.1e-3)
    with pytest.raises(ch.Implausible, match="standard error"):
        ch.check_plausible("j", 1.0, 0.2)
    with pytest.raises(ch.Implausible, match="R\\^2"):
        ch.check_plausible("k_s", 1e4, 1.0, r2=0.5)
    with pytest.raises(ch.Implausible, match="finite"):
        ch.check_plausible("beta", math.nan)
    assert ch.check_plausible("k_s", 1e4, 10.0, r2=0.99) == 1e4


def test_odd_part_is_blind_to_an_offset_and_selection_is_not_fooled() -> None:
    w = np.geomspace(20.0, 600.0, 10)
    coulomb, viscous = 0.02, 5e-5
    tau = np.concatenate([coulomb + viscous * w, -(coulomb + viscous * w)]) + 0.011  # offset
    tau += np.random.default_rng(3).normal(0.0, 2e-5, tau.size)
    ww = np.concatenate([w, -w])
    n = np.full(ww.size, 100)
    pl = fits.Plateaus(ww, ww, n * 0.0, tau, n * 0.0, n * np.nan, n, n * 0.0, n * 0.0)
    w_odd, odd, even, dropped = fits.odd_part(pl)
    assert not dropped and np.allclose(even, 0.011, atol=1e-4)
    cands = {"coulomb_viscous": fits.fit_coulomb_viscous(w_odd, odd),
             "quadratic": fits.fit_quadratic_spring(w_odd, 0 * w_odd, odd, spring=False),
             "stribeck": fits.fit_stribeck(w_odd, odd)}
    chosen = cands[fits.select_model(cands)]
    assert chosen.params.get("spring_rate", 0.0) == 0.0  # no offset turned into a spring term
    assert chosen.params["coulomb"] == pytest.approx(coulomb, rel=0.01)
    assert chosen.params["viscous"] == pytest.approx(viscous, rel=0.01)
    one_sided = fits.Plateaus(*(np.asarray(getattr(pl, f))[:-1] for f in (
        "w_target", "w_mean", "w_std", "tau_mean", "tau_std", "theta_mean", "n", "t_start",
        "t_end")))
    assert fits.odd_part(one_sided)[3] == [600.0]


def test_gravity_fit_recovers_mgl_and_offset_free_of_friction() -> None:
    model = Model()
    th = np.concatenate([np.linspace(-1.2, 1.2, 3000), np.linspace(1.2, -1.2, 3000)])
    w_target = np.concatenate([np.full(3000, 60.0), np.full(3000, -60.0)])
    mgl, off, fric = 6.0, math.radians(2.0), 0.03
    tau = mgl * np.cos(th + off) / model.ratio + np.sign(w_target) * fric
    rng = np.random.default_rng(1)
    data = {"seg": (w_target < 0).astype(float), "t": np.arange(th.size) * 1e-3,
            "phase": np.ones(th.size), "w_target": w_target,
            "load_angle": th, "motor_angle": th * model.ratio,
            "iq": (tau + rng.normal(0, 1e-3, th.size)) / model.kt}
    g = fit_gravity(model, ControllerConfig().cogging, data)
    assert g["mgl"] == pytest.approx(mgl, rel=0.01)
    assert math.degrees(g["offset"]) == pytest.approx(2.0, abs=0.2)
    assert g["friction_at_speed"] == pytest.approx(fric, rel=0.02) and g["sign"] == 1


@pytest.mark.parametrize("mass", [0.0, 0.02, 0.05, 0.2])
def test_a_joint_without_gravity_reads_none(tmp_path: Path, mass: float) -> None:
    """A horizontal axis (the seed-001 ``artisan`` joint has no link mass): m g l_c within 3
    standard errors of 0 is no gravity, link mass 0; it had refused the step ("standard error
    above 3 % of the value"). A light link, 0.02 or 0.05 kg (0.05 or 0.12 N m, 4 or 10
    standard errors, against 3.7 N m of friction at the link), is a gravity, not none: its
    standard error of 0.012 N m is 10 % of the value but 0.3 % of the friction, and it is
    measured (it was refused)."""
    from drive.tools.commission import _run_sub

    plant = tmp_path / "plant.toml"
    plant.write_text(f"[link]\nmass = {mass!r}\n")
    r = _run_sub(["characterise", "gravity", "--plant", str(plant), "--out",
                  str(tmp_path / "g"), "--json", "--no-plot"])["results"]
    if mass == 0.0:
        assert r["gravity_gain"] == 0.0 and r["link_mass"] == 0.0, r
        assert abs(r["gravity_gain_fit"]) <= r["gravity_gain_stderr"] < 0.05, r
        assert "no gravity" in r["notes"][0]
    else:
        assert "notes" not in r, r
        assert r["link_mass"] == pytest.approx(mass, abs=3.0 * r["gravity_gain_stderr"] / (
            9.81 * 0.25)), r


def test_gravity_on_a_config_without_a_lever_is_one_line(tmp_path: Path, capsys) -> None:
    """model.link_com = 0 in the base config and a joint with gravity: the step refuses and
    names the key (it was a ZeroDivisionError traceback when the result was applied)."""
    base = tmp_path / "base.toml"
    base.write_text("[model]\nlink_com = 0.0\n")
    assert main(["commission", "--config", str(base), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "set model.link_com" in err[0], err


def _ratio_joint(tmp_path: Path, ratio: float) -> tuple[Path, Path]:
    """The default joint on a ratio-``ratio`` gearbox, and a base config that says so."""
    plant, base = tmp_path / "plant.toml", tmp_path / "base.toml"
    plant.write_text(f"[gearbox]\nfixed_ratio = {ratio!r}\n")
    base.write_text(f"[model]\nratio = {ratio!r}\n")
    return plant, base


def test_a_rotor_far_above_the_model_trips_with_a_hint(tmp_path: Path, capsys) -> None:
    """A rotor 3 times the config's j_m: the first stroke needs more than the current limit;
    the refusal is one line that names model.j_m as a cause to check."""
    plant = tmp_path / "plant.toml"
    plant.write_text("[motor]\nj_m = 6e-4\n")
    assert main(["commission", "--plant", str(plant), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exceeds the limit" in err[0] and "model.j_m" in err[0], err


def test_a_high_ratio_sweeps_within_the_current_limit(tmp_path: Path) -> None:
    """600:1 reflects 35 times the default's inertia at the link: the gravity step's 4 rad/s^2
    approach asked 11.1 A of a 10 A limit and tripped. A stroke's acceleration is now capped
    at 30 % of the current limit on the model's inertia."""
    from drive.tools.commission import _run_sub

    plant, base = _ratio_joint(tmp_path, 600.0)
    r = _run_sub(["characterise", "gravity", "--plant", str(plant), "--config", str(base),
                  "--out", str(tmp_path / "g"), "--json", "--no-plot"])
    assert abs(r["error_pct"]["gravity_gain"]) < 3.0, r


def test_a_low_ratio_inertia_step_stays_in_range(tmp_path: Path) -> None:
    """30:1, where gravity at the motor is 7 times the default's: the open-loop torque step
    held the level of its start angle, the link's gravity grew 3 times the step over the
    stroke and ran it to the -90 deg limit. The step now feeds the configured gravity forward."""
    from drive.tools.commission import _run_sub

    plant, base = _ratio_joint(tmp_path, 30.0)
    r = _run_sub(["characterise", "inertia", "--plant", str(plant), "--config", str(base),
                  "--out", str(tmp_path / "i"), "--json", "--no-plot"])
    assert abs(r["error_pct"]["j"]) < 5.0, r


def test_backlash_flanks_too_short_are_swept_again_harder(tmp_path: Path) -> None:
    """30:1 is 55 times stiffer at the motor than the default: at the first reversal torque a
    flank spans 4 motor counts and the fit refuses; commission sweeps again at 3 times the
    torque, keeps the first sweep's CSV and says so."""
    from drive.tools.commission import Commissioning, _run_backlash

    plant, base = _ratio_joint(tmp_path, 30.0)
    c = Commissioning(out=tmp_path / "c", base=load_config(base), plant_file=str(plant),
                      no_plot=True)
    out = _run_backlash(c)
    notes = out["results"]["notes"]
    assert len(notes) == 1 and "swept again at 0.3 N m" in notes[0], notes
    assert (tmp_path / "c" / "backlash" / "backlash.try1.csv").is_file()
    assert abs(out["error_pct"]["backlash"]) < 20.0 and abs(out["error_pct"]["k_s"]) < 10.0


def test_flanks_that_disagree_on_k_s_are_swept_again_harder(tmp_path: Path,
                                                             monkeypatch) -> None:
    """A first sweep whose four flank slopes give K_s a standard error above 10 % of it is
    not one spring: commission sweeps again at 3 times the torque and notes why; K_s and its
    standard error in model.toml are the second sweep's."""
    from drive.tools.characterise import backlash
    from drive.tools.commission import Commissioning, _apply, _run_backlash

    fit, calls = backlash.fit_backlash, []

    def first_disagrees(*args, **kwargs):
        r = fit(*args, **kwargs)
        calls.append(r["k_s_std"])
        if len(calls) == 1:
            r["k_s_std"] = 0.2 * r["k_s"]
        return r

    monkeypatch.setattr(backlash, "fit_backlash", first_disagrees)
    c = Commissioning(out=tmp_path / "c", base=ControllerConfig(), no_plot=True)
    out = _run_backlash(c)
    notes = out["results"]["notes"]
    assert len(calls) == 2 and len(notes) == 1, (calls, notes)
    assert "disagree on K_s" in notes[0] and "swept again" in notes[0], notes
    assert (tmp_path / "c" / "backlash" / "backlash.try1.csv").is_file()
    _apply(c, "backlash", out)
    assert c.stderr["model.k_s"] == calls[1] < 0.01 * out["results"]["k_s"]
    assert abs(out["error_pct"]["k_s"]) < 10.0


@pytest.mark.parametrize("load_encoder", [True, False])
def test_the_identified_angle_offset_is_written_and_takes_gravity_out(
        tmp_path: Path, load_encoder: bool) -> None:
    """A link whose gravity peaks 8 deg off the encoder's zero, held at 80 deg: with the
    offset that characterise gravity finds, written to model.toml, the estimate at rest is
    free of gravity; without it, it holds the 0.34 N m the cos(theta) model misses."""
    from drive.scenario import Scenario
    from drive.sim import run_signals
    from drive.tools.commission import Commissioning, _apply, _run_sub

    plant = tmp_path / "plant.toml"
    plant.write_text(f"[link]\ngravity_offset = {math.radians(8.0)!r}\n"
                     f"load_encoder = {str(load_encoder).lower()}\n")
    base = tmp_path / "base.toml"
    base.write_text(f"[loop]\nuse_load_encoder = {str(load_encoder).lower()}\n")
    found = _run_sub(["characterise", "gravity", "--plant", str(plant), "--config", str(base),
                      "--out", str(tmp_path / "g"), "--json", "--no-plot", "--cycles", "1"])
    c = Commissioning(out=tmp_path, base=load_config(base))
    _apply(c, "gravity", found)
    (tmp_path / "model.toml").write_text(model_toml(c.model, {}))
    cfg = load_config(tmp_path / "model.toml")
    assert math.degrees(cfg.model.gravity_offset) == pytest.approx(8.0, abs=0.1)
    se = math.degrees(c.stderr["model.gravity_offset"])  # the fit's, stated and true
    assert 0.0 < se < 0.5 and abs(math.degrees(cfg.model.gravity_offset) - 8.0) <= 3.0 * se
    hold = Scenario("hold", 2.0, moves=((0.1, 80.0),))
    rest = {}
    for name, c in (("identified", cfg), ("none", replace(cfg, {"model": {"gravity_offset":
                                                                          0.0}}))):
        data = run_signals(load_plant(plant), c, hold)[1]
        rest[name] = float(np.mean(data["cmd_tau_d_hat"][data["t"] > 1.5]))
    assert abs(rest["identified"]) < 0.05 and abs(rest["none"]) > 0.25, rest


@pytest.mark.parametrize("link", [
    {"mass": 1.2, "length": 0.7, "k_s": 6000.0},  # a long link on a soft gearbox
    {"mass": 1.06, "length": 0.325, "k_s": 20500.0},  # a short light one on a stiff gearbox
    # geared 600:1, the swing's acceleration is small and the encoder's noise in it large:
    # a least-squares slope on the measured acceleration read 5.8 % low
    {"mass": 1.2, "length": 0.7, "k_s": 6000.0, "ratio": 600.0},
])
def test_the_link_inertia_is_read_from_the_twist_not_the_rod(link: dict[str, float],
                                                            tmp_path: Path) -> None:
    """J_L is a percent of the inertia at the motor, so the torque steps cannot tell it; the
    twist under a swing does. The config knows the gravity, K_s, play and ratio (the earlier
    steps) but its rod (link_length 0.5 m) is 25 % or more off the plant's J_L."""
    m, ln, k_s = link["mass"], link["length"], link["k_s"]
    j_l = m * ln**2 / 3.0
    ratio = link.get("ratio", 0.0)
    plant = tmp_path / "plant.toml"
    plant.write_text(f"[gearbox]\nk_s = {k_s!r}\nfixed_ratio = {ratio!r}\n[link]\n"
                     f"mass = {m!r}\nlength = {ln!r}\ncom = {ln / 2!r}\nj_l = {j_l!r}\n")
    base = tmp_path / "base.toml"
    base.write_text(f"[model]\nk_s = {k_s!r}\nlink_mass = {m * ln / 2 / 0.25!r}\n"
                    + (f"ratio = {ratio!r}\n" if ratio else ""))
    cfg = load_config(base).model  # m l_c as the gravity step finds it, at link_com 0.25 m
    rod = cfg.link_mass * cfg.link_length**2 / 3.0  # what the commissioning wrote before
    assert abs(rod / j_l - 1.0) > 0.25
    out = _run_sub_json(["characterise", "link", "--plant", str(plant), "--config", str(base),
                         "--out", str(tmp_path / "l"), "--no-plot"])
    assert out["results"]["j_l"] == pytest.approx(j_l, rel=0.03), out["results"]
    assert out["results"]["segments"] == 3


def _run_sub_json(argv: list[str]) -> dict:
    from drive.tools.commission import _run_sub

    return _run_sub([*argv, "--json"])


def test_link_needs_the_load_encoder_and_commission_skips_it_without(
        tmp_path: Path, no_rig: None, capsys: pytest.CaptureFixture[str]) -> None:
    """Motor encoder only: characterise link refuses before any current, and commissioning
    keeps the rod's J_L with a note, J at the motor as the inertia step found it."""
    from drive.tools.commission import NO_LOAD_ENCODER, Commissioning, run_step

    base = tmp_path / "base.toml"
    base.write_text("[loop]\nuse_load_encoder = false\n")
    assert main(["characterise", "link", "--config", str(base), "--out", str(tmp_path)]) == 2
    assert "needs the load encoder" in _one_line(capsys)
    c = Commissioning(out=tmp_path / "c", base=load_config(base))
    before = dict(c.model["model"])
    out = run_step(c, "link", load_plant(None))
    assert out["results"]["notes"] == [NO_LOAD_ENCODER]
    assert c.model["model"] == before


def test_the_link_step_keeps_the_inertia_at_the_motor() -> None:
    from drive.tools.commission import Commissioning, _apply

    c = Commissioning(out=Path("unused"), base=ControllerConfig())
    m = c.model["model"]
    j = m["j_m"] + m["j_l"] / m["ratio"] ** 2
    _apply(c, "link", {"results": {"j_l": 0.5 * m["j_l"], "j_l_std": 1e-3, "segments": 3}})
    assert m["j_l"] == 0.5 * ControllerConfig().model.j_l
    assert m["j_m"] + m["j_l"] / m["ratio"] ** 2 == pytest.approx(j, rel=1e-12)
    assert c.stderr["model.j_l"] == pytest.approx(1e-3 / math.sqrt(3))


def test_cogging_table_and_floors_in_the_config(tmp_path: Path) -> None:
    c = from_mapping(ControllerConfig, {"observer": {"kind": "hosm"},
                                        "collision": {"floors": {"hosm": 3.0}},
                                        "cogging": {"amplitude": 0.002, "periods": 84}})
    assert Controller(c).threshold == 4.0  # max(threshold 4, floor 3): no longer hosm 20 N m
    assert Controller(from_mapping(ControllerConfig, {"observer": {"kind": "hosm"}})
                      ).threshold == 20.0
    th = np.linspace(0, 2 * math.pi, 7)
    assert np.allclose(ch.cogging_torque(c.cogging, th), 0.002 * np.sin(84 * th))
    tab = from_mapping(ControllerConfig, {"cogging": {"table": [0.0, 1e-3, 0.0, -1e-3]}})
    assert ch.cogging_torque(tab.cogging, math.pi / 4) == pytest.approx(5e-4)
    for bad in ({"collision": {"floors": {"nope": 1.0}}}, {"collision": {"floors": {"hosm": -1.0}}},
                {"collision": {"floors": 3}}, {"cogging": {"amplitude": -1.0}},
                {"cogging": {"periods": 0}}, {"cogging": {"table": [0.1, 0.2]}}):
        with pytest.raises(ConfigError):
            from_mapping(ControllerConfig, bad)


def test_model_toml_is_loadable_and_refuses_non_finite(tmp_path: Path) -> None:
    from firmware_py.tomlconf import as_dict

    m = as_dict(ControllerConfig())
    m["cogging"] = {"amplitude": 0.003, "periods": 60, "phase": 0.1, "table": []}
    m["collision"]["floors"] = {"flex_kf": 5.5}
    m["drive"].update(profile="odrive", watchdog_confirmed=True)  # the base config's choices
    m["limits"]["current"] = 5.0
    path = tmp_path / "model.toml"
    path.write_text(model_toml(m, {"friction.coulomb": 1e-4}))
    cfg = load_config(path)
    assert cfg.cogging.periods == 60 and cfg.collision.floors == {"flex_kf": 5.5}
    assert cfg.drive.profile == "odrive" and cfg.drive.watchdog_confirmed
    assert cfg.limits.current == 5.0 and "[observer]" not in path.read_text()  # defaults
    assert "+- 0.0001" in path.read_text()
    # a step result stored by a version that gave K_s no standard error (a resumed folder):
    # K_s is still an identified value, the Stribeck speed of the base config is not one
    lines = model_toml(m, {"friction.coulomb": 1e-4, "model.k_s": None}).splitlines()
    assert f"k_s = {m['model']['k_s']!r}  # identified; its step's stored result gives no " \
           "standard error" in lines
    assert f"stribeck_speed = {m['friction']['stribeck_speed']!r}  # not identified" in lines
    m["model"]["k_s"] = math.nan
    with pytest.raises(ConfigError):
        model_toml(m, {})


def test_floor_rule() -> None:
    x = np.array([1.0, -2.0, 1.0, 0.0])
    assert residual_floor(x) == pytest.approx(2.0 + K_RMS * math.sqrt(1.5))
    with pytest.raises(ConfigError):
        residual_floor(np.array([1.0, math.nan]))
    # what the step's own allowance covers is not counted again
    e = np.array([0.0, 0.5, 1.0, 0.0])
    assert residual_floor(x, np.array([1.0, 1.5, 0.0, 0.5])) == pytest.approx(
        1.0 + K_RMS * math.sqrt(float(np.mean(e * e))))


def test_calibrated_floor_does_not_trigger_on_the_free_motion_it_came_from() -> None:
    """The rule's floor, with the allowance subtracted, is the floor the step needs: the same
    free motion (another noise seed) then runs without a collision, and the floor is below the
    old rule's max |tau_d_hat| + 3 rms."""
    from drive.sim import run_in_process
    from drive.tools.commission.floors import calibrate_floors, free_motion
    cfg, plant = ControllerConfig(), load_plant()
    cfg = replace(cfg, {"loop": {"use_load_encoder": False}, "observer": {"kind": "lpf_dob"}})
    floor = calibrate_floors(cfg, plant, observers=("lpf_dob",), seconds=3.0)["lpf_dob"]
    run = run_in_process(replace(plant, {"simulation": {"seed": 77}}),
                         replace(cfg, {"collision": {"floors": {"lpf_dob": floor}}}),
                         free_motion(3.0))
    assert not run.loop.faulted and run.loop.stats.first_collision_tick < 0


def test_a_free_motion_the_collision_reaction_changed_sets_no_floor() -> None:
    """A floor below the joint's noise flags a collision in the free motion; the reaction then
    changes the motion, and a floor from its residuals (16 N m on one drawn plant, where the
    first flag came at 0.42 s, against 0.7 N m from the unchanged motion) is not the rule's:
    refused. Without the reaction (the bench's judging) the motion is the free one and gives
    the floor."""
    from drive.tools.commission.floors import calibrate_floors
    cfg = replace(ControllerConfig(), {"loop": {"use_load_encoder": False},
                                       "observer": {"kind": "lpf_dob"},
                                       "collision": {"threshold": 0.02, "hysteresis": 0.0,
                                                     "floors": {"lpf_dob": 0.0}}})
    with pytest.raises(ConfigError, match="flagged a collision"):
        calibrate_floors(cfg, load_plant(), observers=("lpf_dob",), seconds=3.0)
    own = calibrate_floors(cfg, load_plant(), observers=("lpf_dob",), seconds=3.0, react=False)
    clean = replace(cfg, {"collision": {"threshold": 4.0, "hysteresis": 1.0}})
    ref = calibrate_floors(clean, load_plant(), observers=("lpf_dob",), seconds=3.0)
    assert own["lpf_dob"] == pytest.approx(ref["lpf_dob"], rel=1e-9)


def _ci_plants() -> list[dict]:
    """Two seeded draws, forced to the hard cases: strong cogging; gravity above stiction."""
    import random

    rng = random.Random(11)
    a, b = bench.draw_plant(rng), bench.draw_plant(rng)
    fa = a["gearbox"]["friction"]
    a["motor"].update(cogging_amplitude=0.4 * fa["coulomb"], cogging_periods=96)
    b["link"].update(mass=2.0, length=0.6, com=0.3, j_l=2.0 * 0.36 / 3)  # 5.9 N m of gravity
    b["gearbox"]["friction"].update(coulomb=0.012, stiction=0.016)  # 0.0265 N m at the motor
    b["motor"]["cogging_amplitude"] = 0.1 * 0.012
    return [a, b]


def _every_identified_value_has_its_uncertainty(path: Path) -> None:
    """model.toml gives each identified value its standard error (the angles in rad) and
    marks the keys it took from the base config or could not identify (the Stribeck speed of
    a linear friction fit)."""
    table, seen = "", set()
    for line in path.read_text().splitlines():
        if line.startswith("["):
            table = line.split("]")[0][1:]
        elif " = " in line:
            key = f"{table}.{line.split(' = ')[0]}"
            seen.add(key)
            if key in ("model.gravity_offset", "cogging.phase"):
                assert re.search(r"# \+- [0-9.e+-]+ rad$", line), line
            elif key in ("model.link_com", "model.link_length", "model.gravity", "model.kt",
                         "model.ratio", "friction.dead_zone"):
                assert line.endswith("# given, not identified"), line
            elif key in ("model.j_m", "model.j_l", "model.k_s", "model.backlash",
                         "model.link_mass", "friction.coulomb", "friction.viscous",
                         "friction.stiction", "friction.stribeck_speed", "cogging.amplitude"):
                assert re.search(r"# \+- [0-9.e+-]+( \([0-9.e+-]+ %\))?$", line) or (
                    key == "friction.stribeck_speed" and line.endswith("# not identified")), line
    assert {"model.k_s", "model.gravity_offset", "model.backlash"} <= seen, seen


def test_commission_a_seeded_small_draw(tmp_path: Path) -> None:
    plants = _ci_plants()
    base = ControllerConfig()
    with concurrent.futures.ProcessPoolExecutor(max_workers=2) as pool:
        rows = list(pool.map(bench.commission_one, range(2), plants, [base] * 2,
                             [tmp_path] * 2, [0, 1]))  # the heavy one end to end too
    strong, heavy = rows
    # each row as written while the benchmark runs (an interrupted one keeps its plants)
    kept = json.loads((tmp_path / "plant001" / "row.json").read_text())
    assert set(kept["accuracy"]) == {"load_encoder", "motor_only"}
    assert kept["accuracy"]["motor_only"]["best"] in ("lpf_dob", "hosm", "flex_kf")
    assert strong["cogging_over_coulomb"] >= 0.39 and strong["truth"]["cogging"] > 0.01
    assert heavy["gravity_over_stiction"] > 1.0
    for r in rows:
        assert r["refused"] is None, r
        for k, bar in bench.BAR_PCT.items():
            e = r["error_pct"][k]
            assert e is not None and abs(e) <= bar, (r["plant"], k, e)
    for plant in ("plant000", "plant001"):
        _every_identified_value_has_its_uncertainty(tmp_path / plant / "model.toml")
    cfg = load_config(tmp_path / "plant000" / "model.toml")
    assert cfg.cogging.periods == 96 and set(cfg.collision.floors) == {
        "lpf_dob", "medob", "hosm", "flex_kf"}
    assert Controller(cfg).threshold == max(cfg.collision.threshold,
                                            cfg.collision.floors[resolved_kind(cfg)])
    report = (tmp_path / "plant001" / "report.md").read_text()
    assert "## gravity" in report and "gravity/gravity.png" in report


def test_a_ratio_draw_keeps_the_other_draws_and_tells_the_config(capsys) -> None:
    """``bench commission --ratio LO HI``: the ratio comes from a stream of its own (the
    plant is the seed's draw but for its gearbox), and the plant's base config states it."""
    import random

    res = bench.run(1, 1, workers=1, ratio=(100.0, 100.0))
    row = res["rows"][0]
    plain = bench.draw_plant(random.Random(1))
    assert row["ratio"] == pytest.approx(100.0) and row["refused"] is None, row
    assert row["truth"]["coulomb"] == plain["gearbox"]["friction"]["coulomb"]
    for k, bar in bench.BAR_PCT.items():
        e = row["error_pct"][k]
        assert e is None or abs(e) <= bar, (k, e)
    for bad in (["0", "5"], ["50", "20"], ["nan", "5"]):
        assert main(["bench", "commission", "--plants", "1", "--ratio", *bad]) == 2
        assert "--ratio" in capsys.readouterr().err


def test_end_to_end_summary_counts_the_plants_and_names_the_misses() -> None:
    from drive.tools.bench.accuracy import OUR_BAR, TARGETS

    good = {k: 0.4 * v for k, v in OUR_BAR.items()}
    bad = dict(good, impact_torque_error_pct=3 * TARGETS["impact_torque_error_pct"])

    def plant(m: dict, ok: bool) -> dict:
        return {"load_encoder": {"best": "flex_kf", "meets_thesis": ok, "meets_our_bar": ok,
                                 "worst": {"flex_kf": m}, "false_triggers": {"flex_kf": 0}}}

    e = bench.end_to_end({0: plant(good, True), 3: plant(bad, False), 7: plant(good, True)})
    le = e["load_encoder"]
    assert le["plants"] == 3 and le["best_meets_thesis"] == 2
    assert le["misses"] == [{"plant": 3, "best": "flex_kf",
                             "over_thesis": ["impact_torque_error_pct"]}]
    assert le["median_plant_meets_our_bar"]  # the median plant is a good one


def test_replay_is_the_run_bit_for_bit() -> None:
    """The floors replay every observer on one run's recorded feedback: for the observer that
    ran, the replayed estimate and threshold are the recorded ones, bit for bit."""
    from drive.sim import run_signals
    from drive.tools.commission.floors import free_motion, replay

    cfg = ControllerConfig()
    scenario = free_motion(2.0)
    data = run_signals(load_plant(), cfg, scenario)[1]
    est, thr = replay(Controller(cfg), data, scenario)
    assert np.array_equal(est, data["cmd_tau_d_hat"])
    assert np.array_equal(thr, data["cmd_threshold"])
    assert np.ptp(est[data["t"] > 0.5]) > 0.1  # the motion moved the estimate


def _stored_steps(out: Path) -> None:
    """Steps 1 to 7 as if already run on the default joint (their nominal values), so that a
    rerun resumes at the floors."""
    import json

    cfg = ControllerConfig()
    m, fr = cfg.model, cfg.friction
    j_l = max(m.link_mass * m.link_length ** 2 / 3.0, m.link_mass * m.link_com ** 2)
    results = {
        "gravity": {"link_mass": m.link_mass, "gravity_gain_stderr": 1e-3, "offset_deg": 0.0},
        "cogging": {"cogging_amplitude": 0.0, "rms_beyond_harmonic": 1e-4, "bins": 100,
                    "cogging_periods": 84, "cogging_phase": 0.0},
        "friction": {"coulomb": fr.coulomb, "viscous": fr.viscous, "model": "linear",
                     "stderr": {"coulomb": 1e-5, "viscous": 1e-7}},
        "stiction": {"stiction": fr.stiction, "stiction_std": 1e-4, "ramps": 4},
        "inertia": {"j": m.j_m + j_l / m.ratio ** 2, "j_std": 1e-6, "steps": 3},
        "backlash": {"backlash": m.backlash, "k_s": m.k_s, "backlash_std": 1e-6},
        "link": {"j_l": j_l, "j_l_std": 1e-4, "segments": 3}}
    for step, r in results.items():
        (out / step).mkdir(parents=True)
        (out / step / "result.json").write_text(json.dumps({"results": r}))


@pytest.mark.parametrize("step, motion", [("link", "swing"), ("floors", "free motion")])
def test_a_clamped_output_stops_before_the_output_moves(tmp_path: Path, step: str,
                                                        motion: str) -> None:
    """On a drive's bus the backlash step wants the output clamped; the link swing and the
    floors' free motion want it free: with --output-clamped each refuses before it moves
    anything."""
    import shutil

    from drive.tools.commission import Commissioning, StepRefused, commission

    _stored_steps(tmp_path)
    if step == "link":
        shutil.rmtree(tmp_path / "link")
    c = Commissioning(out=tmp_path, base=ControllerConfig(), bus={"interface": "virtual"},
                      output_clamped=True)
    with pytest.raises(StepRefused, match=f"step {step}: the {motion} needs the output free"):
        commission(c)
    assert not (tmp_path / "model.toml").exists() and not (tmp_path / step).exists()


def test_floors_on_a_bus_are_the_in_process_floors(tmp_path: Path, netns) -> None:
    """`commission -i ... --lockstep` with `jointsense hil` in another process: the floors'
    free motion runs once on the bus, its record is kept, and model.toml is the in-process
    commissioning's, to the last digit."""
    import shutil
    import subprocess

    from drive.tools.bench.loop import BUS

    bus, local = tmp_path / "bus", tmp_path / "local"
    _stored_steps(bus)
    shutil.copytree(bus, local)
    hil = subprocess.Popen(netns.cmd("hil", *BUS, "--duration", "3.5", "--start-timeout", "60"),
                           stderr=subprocess.PIPE, text=True)
    done = subprocess.run(netns.cmd("commission", *BUS, "--lockstep", "--out", str(bus),
                                    "--floors-seconds", "3", "--no-plot"),
                          capture_output=True, text=True, timeout=300)
    err = hil.communicate(timeout=60)[1]
    assert done.returncode == 0 and "Traceback" not in done.stderr + err, done.stderr + err
    assert (bus / "floors" / "signals.csv").stat().st_size > 0
    assert main(["commission", "--out", str(local), "--floors-seconds", "3", "--no-plot"]) == 0
    text = (bus / "model.toml").read_text()
    assert "[collision.floors]" in text and text == (local / "model.toml").read_text()


_ROW = {"plant": 0, "refused": None, "wall_s": 20.0,
        "error_pct": {k: 0.5 * bar for k, bar in bench.BAR_PCT.items()}}


def _first_plant_only(index: int, *_: object) -> dict:
    """commission_one's stand-in: plant 0 at once, every other one for a minute."""
    if index:
        time.sleep(60.0)
    return _ROW


def test_an_interrupted_benchmark_still_reports_the_plants_it_finished(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Ctrl-C while the second plant runs: the first plant's row is reported, marked as
    interrupted, and the exit status is still 130."""
    real = concurrent.futures.as_completed

    def first_then_ctrl_c(fs: object) -> Iterator[concurrent.futures.Future]:
        yield next(real(fs))  # type: ignore[arg-type]
        raise KeyboardInterrupt  # Ctrl-C while the second plant runs

    monkeypatch.setattr(bench, "commission_one", _first_plant_only)
    monkeypatch.setattr(concurrent.futures, "as_completed", first_then_ctrl_c)
    assert main(["bench", "commission", "--plants", "2", "--json"]) == 130
    out = json.loads(capsys.readouterr().out)
    assert out["interrupted"] == "after 1 of 2 plants"
    assert out["plants"] == 1 and out["rows"][0]["plant"] == 0
