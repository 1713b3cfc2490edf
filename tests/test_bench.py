"""The accuracy benchmark: metric functions on known signals, and a reduced run."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drive.cli import main
from drive.tools.bench import accuracy as bench


def _half_sine(fs: float, amp: float, dur: float, t0: float = 0.05,
               span: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, span, 1.0 / fs)
    y = np.where((t >= t0) & (t <= t0 + dur), amp * np.sin(np.pi * (t - t0) / dur), 0.0)
    return t, np.clip(y, 0.0, None)


def test_find_impact_on_a_half_sine() -> None:
    t, y = _half_sine(10000.0, 20.0, 0.016)
    imp = bench.find_impact(t, y)
    assert imp.peak == pytest.approx(20.0, rel=1e-3)
    # above 5 % of the peak: sin(x) > 0.05 for x in (0.05, pi - 0.05)
    expected = 0.016 * (1.0 - 2.0 * math.asin(0.05) / math.pi)
    assert imp.duration == pytest.approx(expected, abs=2e-4)
    assert imp.start == pytest.approx(0.05 + 0.016 * math.asin(0.05) / math.pi, abs=2e-4)


def test_impact_errors_of_known_estimates() -> None:
    t10, y10 = _half_sine(10000.0, 20.0, 0.016)
    # an estimate 20 % low with the right duration, sampled at 1 kHz
    t1, y1 = _half_sine(1000.0, 16.0, 0.016)
    e = bench.impact_errors(t10, y10, t1, y1)
    assert e["impact_torque_error_pct"] == pytest.approx(20.0, abs=0.5)
    assert e["impact_duration_error_pct"] < 10.0
    # an estimate half as high and twice as long: 50 % peak, ~100 % duration error
    t1, y1 = _half_sine(1000.0, 10.0, 0.032)
    e = bench.impact_errors(t10, y10, t1, y1)
    assert e["impact_torque_error_pct"] == pytest.approx(50.0, abs=0.5)
    assert e["impact_duration_error_pct"] == pytest.approx(100.0, abs=10.0)
    # a negative impact is measured on its own sign
    e = bench.impact_errors(t10, -y10, t1, -2.0 * y1)
    assert e["impact_torque_error_pct"] == pytest.approx(0.0, abs=0.5)


def test_constant_error_of_a_known_push() -> None:
    t = np.arange(0.0, 3.0, 1e-3)
    rng = np.random.default_rng(0)
    y = np.where((t > 0.4) & (t < 2.4), 9.5, 0.0) + 0.2 * rng.standard_normal(t.size)
    assert bench.constant_error(t, y, 10.0, 0.65, 2.15) == pytest.approx(5.0, abs=0.3)
    with pytest.raises(ValueError):
        bench.constant_error(t, y, 10.0, 5.0, 6.0)


def test_tick_mean_of_a_one_sample_spike() -> None:
    """A 20 N m spike lasting one 0.1 ms sample is 2 N m to a sensor averaging each 1 ms tick."""
    y = np.zeros(40)
    y[13] = 20.0
    tm = bench.tick_mean(y, 10)
    assert tm.tolist() == [0.0, 2.0, 0.0, 0.0]


def _m(**over: float) -> dict:
    good = {"impact_duration_error_pct": 10.0, "position_error_pct": 0.1,
            "impact_torque_error_pct": 3.0, "device_impact_torque_error_pct": 3.0,
            "constant_torque_error_pct": 1.0, "detection_delay_s": 0.005}
    good.update(over)
    return {k: {"mean": v, "worst": v, "median_mismatch": v, "worst_mismatch": v}
            for k, v in good.items()}


def test_pick_best_counts_bars_then_normalised_sum() -> None:
    good, worse = _m(), _m(impact_torque_error_pct=4.9)
    bad = _m(detection_delay_s=math.nan, impact_torque_error_pct=0.1)
    assert bench.pick_best({"a": worse, "b": good}, bench.OUR_BAR) == "b"
    assert bench.pick_best({"a": bad, "b": worse}, bench.OUR_BAR) == "b"
    # the bar is judged on the worse of the worst phase and the median mismatched plant
    phase_miss = _m()
    phase_miss["impact_torque_error_pct"]["worst"] = 6.0
    assert not bench.meets(phase_miss, bench.OUR_BAR)["impact_torque_error_pct"]
    assert bench.meets(phase_miss, bench.TARGETS)["impact_torque_error_pct"]


def test_a_pre_contact_detection_is_a_miss_and_the_worst() -> None:
    early = _m(detection_delay_s=-0.002)
    assert not bench.meets(early, bench.OUR_BAR)["detection_delay_s"]
    assert bench.worst("detection_delay_s", [0.004, -0.002, 0.019]) == -0.002
    assert bench.worst("detection_delay_s", [0.004, math.nan, -0.002]) != 0.004
    s = bench.summary("detection_delay_s", [0.004, -0.001], [0.003, 0.005, -0.01])
    assert s["worst"] == -0.001 and s["worst_mismatch"] == -0.01
    assert s["median_mismatch"] == 0.005  # upper median: 0.003, 0.005, then the miss


@pytest.fixture(scope="module")
def reduced() -> dict:
    return bench.benchmark(("flex_kf",), short=True, phases=4, draws=2,
                           sensor_sets=("load_encoder",), workers=2)


def test_reduced_benchmark_shape_and_values(reduced: dict) -> None:
    assert set(reduced) >= {"results", "best", "floors", "targets", "bars"}
    res = reduced["results"]["load_encoder"]["flex_kf"]
    assert set(res) == set(bench.METRICS)
    for key, cell in res.items():
        assert set(cell) == {"mean", "worst", "median_mismatch", "worst_mismatch"}
        for v in cell.values():
            assert math.isfinite(v) and v >= 0.0, key
        assert cell["worst"] >= cell["mean"] - 1e-12, key
    assert reduced["best"] == {"load_encoder": "flex_kf"}
    floor = reduced["floors"]["load_encoder"]["flex_kf"]
    assert math.isfinite(floor) and floor > 0.0
    assert res["position_error_pct"]["worst"] < 1.0


def test_phase_sweep_moves_the_contact_within_a_tick(reduced: dict) -> None:
    """On the HIL truth, the first contact sample of the K free-hand runs falls at K
    different places in the loop tick, spread over it (0.1 ms internal samples, 10 a tick)."""
    det = reduced["detail"]["load_encoder"]["flex_kf"]
    pos = det["contact_sample_in_tick"]
    assert len(pos) == 4 and len(set(pos)) == 4
    steps = [(b - a) % 10 for a, b in itertools.pairwise(pos)]
    assert all(2 <= d <= 3 for d in steps)  # a quarter tick (2.5 samples) apart
    # and the tick-mean truth the estimate is judged on changes with it
    assert max(det["free_hand_true_peak_tick_nm"]) - min(det["free_hand_true_peak_tick_nm"]) > 1


PAIRS = [(ss, o) for ss in bench.SENSOR_SETS for o in bench.observers_for(ss, bench.OBSERVERS)]


@pytest.mark.parametrize("sset,kind", PAIRS)
def test_every_observer_gets_its_nominal_floor(sset: str, kind: str) -> None:
    """The benchmark's floors step sets every observer's floor on the nominal plant. hosm's
    built-in floor had been below its free-motion residual with the load encoder (17 N m at
    a reversal), so its reacting free motion flagged and ``bench accuracy`` refused to run."""
    floor = bench._floor_job((sset, kind))
    assert 0.0 < floor < 30.0


@pytest.mark.parametrize("sset,kind", PAIRS)
def test_no_built_in_floor_flags_the_nominal_free_motion(sset: str, kind: str) -> None:
    """An uncommissioned joint runs on the observers' built-in floors: none may flag the
    commissioning rule's free motion of the nominal plant (``calibrate_floors`` refuses a
    motion that flagged). hosm's 12 N m did with the load encoder, and in the demo it
    flagged the hand 0.6 s before the hand was there."""
    from drive.tools.commission.floors import calibrate_floors

    calibrate_floors(bench.bench_config(kind, sset), bench.bench_plant(sset), (kind,))


def test_the_plots_use_the_benchmarks_floors_and_the_figures_are_written(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``--out``'s plots calibrated every observer's floor again, on a reacting free motion:
    hosm's flagged, and the figures of the finished runs were lost with exit 2."""
    monkeypatch.setattr(bench, "_floor_job", lambda task: 20.0)
    out = tmp_path / "acc"
    argv = ["bench", "accuracy", "--observers", "hosm", "--short", "--phases", "1",
            "--draws", "1", "--workers", "1", "--json", "--out", str(out)]
    assert main(argv) == 0
    assert json.loads((out / "bench.json").read_text())["floors"]["load_encoder"] == {
        "hosm": 20.0}
    assert (out / "bench_hosm.png").stat().st_size > 0


