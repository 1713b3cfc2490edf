"""``jointsense characterise``: recovery of a randomly drawn HIL plant, resume, safety, errors."""

from __future__ import annotations

import csv
import json
import math
import random
from dataclasses import replace
from pathlib import Path

import pytest

from drive.cli import main
from drive.tools.characterise import LimitExceeded, Rig, RigLimits, SpeedPI, stroke
from firmware_py.config import ControllerConfig
from firmware_py.friction import load_results
from firmware_py.tomlconf import as_dict, dumps
from hil.params import load_plant


def draw_plant(path: Path, seed: int = 7) -> Path:
    """A non-default plant: friction and inertia drawn at random (seeded)."""
    r = random.Random(seed)
    coulomb = 0.0135 * r.uniform(0.75, 1.25)
    path.write_text(
        "[motor]\n"
        f"j_m = {2.09e-4 * r.uniform(0.8, 1.25)!r}\n"
        "[gearbox.friction]\n"
        f"coulomb = {coulomb!r}\n"
        f"viscous = {4.0e-5 * r.uniform(0.7, 1.3)!r}\n"
        f"stiction = {coulomb * r.uniform(1.2, 1.5)!r}\n"
        f"stribeck_speed = {r.uniform(15.0, 25.0)!r}\n"
        "[link]\n"
        f"j_l = {r.uniform(0.07, 0.1)!r}\n")
    return path


@pytest.fixture(scope="module")
def plant_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return draw_plant(tmp_path_factory.mktemp("plant") / "plant.toml")


def run_json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_plant_draw_is_not_the_default(plant_file: Path) -> None:
    p = load_plant(plant_file)
    assert p.gearbox.friction.coulomb != load_plant().gearbox.friction.coulomb
    assert p.motor.j_m != load_plant().motor.j_m


def test_friction_default_grid_recovers_plant_and_closes_the_loop(
        plant_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, ["characterise", "friction", "--plant", str(plant_file),
                            "--out", str(tmp_path), "--json"])
    err = out["error_pct"]
    assert abs(err["coulomb"]) < 5.0 and abs(err["viscous"]) < 5.0, err
    truth = load_plant(plant_file).gearbox.friction
    fitted = load_results(out["files"]["results"])  # loads straight into the feedforward
    assert fitted.side == "motor"
    assert fitted.coulomb == pytest.approx(truth.coulomb, rel=0.05)
    fc = out["results"]["feedforward_check"]
    print(f"PI correction RMS {fc['pi_rms_a_without']:.4f} A -> {fc['pi_rms_a_with']:.4f} A")
    assert fc["reduction_pct"] > 50.0
    assert Path(out["files"]["plot"]).stat().st_size > 1000
    r = out["results"]  # no mesh loss: none read, and no note
    assert r["notes"] == [] and abs(r["load_loss"]) <= 3.0 * r["load_loss_stderr"], r


