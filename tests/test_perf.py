"""The fast lockstep path: the in-process bus, binary-buffered records, lazy imports."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import can
import numpy as np
import pytest

from drive.bus import virtual_pair
from drive.loop import ControlLoop
from drive.record import COLUMNS
from drive.scenario import hold
from drive.sim import run_in_process


def test_the_pair_delivers_without_copying_the_payload_or_echoing() -> None:
    a, b = virtual_pair()
    try:
        sent = can.Message(arbitration_id=0x23, data=b"\x01\x02\x03", is_extended_id=False,
                           is_rx=False)
        a.send(sent)
        got = b.recv(timeout=0.0)
        assert got is not sent and got.data is sent.data  # a new header, the same payload
        assert got.is_rx and not sent.is_rx
        assert (got.arbitration_id, bytes(got.data), got.dlc) == (0x23, b"\x01\x02\x03", 3)
        assert a.recv(timeout=0.0) is None  # no echo to the sender
        assert b.recv(timeout=0.0) is None
        b.send(can.Message(arbitration_id=0x40, data=b"", is_extended_id=False))
        assert a.recv(timeout=1.0).arbitration_id == 0x40
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(sent)


def test_records_survive_a_fault_mid_block(plant, cfg, tmp_path, monkeypatch) -> None:
    original = ControlLoop._tick
    calls = {"n": 0}

    def faulty(self):
        calls["n"] += 1
        if calls["n"] == 1234:  # past two flushed blocks, in the middle of the third
            raise RuntimeError("drive exploded")
        original(self)

    monkeypatch.setattr(ControlLoop, "_tick", faulty)
    with pytest.raises(RuntimeError, match="exploded"):
        run_in_process(plant, cfg, hold(2.0, 10.0), tmp_path)
    lines = (tmp_path / "signals.csv").read_text().splitlines()
    assert lines[0].split(",") == list(COLUMNS)
    d = np.genfromtxt(tmp_path / "signals.csv", delimiter=",", names=True)
    assert d.size == 1233 and np.array_equal(d["tick"], np.arange(1233))
    row = lines[-1].split(",")
    assert row[0] == "1232" and "." not in row[COLUMNS.index("cmd_mode")]  # ints as ints
    assert np.isfinite(d["true_load_angle"]).all()  # truth reached every row, the last too


def test_demo_imports_no_scipy_fits_nor_filters_nor_matplotlib_and_still_plots(tmp_path) -> None:
    """matplotlib is imported by the plot worker, forked before the run, never by the run."""
    code = textwrap.dedent(f"""
        import sys
        from drive.cli import main
        assert main(["demo", "--out", {str(tmp_path)!r}]) == 0
        print("LOADED", [m for m in ("scipy.signal", "scipy.stats", "scipy.optimize",
                                     "scipy.integrate", "matplotlib") if m in sys.modules])
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "LOADED []" in done.stdout
    assert (tmp_path / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_plots_are_drawn_here_when_the_worker_is_gone(plant, cfg, tmp_path) -> None:
    from drive.report import Plotter

    run_in_process(plant, cfg, hold(0.2, 10.0), tmp_path)
    job = (tmp_path / "signals.csv", tmp_path / "plot.png", cfg.model.ratio, "")
    with Plotter(ahead=True) as p:
        p._proc.kill()
        p.plot([job])
    assert (tmp_path / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_plot_worker_that_hangs_is_waited_for_a_bounded_time(plant, cfg, tmp_path,
                                                                monkeypatch, capsys) -> None:
    """The demo holds Ctrl-C while its plots are drawn: a worker that never answers must not
    hold the run for ever."""
    import os
    import signal

    from drive import report

    monkeypatch.setattr(report, "PLOT_WAIT_S", 0.2)
    run_in_process(plant, cfg, hold(0.2, 10.0), tmp_path)
    job = (tmp_path / "signals.csv", tmp_path / "plot.png", cfg.model.ratio, "")
    with report.Plotter(ahead=True) as p:
        os.kill(p._proc.pid, signal.SIGSTOP)  # alive, and silent
        assert p.plot([job]) == []
    assert not (tmp_path / "plot.png").exists()
    assert "the plot worker gave no answer in 0.2 s" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["bench", "loop", "--seconds", "nan"],
                                  ["bench", "loop", "--seconds", "0"],
                                  ["bench", "loop", "--rate", "0"],
                                  ["bench", "loop", "--repeats", "0"],
                                  ["bench", "fixedpoint", "--seeds", "0"],
                                  ["bench", "accuracy", "--phases", "0"],
                                  ["bench", "accuracy", "--phases", "65"],
                                  ["bench", "commission", "--accuracy-phases", "100000"],
                                  ["safety", "campaign", "--phases", "1000000"]])