def test_cli_rejects_unknown_observer(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "accuracy", "--observers", "nope"]) == 2
    assert "unknown" in capsys.readouterr().err
    for bad, why in ((["--phases", "0"], "must be in 1..64"), (["--draws", "0"], "must be >= 1"),
                     (["--workers", "0"], "must be >= 1")):
        assert main(["bench", "accuracy", *bad]) == 2
        assert why in capsys.readouterr().err


def test_a_spike_within_a_tick_is_seen_by_samples_as_by_its_split() -> None:
    """Why the free-hand peak cannot be judged exactly on the tick-mean truth: an impulse in
    the middle of a tick and two half impulses at the tick's start and end give a mass the
    same position at every sample instant (so every 1 kHz signal is the same), and
    ``sampled_truth`` sees them alike, while their tick-mean peaks are 2x apart."""
    sub, n = 10, 60
    mid, split = np.zeros(n * sub), np.zeros(n * sub)
    mid[30 * sub + sub // 2] = 1.0
    split[30 * sub] = split[31 * sub] = 0.5
    dt = 1.0 / sub

    def positions(f: np.ndarray) -> np.ndarray:  # a unit mass, exact integration
        v = np.cumsum(f)  # each impulse changes the speed at its instant
        return np.concatenate([[0.0], np.cumsum(v * dt)])[::sub]

    assert np.allclose(positions(mid), positions(split))
    assert np.allclose(bench.sampled_truth(mid, sub), bench.sampled_truth(split, sub))
    assert bench.tick_mean(mid, sub).max() == pytest.approx(2 * bench.tick_mean(split, sub).max())


def _clamp_run(flag_tick: int) -> bench.Run:
    """A clamp's truth at 10 kHz: a first-touch spike at sample 8607 that falls below 5 % of
    the later compression peak, then the compression; collision flagged at ``flag_tick``."""
    n, sub = 12000, 10
    truth = np.zeros(n)
    truth[8607:8612] = [21.8, 17.4, 13.8, 11.1, 9.0]
    truth[8612:8630] = 3.0  # below 5 % of the 118 N m peak below
    truth[8630:9600] = np.linspace(6.0, 118.0, 970)
    t = np.arange(n // sub) * 1e-3
    est = np.zeros(t.size)
    return bench.Run(t=t, est=est, collision=np.zeros(t.size), true_angle=np.zeros(t.size),
                     true_motor_torque=np.zeros(t.size), ref_pos=np.zeros(t.size),
                     t10k=np.arange(n) * 1e-4, truth=truth, substeps=sub,
                     first_collision_s=flag_tick * 1e-3, final_angle=0.0)


@pytest.mark.parametrize("tick, delay", [(862, 0.0013), (861, 0.0003), (860, -0.0007)])
def test_the_detection_delay_counts_from_the_first_touch(tick: int, delay: float) -> None:
    """Not from the impact's 5 % edge (here 2.3 ms after the touch): a detection 1.3 ms
    after the touch had read as one 1 ms before it, a false trigger."""
    r = _clamp_run(tick)
    assert bench.detection_delay(r, bench.contact_sample(r)) == pytest.approx(delay, abs=1e-9)
    assert bench.impact_metrics(r)["delay"] == pytest.approx(delay, abs=1e-9)
    assert bench.false_triggers([], [{"detection_delay_s": delay}]) == int(delay <= 0)


def test_a_flag_on_the_tick_whose_state_is_the_first_touch_is_before_contact() -> None:
    r = _clamp_run(0)
    r.truth[:] = 0.0
    r.truth[8610:8700] = 5.0  # the touch at the very sample tick 861 is sensed from
    r.first_collision_s = 0.861
    d = bench.detection_delay(r, bench.contact_sample(r))
    assert d == 0.0 and bench.badness("detection_delay_s", d) == math.inf


@pytest.mark.parametrize("plant, bound", [(None, (0.0, 0.0)),
                                          ({"motor": {"kt": 0.063}}, (5.0, 15.0)),
                                          ({"link": {"gravity": 9.81 * 1.1}}, (1.0, 5.0))])
def test_the_scale_bound_accounts_for_a_k_t_or_gravity_mismatch(plant: dict | None,
                                                                 bound: tuple) -> None:
    """A plant that differs from the model only in K_t or gravity: the push estimate is off
    by what the scale bound says (within 0.3 points), and the bound is 0 on the nominal."""
    r = bench.job(("push", "motor_only", "lpf_dob", plant, 0.0, True, {"lpf_dob": 0.6}))
    assert bound[0] <= r["scale_bound_pct"] <= bound[1]
    assert r["constant_torque_error_pct"] == pytest.approx(r["scale_bound_pct"], abs=0.3)


def test_an_interrupted_benchmark_reports_the_observers_whose_runs_all_finished(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Ctrl-C in flex_kf's runs, after lpf_dob's: lpf_dob's figures are those of a full run
    of lpf_dob alone, flex_kf is not reported, no best is named, and the exit is 130."""
    monkeypatch.setattr(bench, "_floor_job", lambda task: 1.0)  # floors are not the point
    args = ("--short", "--phases", "1", "--draws", "1", "--workers", "1", "--json")
    assert main(["bench", "accuracy", "--observers", "lpf_dob", *args]) == 0
    alone = json.loads(capsys.readouterr().out)
    real, calls = bench.job, []

    def job(task: tuple) -> dict:
        calls.append(task)
        if task[2] == "flex_kf":
            raise KeyboardInterrupt  # Ctrl-C in flex_kf's first run
        return real(task)

    monkeypatch.setattr(bench, "job", job)
    argv = ["bench", "accuracy", "--observers", "lpf_dob,flex_kf", *args]
    assert main(argv) == 130
    part = json.loads(capsys.readouterr().out)
    assert len(calls) == 11 and part["best"] == {}
    assert part["interrupted"] == "after 10 of 40 runs: figures for lpf_dob (load_encoder); no best"
    assert set(part["results"]["load_encoder"]) == {"lpf_dob"} and not part["results"]["motor_only"]
    assert part["results"]["load_encoder"]["lpf_dob"] == alone["results"]["load_encoder"]["lpf_dob"]