def test_a_gearbox_mesh_loss_is_read_and_noted(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """A gearbox that loses 10 % of the torque it transmits driving and 15 % back-driven,
    under a 2 kg link: the friction step's Coulomb is the strokes' mean, 19 % above the
    plant's, and the gravity step's gravity 2.5 % low, and neither had said anything. Both
    now read the loss from how the friction grows with the load (its odd part, so the
    gravity model's error stays out) and note it."""
    plant, base = tmp_path / "plant.toml", tmp_path / "base.toml"
    plant.write_text("[gearbox.friction]\nmesh_loss_forward = 0.1\nmesh_loss_backward = 0.15\n"
                     "[link]\nmass = 2.0\nj_l = 0.17\n")
    base.write_text("[model]\nlink_mass = 2.0\nj_l = 0.17\n")
    out = run_json(capsys, ["characterise", "friction", "--plant", str(plant), "--config",
                            str(base), "--out", str(tmp_path), "--json", "--no-plot",
                            "--verify", "0"])
    r = out["results"]
    assert r["load_loss"] == pytest.approx(0.125, abs=0.02), r
    assert len(r["notes"]) == 1 and "mesh loss" in r["notes"][0], r["notes"]
    # the gravity sweep sees it too, and says that the gravity found carries half the
    # difference of the two shares (here -2.5 %), which it cannot take out
    out = run_json(capsys, ["characterise", "gravity", "--plant", str(plant), "--config",
                            str(base), "--out", str(tmp_path), "--json", "--no-plot"])
    r = out["results"]
    assert r["load_loss"] == pytest.approx(0.125, abs=0.01), r
    assert len(r["notes"]) == 1 and "scales the gravity found" in r["notes"][0], r["notes"]
    assert -3.5 < out["error_pct"]["gravity_gain"] < -1.5, out["error_pct"]


@pytest.mark.parametrize("side", ["motor", "load"])
def test_stiction_within_10_percent(plant_file: Path, tmp_path: Path, side: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, ["characterise", "stiction", "--plant", str(plant_file), "--side",
                            side, "--reps", "2", "--out", str(tmp_path), "--json", "--no-plot"])
    assert abs(out["error_pct"]["stiction"]) < 10.0, out


def test_inertia_within_5_percent(plant_file: Path, tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, ["characterise", "inertia", "--plant", str(plant_file), "--reps",
                            "1", "--out", str(tmp_path), "--json", "--no-plot"])
    assert abs(out["error_pct"]["j"]) < 5.0, out
    assert abs(out["error_pct"]["j_load"]) < 5.0, out


def test_backlash_and_cogging_on_the_hil(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, ["characterise", "backlash", "--cycles", "2", "--out",
                            str(tmp_path), "--json", "--no-plot"])
    assert abs(out["error_pct"]["backlash"]) < 10.0, out
    cog = tmp_path / "cog.toml"
    cog.write_text("[motor]\ncogging_amplitude = 0.004\n")
    out = run_json(capsys, ["characterise", "cogging", "--plant", str(cog), "--revs", "1",
                            "--out", str(tmp_path), "--json", "--no-plot"])
    assert out["results"]["cogging_periods"] == 84
    assert abs(out["error_pct"]["cogging_amplitude"]) < 10.0, out


@pytest.mark.parametrize("seed", [1, 3])
def test_a_small_backlash_is_not_read_large(seed: int, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """0.2x the default gap (the smallest of bench commission's draw), measurement noise as
    the default: a flank chosen by the noisy torque read it 40 to 50 % large."""
    plant = tmp_path / "plant.toml"
    plant.write_text(f"[gearbox]\nbacklash = 5.8e-5\n[simulation]\nseed = {seed}\n")
    out = run_json(capsys, ["characterise", "backlash", "--plant", str(plant), "--out",
                            str(tmp_path), "--json", "--no-plot"])
    assert abs(out["error_pct"]["backlash"]) < 10.0, out
    assert abs(out["error_pct"]["k_s"]) < 2.0, out


@pytest.mark.parametrize("stiffer", [0.5, 1.0, 2.0])
def test_a_harmonic_drive_without_backlash_reads_none(stiffer: float, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """The seed-002 PUMA joint (preset ``puma``), its k_s x0.5 to x2: no backlash, and a
    gearbox 14 to 55 times stiffer at the motor than the default, so a flank passes within
    10 to 40 ticks of the reversal. A fixed 50 ms settle left too few flank samples ("too few
    samples on a flank"), and a gap of about one motor count failed the 20 % standard-error
    rule."""
    from hil.presets import preset

    pr = preset("puma")
    p = pr.plant_params()
    plant, cfg = tmp_path / "plant.toml", tmp_path / "cfg.toml"
    plant.write_text(dumps(as_dict(replace(p, gearbox=replace(p.gearbox,
                                                              k_s=p.gearbox.k_s * stiffer)))))
    cfg.write_text(dumps(as_dict(pr.controller_config())))
    out = run_json(capsys, ["characterise", "backlash", "--plant", str(plant), "--config",
                            str(cfg), "--torque", "0.18", "--out", str(tmp_path), "--json",
                            "--no-plot"])
    res = out["results"]
    count = 2 * math.pi / 16384 / 53.7  # one motor count at the link
    assert res["backlash"] == 0.0 and "none resolved" in res["notes"][0], res
    assert abs(res["backlash_fit"]) <= res["backlash_std"] <= 4 * count, res
    assert abs(out["error_pct"]["k_s"]) < 5.0, out


def test_a_gap_of_a_few_counts_is_still_measured(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Ten motor counts of gap at the link (1.7e-5 rad, 0.06x the default) is a gap, not
    "none resolved"."""
    plant = tmp_path / "plant.toml"
    plant.write_text("[gearbox]\nbacklash = 1.73e-5\n")
    out = run_json(capsys, ["characterise", "backlash", "--plant", str(plant), "--out",
                            str(tmp_path), "--json", "--no-plot"])
    assert "notes" not in out["results"], out
    assert abs(out["error_pct"]["backlash"]) < 20.0, out


def test_resume_continues_an_interrupted_sweep(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    grid = ["--speeds", "0.2", "2", "--n-speeds", "3", "--cruise", "0.8", "--verify", "0",
            "--no-plot", "--json"]
    full = run_json(capsys, ["characterise", "friction", "--out", str(tmp_path / "a"), *grid])
    csv_path = Path(full["files"]["csv"])
    lines = csv_path.read_text().splitlines()
    ends = [k for k, line in enumerate(lines) if line.endswith(",1") and ",,," in line]
    cut = tmp_path / "cut.csv"  # three strokes done, the fourth half-written
    cut.write_text("\n".join(lines[: ends[2] + 1 + (ends[3] - ends[2]) // 2]) + "\n")
    resumed = run_json(capsys, ["characterise", "friction", "--out", str(tmp_path / "b"),
                                "--resume", str(cut), *grid])
    segs = {int(r[0]) for r in list(csv.reader(cut.open()))[2:]}
    assert segs == set(range(6))
    for key in ("coulomb", "viscous"):
        assert resumed["results"][key] == pytest.approx(full["results"][key], rel=0.02)


def test_gravity_resumed_after_its_first_sweep_fits_as_the_whole_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The resumed second sweep's clock starts again at 0: its cruise must still count (a
    settle time measured across segments refused every sample of it)."""
    flags = ["--no-plot", "--json"]
    full = run_json(capsys, ["characterise", "gravity", "--out", str(tmp_path / "a"), *flags])
    lines = Path(full["files"]["csv"]).read_text().splitlines()
    first_end = next(k for k, line in enumerate(lines) if line.startswith("0,,"))
    cut = tmp_path / "cut.csv"  # the first sweep done, the second a quarter written
    cut.write_text("\n".join(lines[: first_end + 1 + (len(lines) - first_end) // 4]) + "\n")
    resumed = run_json(capsys, ["characterise", "gravity", "--out", str(tmp_path / "b"),
                                "--resume", str(cut), *flags])
    assert resumed["results"]["gravity_gain"] == pytest.approx(full["results"]["gravity_gain"],
                                                          rel=0.01)
    assert resumed["results"]["samples"] >= 0.95 * full["results"]["samples"]


def test_limit_and_ctrl_c_bring_the_actuator_to_a_safe_stop() -> None:
    cfg = ControllerConfig()
    rig = Rig(None, load_plant(), cfg, RigLimits(10.0, 0.5, -1.5, 1.5))
    with pytest.raises(LimitExceeded, match="link speed"), rig.session():
        stroke(rig, SpeedPI(rig.model, rig.dt), 1.0, 1.0, 8.0)
    assert rig.hil is not None
    assert abs(rig.hil.x.w_l) < 0.01 and rig.iq_cmd == 0.0
    rig = Rig(None, load_plant(), cfg, RigLimits(10.0, 3.0, -1.5, 1.5))
    calls = []

    def ctrl_c_mid_stroke(v_ref: float) -> float:
        calls.append(v_ref)
        if len(calls) > 400:  # moving at 1 rad/s
            raise KeyboardInterrupt
        return 0.0

    with pytest.raises(KeyboardInterrupt), rig.session():
        stroke(rig, SpeedPI(rig.model, rig.dt), 1.0, 1.0, 8.0, ff=ctrl_c_mid_stroke)
    assert rig.hil is not None
    assert abs(rig.hil.x.w_l) < 0.01 and rig.iq_cmd == 0.0
    assert math.isfinite(rig.now.load_angle)


@pytest.mark.parametrize("argv, needle", [
    (["gravity", "--cycles", "1000000000"], "--cycles: must be at most 1e+06"),
    (["stiction", "--reps", "1000000"], "the plan has 2000000 segments, at most 10000"),
    (["inertia", "--duration", "1e9"], "--duration: must be at most 60"),
    (["cogging", "--revs", "1e308"], "--revs: must be at most 1000"),
    (["backlash", "--torque", "5"], "above the 0.7 N m of limits.current"),
    (["backlash", "--speed", "5000"], "5000 rad/s at the motor is above --max-speed"),
    (["gravity", "--max-current", "1e308"], "--max-current must be in (0, 10] A"),
    (["gravity", "--max-speed", "1e308"], "--max-speed must be in (0, 100] rad/s"),
    (["friction", "--accel", "100"], "--accel 100 rad/s^2 is above the 4.486 rad/s^2"),
])
def test_a_plan_no_rig_could_run_is_refused_before_anything_moves(
        argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """10^9 sweeps ran out of memory; a torque or speed above the limits, or limits of
    1e308, ran until the rig tripped, or never did; an acceleration above what the current
    limit gives was cut to it in silence."""
    import drive.tools.characterise as ch

    def no_rig(ctx: object) -> None:
        raise AssertionError("a rig was built")

    monkeypatch.setattr(ch, "rig_for", no_rig)
    assert main(["characterise", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err, err


@pytest.mark.parametrize("argv, needle", [
    (["friction", "--speeds", "2", "1"], "--speeds"),
    (["friction", "--speeds", "0.1", "9"], "--max-speed"),
    (["stiction", "-i", "socketcan", "-c", "nonexistent"], "cannot open bus"),
    (["inertia", "--resume", "/nonexistent/x.csv"], "no such file"),
    (["gravity", "--resume", ""], "--resume '': no such file"),
    (["cogging", "--resume", "__RESUME__"], "cannot read"),
    (["cogging", "--resume", "__TEXT__"], "not a 'characterise cogging' CSV"),
])
def test_bad_input_is_one_line_exit_2(argv: list[str], needle: str, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"\xff\xfe garbage\n")
    text = tmp_path / "text.csv"
    text.write_text("a,b\n1,2\n")
    names = {"__RESUME__": str(bad), "__TEXT__": str(text)}
    argv = [names.get(a, a) for a in argv]
    assert main(["characterise", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err, err