def test_bench_flags_out_of_range_are_one_line_errors(argv, capsys) -> None:
    from drive.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err


_DIST = {"median": 1.0, "p99": 2.0, "max": 3.0, "n": 1}


def _stub_timings(monkeypatch, loop) -> None:
    """bench loop's step, plant and overhead timings as fixed figures (p99 2 us)."""
    monkeypatch.setattr(loop, "step_timing", lambda: {"none": _DIST})
    monkeypatch.setattr(loop, "plant_timing",
                        lambda: {"sticking": {**_DIST, "moving_pct": 0.0}})
    monkeypatch.setattr(loop, "overhead", lambda tmp: _DIST)


def test_bench_loop_json_has_the_issue_keys_and_says_why_it_skips(monkeypatch) -> None:
    from drive.tools.bench import loop

    _stub_timings(monkeypatch, loop)
    monkeypatch.setattr(loop, "rtf_in_process", lambda n: {"demo": 9.0, "campaign_case": 8.0,
                                                           "campaign_case_id": "c"})
    monkeypatch.setattr(loop, "netns_unavailable", lambda: "needs root for a network namespace")
    out = loop.run_all(1.0, None, 1)
    assert out["lockstep_rtf"]["in_process"] == 9.0 and out["lockstep_rtf"]["cross_process"] is None
    assert set(out["realtime"]) == {"1000", "2000"} and out["overhead_us"]["p99"] == 2.0
    assert set(out["bus_load"]) == {"jointsense", "odrive", "mit"}
    for load in out["bus_load"].values():  # per-tick frames double, the 10 Hz heartbeat does not
        assert 1.95 * load["1000"] < load["2000"] <= 2.0 * load["1000"]
    text = loop.format_table(out)
    assert "real time 1000 Hz: skipped (needs root for a network namespace)" in text


def test_an_interrupted_bench_loop_prints_the_sections_it_finished(monkeypatch, capsys) -> None:
    """Ctrl-C in the lockstep runs: the step and plant figures are printed, marked as
    interrupted, and the exit is 130."""
    from drive.cli import main
    from drive.tools.bench import loop

    _stub_timings(monkeypatch, loop)

    def ctrl_c(n: int) -> dict:
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "rtf_in_process", ctrl_c)
    assert main(["bench", "loop", "--json"]) == 130
    out = json.loads(capsys.readouterr().out)
    assert out["interrupted"] == "after step_us, plant_us, overhead_us"
    assert out["overhead_us"]["p99"] == 2.0 and "lockstep_rtf" not in out
    assert main(["bench", "loop"]) == 130
    text = capsys.readouterr().out
    assert text.startswith("INTERRUPTED after step_us") and "loop overhead" in text


def test_report_carries_the_late_tick_statistics(plant, cfg, capsys) -> None:
    from drive.report import print_report, summarise
    from drive.schedule import TickScheduler

    sc = hold(0.2, 5.0)
    r = run_in_process(plant, cfg, sc)
    t = {"now": 0.0}
    sched = TickScheduler(1e-3, clock=lambda: t["now"], sleep=lambda s: t.update(now=t["now"] + s),
                          spin_s=0.0)
    sched.start()
    for k in range(200):
        if k == 100:
            t["now"] += 2.5e-3  # one stall
        sched.wait()
    report = summarise(r.loop, sc, r.wall_s, 0, "x", "real time", timing=sched.stats())
    late = report["late_ticks"]
    assert late["ticks"] == 200 and late["missed"] == 1 and late["on_time_pct"] < 100.0
    print_report(report)
    assert "tick timing" in capsys.readouterr().out
    assert summarise(r.loop, sc, r.wall_s, 0, "x", "lockstep")["late_ticks"] is None
    # a real-time run that faulted within the HIL's warm-up timed no tick: its figures are
    # null, and the summary shows them as "-" (it raised a TypeError, exit 1)
    untimed = summarise(r.loop, sc, r.wall_s, 0, "x", "real time",
                        timing=TickScheduler(1e-3).stats())
    assert untimed["late_ticks"]["on_time_pct"] is None
    print_report(untimed)
    assert "tick timing     - % on time, late p50 - us" in capsys.readouterr().out


def test_bench_step_runs_and_prints_every_figure(capsys) -> None:
    """The codec timing had encoded a Feedback with signals the frame no longer has."""
    import json

    from drive.cli import main

    assert main(["bench", "step", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["step"]) >= {"lpf_dob", "medob", "hosm", "flex_kf"}
    assert all(r["us_per_tick_bridging_4_lost"] > 0 for r in out["step"].values())
    assert 0 < out["codec"]["feedback_decode_us"] < out["budget_us_per_tick"]
    assert out["loop"]["realtime_factor_median"] > 0
    assert set(out["bus_load"]) == {"jointsense", "odrive", "mit"}
