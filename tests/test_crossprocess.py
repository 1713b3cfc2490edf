"""End to end: the HIL as a separate process on a bus shared between processes.

Here that bus is python-can's ``udp_multicast`` inside a loopback-only network namespace made
for the test (multicast never leaves it, and the bus is opened with hop_limit=0); where the
kernel has vcan, socketcan on vcan0 is used as well. Under CI a missing namespace or vcan
capability fails the test instead of skipping it."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from drive.bus import MULTICAST_CHANNEL


def _on_bus(request: pytest.FixtureRequest, command: str, *args: str) -> list[str]:
    """A jointsense command on a bus between processes: socketcan on vcan0 where the kernel
    has it, else udp_multicast in a namespace made for the test (``netns``)."""
    if Path("/sys/class/net/vcan0").exists():
        return [sys.executable, "-m", "drive.cli", command, "-i", "socketcan", "-c", "vcan0",
                *args]
    return request.getfixturevalue("netns").cmd(command, "-i", "udp_multicast", "-c",
                                                MULTICAST_CHANNEL, *args)


def _demo_code(request: pytest.FixtureRequest, out: Path, *extra: str) -> tuple[int, dict]:
    """The demo with its HIL in a separate process (``_on_bus``). (exit code, report)"""
    done = subprocess.run(_on_bus(request, "demo", "--out", str(out), *extra),
                          capture_output=True, text=True, timeout=300)
    assert "Traceback" not in done.stderr, done.stderr
    assert (out / "report.json").exists(), done.stderr
    return done.returncode, json.loads((out / "report.json").read_text())


def _demo(request: pytest.FixtureRequest, out: Path, *extra: str) -> dict:
    """A lockstep demo across processes, which must be clean."""
    code, report = _demo_code(request, out, *extra)
    assert code == 0, report.get("result_text")
    return report


def test_demo_with_the_hil_in_another_process(tmp_path, request) -> None:
    report = _demo(request, tmp_path / "xp")
    assert report["bus"] in (f"udp_multicast:{MULTICAST_CHANNEL}", "socketcan:vcan0")
    assert "separate process" in report["clock"]
    assert report["ticks"] == 5000
    assert abs(report["final_position_error_deg"]) < 0.3  # within 1 % of the 30 deg move
    assert report["peak_contact_force_n"] > 10.0
    # lockstep across processes is the same run as in-process, bit for bit
    from drive.cli import main

    assert main(["demo", "--out", str(tmp_path / "ip")]) == 0
    assert (tmp_path / "xp" / "signals.csv").read_bytes() == (
        tmp_path / "ip" / "signals.csv").read_bytes()


def test_demo_in_real_time_across_processes(tmp_path, request) -> None:
    """Wall-clock ticks: the run holds the link, or, when this machine's load starves a
    process past the 5 ms feedback timeout or the drive's watchdog, it ends as a faulted run
    with its reason, its records and a non-zero exit: never a silent success."""
    out = tmp_path / "rt"
    code, report = _demo_code(request, out, "--realtime")
    assert report["clock"].startswith("real time")
    rows = (out / "signals.csv").read_text().count("\n") - 1
    assert rows == report["ticks"] and report["exit_code"] == code
    if report["result"] == "clean":
        # every drive tick is stepped or counted lost (late frames under load)
        assert code == 0 and 4000 < report["ticks"] <= 5000 and report["wall_s"] > 4.5
        assert abs(report["final_position_error_deg"]) < 0.3
        late = report["late_ticks"]  # the HIL's own tick timing (TickScheduler)
        from drive.cli.demo import REALTIME_TAIL_S
        from drive.schedule import WARMUP_TICKS

        # the HIL's own wall-clock ticks: the demo and the tail it runs past the controller,
        # less the lockstep warm-up before the clock starts
        assert late["ticks"] == 5000 + round(1000 * REALTIME_TAIL_S) - WARMUP_TICKS
        assert 0.0 <= late["on_time_pct"] <= 100.0
        assert late["late_max_us"] >= late["late_p99_us"] >= late["late_p50_us"] >= 0.0
    else:
        assert code in (3, 4) and report["result"] in ("faulted", "watchdog")
        assert report["faults"] or report["watchdog_trips"]


def test_host_sessions_one_after_another_on_one_drive(tmp_path, request) -> None:
    """One real-time HIL, three controller processes in turn (as commissioning runs one per
    step): each counts its control frames from 1, and the drive takes each new session's
    opening once the last has ended, refusing none of their control frames. The runs are
    clean, or end on a fault this machine's load caused (late set points refused, feedback
    lost), never on a drive left disabled."""
    hil = subprocess.Popen(_on_bus(request, "hil", "--realtime", "--duration", "60",
                                   "--start-timeout", "60"),
                           stderr=subprocess.PIPE, text=True)
    try:
        reports = []
        for k in range(3):
            out = tmp_path / f"run{k}"
            done = subprocess.run(_on_bus(request, "run", "--duration", "0.5",
                                          "--start-timeout", "30", "--out", str(out)),
                                  capture_output=True, text=True, timeout=120)
            assert "Traceback" not in done.stderr, done.stderr
            reports.append(json.loads((out / "report.json").read_text()))
    finally:
        hil.send_signal(signal.SIGINT)
        _, err = hil.communicate(timeout=30)
    assert "Traceback" not in err, err
    assert json.loads(err.strip().splitlines()[-1])["refused_control"] == 0
    for r in reports:  # refused, a later run's drive stays disabled and the run faults so
        assert r["ticks"] > 0 and not any("is disabled" in f["reason"] for f in r["faults"]), r
        if r["result"] == "clean":
            assert r["drive"]["state"] == "enabled", r


@pytest.mark.parametrize("profile", ["jointsense", "odrive", "mit"])
def test_a_lockstep_hil_serves_sessions_one_after_another(tmp_path, request, profile) -> None:
    """A lockstep HIL, three lockstep controller processes in turn: after each goodbye the
    drive ticks on the wall clock until the next hello, then waits for every set point again.
    Each run is clean; what the running HIL sent before a hello is logged, not answered."""
    drive = ["--drive", profile]
    hil = subprocess.Popen(_on_bus(request, "hil", *drive, "--start-timeout", "60"),
                           stderr=subprocess.PIPE, text=True)  # no duration: until SIGINT
    try:
        reports = []
        for k in range(3):
            out = tmp_path / f"run{k}"
            done = subprocess.run(_on_bus(request, "run", *drive, "--lockstep", "--duration",
                                          "0.5", "--start-timeout", "30", "--out", str(out)),
                                  capture_output=True, text=True, timeout=120)
            assert "Traceback" not in done.stderr, done.stderr
            report = json.loads((out / "report.json").read_text())
            assert done.returncode == 0, report["result_text"]
            reports.append(report)
    finally:
        hil.send_signal(signal.SIGINT)
        _, err = hil.communicate(timeout=30)
    assert "Traceback" not in err, err
    stats = json.loads(err.strip().splitlines()[-1])
    assert stats["refused_control"] == 0 and stats["watchdog_trips"] == 0
    assert stats["bad_frames"] == 0
    assert stats["wall_clock_ticks"] > 0
    assert reports[0]["frames_before_hello"] == 0  # the lockstep start waits for the hello
    for r in reports:
        assert r["ticks"] == 500 and r["drive"]["state"] == "enabled", r
    assert all(r["frames_before_hello"] > 0 for r in reports[1:])
    # a later run's hello comes within a wall-clock tick whose feedback went out with the
    # stage off: that tick expects no set point, and every lockstep tick waits for its own,
    # so no enabled tick goes without one (on a loaded machine 1 to 3 a session had, before
    # a tick enabled after its feedback stopped counting as missed)
    assert stats["uncommanded"] == 0 and stats["missed"] == 0
    assert all(r["missed_ticks"] == 0 for r in reports), [r["missed_ticks"] for r in reports]


@pytest.mark.parametrize("drive", [("odrive", "0.5"), ("odrive", "0.6"), ("mit", None)])
def test_demo_on_each_drive_profile_across_processes(tmp_path, request, drive) -> None:
    """The HIL emulates the bought drive; the controller reaches 30 deg and detects the hand,
    and the run is the in-process run bit for bit."""
    profile, fw = drive
    flags = ["--drive", profile, *(["--firmware", fw] if fw else [])]
    report = _demo(request, tmp_path / "xp", *flags)
    assert report["drive"]["profile"] == profile and report["drive"]["errors"] == 0
    assert abs(report["final_position_error_deg"]) < 0.3
    assert report["collision_detected_s"] is not None
    assert 2.0 <= report["collision_detected_s"] < 2.05
    from drive.cli import main

    assert main(["demo", "--out", str(tmp_path / "ip"), *flags]) == 0
    assert (tmp_path / "xp" / "signals.csv").read_bytes() == (
        tmp_path / "ip" / "signals.csv").read_bytes()


@pytest.mark.parametrize("kind", ["kill_hil", "kill_controller", "foreign_datagram"])
def test_killed_peers_and_foreign_datagrams_across_processes(kind, netns_available) -> None:
    """Two processes in real time in a namespace: a killed HIL faults the controller (loss),
    a killed controller has the drive's torque off within its 20 ms watchdog, and a foreign
    UDP datagram on the bus port crashes neither process."""
    from drive.tools.bench.faults import _passes, crossprocess_case

    rec = crossprocess_case(kind)
    assert not rec["crashed"] and rec["records_complete"], rec
    assert rec["detected"] and _passes(rec), rec
    if kind == "kill_hil":  # faulted (by the loss, or earlier by this machine's load)
        assert rec["exit_code"] == 3 and rec["fault"]
    if kind == "kill_controller":
        assert rec["safe_state_s"] <= 0.020
