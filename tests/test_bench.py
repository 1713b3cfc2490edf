"""The accuracy benchmark: metric functions on known signals, and a reduced run."""

from __future__ import annotations

import math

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


def test_band_limit_keeps_slow_and_cuts_fast() -> None:
    t = np.arange(0.0, 1.0, 1e-4)
    slow = np.sin(2 * np.pi * 5.0 * t)
    fast = np.sin(2 * np.pi * 2000.0 * t)
    bl = bench.band_limit(slow + fast)
    assert bl.size == t.size // 10
    assert np.max(np.abs(bl[10:-10] - slow[::10][10:-10])) < 0.01


def test_pick_best_counts_bars_then_normalised_sum() -> None:
    good = {"impact_duration_error_pct": 10.0, "position_error_pct": 0.1,
            "impact_torque_error_pct": 3.0, "constant_torque_error_pct": 1.0,
            "detection_delay_s": 0.005}
    worse = {**good, "impact_torque_error_pct": 4.9}
    bad = {**good, "detection_delay_s": math.nan, "impact_torque_error_pct": 0.1}
    assert bench.pick_best({"a": worse, "b": good}) == "b"
    assert bench.pick_best({"a": bad, "b": worse}) == "b"


@pytest.fixture(scope="module")
def reduced() -> dict:
    return bench.strip_runs(bench.benchmark(("lpf_dob", "flex_kf"), short=True))


def test_reduced_benchmark_shape_and_values(reduced: dict) -> None:
    assert set(reduced) >= {"observers", "targets", "best"}
    assert set(reduced["observers"]) == {"lpf_dob", "flex_kf"}
    assert reduced["best"] in reduced["observers"]
    assert reduced["targets"] == bench.TARGETS
    for res in reduced["observers"].values():
        for obj in (res, res["band_limited"]):
            for k in bench.METRICS:
                assert math.isfinite(obj[k]), k
                assert obj[k] >= 0.0, k
        assert res["position_error_pct"] < 1.0


def test_twist_aware_observer_beats_lpf_dob_on_impact_peak(reduced: dict) -> None:
    obs = reduced["observers"]
    assert (obs["flex_kf"]["impact_torque_error_pct"]
            < obs["lpf_dob"]["impact_torque_error_pct"])


def test_cli_rejects_unknown_observer(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "accuracy", "--observers", "nope"]) == 2
    assert "unknown" in capsys.readouterr().err
