"""N axes on one bus: the [[axis]] config, the loop over two drives, losing a node, records."""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drive.cli import main
from drive.record import AXIS_COLS, COLUMNS
from drive.scenario import hold
from drive.sim import run_in_process
from firmware_py.config import ControllerConfig, load_config, load_system
from firmware_py.errors import ConfigError
from firmware_py.step import make_controller
from firmware_py.tomlconf import replace as override
from hil.faults import parse
from hil.params import PlantParams

TWO = """\
[limits]
current = 9.0
[[axis]]
name = "shoulder"
node = 1
[axis.model]
[[axis]]
name = "elbow"
node = 2
[axis.model]
kt = 0.07
[axis.limits]
current = 8.0
"""


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_axis_tables_override_the_top_level_tables(tmp_path) -> None:
    s = load_system(_write(tmp_path, TWO))
    assert s.names == ("shoulder", "elbow")
    assert [c.loop.node_id for c in s.axes] == [1, 2]
    assert [c.limits.current for c in s.axes] == [9.0, 8.0]  # top level, then its own
    assert s.base.limits.current == 9.0 and s.opspace == {}
    one = load_system(_write(tmp_path, "[limits]\ncurrent = 7.0\n", "one.toml"))
    assert one.axes == (one.base,) and one.base == load_config(tmp_path / "one.toml")


@pytest.mark.parametrize(("text", "message"), [
    (TWO.replace("node = 2", "node = 1"), "axes 'shoulder' and 'elbow' both have node 1"),
    (TWO.replace("[axis.model]\nkt = 0.07\n", ""), "axis 'elbow' has no [axis.model]"),
    ("[controller]\nkind = \"opspace\"\n", "needs at least 2 [[axis]] tables"),
    (TWO.replace('name = "elbow"', 'name = "elbow"\nspeed = 3'),
     "axis 'elbow': unknown parameter 'speed'"),
    (TWO.replace("kt = 0.07", "kt = -1.0"), "axis 'elbow': model.kt must be > 0"),
    (TWO.replace("current = 8.0", "amps = 8.0"),
     "axis 'elbow': unknown parameter 'limits.amps'"),
])
def test_bad_axis_tables_are_one_line_and_exit_2(tmp_path, capsys, text, message) -> None:
    cfg = _write(tmp_path, text)
    assert main(["demo", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_one_joint_cannot_run_the_arm_controller() -> None:
    cfg = override(ControllerConfig(), {"controller": {"kind": "opspace"}})
    for arithmetic in ("float", "fixed"):
        with pytest.raises(ConfigError, match="'opspace' is the arm's controller"):
            make_controller(override(cfg, {"loop": {"arithmetic": arithmetic}}))


def test_two_axis_demo_in_process_is_clean_and_records_every_axis(tmp_path, capsys) -> None:
    cfg = _write(tmp_path, TWO)
    out = tmp_path / "o"
    assert main(["demo", "--config", str(cfg), "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["ticks"] == 5000 and report["missed_ticks"] == 0 and not report["faults"]
    assert set(report["axes"]) == {"shoulder", "elbow"}
    for name, node in (("shoulder", 1), ("elbow", 2)):
        a = report["axes"][name]
        assert a["drive"]["node"] == node and a["drive"]["state"] == "enabled"
        assert a["position_source"] == "hil_truth"
        assert abs(a["final_position_error_deg"]) < 0.3  # each joint holds 30 deg
        assert 2.0 <= a["collision_detected_s"] < 2.05  # and detects its own hand
        assert (out / f"plot_{name}.png").stat().st_size > 0
    header = (out / "signals.csv").read_text().splitlines()[0].split(",")
    assert header == ["tick", "t", *(f"{n}_{c}" for n in ("shoulder", "elbow")
                                     for c in AXIS_COLS)]
    d = np.genfromtxt(out / "signals.csv", delimiter=",", names=True)
    assert d.size == 5000
    for name in ("shoulder", "elbow"):  # every axis's truth reached its own columns
        assert np.isfinite(d[f"{name}_true_load_angle"]).all()
    # the bus log carries both drives' set points (node 1: 0x022, node 2: 0x042)
    log = (out / "bus.log").read_text()
    assert log.count(" 022#") == log.count(" 042#") == 5000
    assert "axis elbow" in capsys.readouterr().out


def test_a_single_axis_config_keeps_todays_columns(tmp_path) -> None:
    run_in_process(PlantParams(), ControllerConfig(), hold(0.05, 1.0), tmp_path)
    assert (tmp_path / "signals.csv").read_text().splitlines()[0].split(",") == list(COLUMNS)


@pytest.mark.parametrize("lost", [1, 2])
def test_losing_either_node_faults_both_within_10_ms(tmp_path, lost) -> None:
    """Node ``lost`` goes silent at 1.0 s (its emulation is killed): the loop names that
    axis, and both drives have torque off within 10 ms."""
    system = load_system(_write(tmp_path, TWO))
    plant = replace(PlantParams(), faults=(parse(f"kill_hil@1.0,node={lost}"),))
    r = run_in_process(plant, system, hold(1.5, 10.0))
    kill = 1000
    first = r.loop.faults[0]
    assert first.axis == system.names[lost - 1] and "feedback lost" in first.reason
    assert 0 <= first.tick - kill <= 10
    for d in r.hil.drives:
        assert d.status.state == 0  # disabled by the controller
        assert kill <= d.torque_off_tick <= kill + 10, d.node_id


def test_a_fault_on_one_axis_takes_torque_off_every_axis(tmp_path) -> None:
    system = load_system(_write(tmp_path, TWO))
    plant = replace(PlantParams(), faults=(parse("drive_fault@0.5,node=2"),))
    r = run_in_process(plant, system, hold(1.0, 10.0))
    assert r.loop.faults[0].axis == "elbow"
    on = [d.torque_off_tick for d in r.hil.drives]
    assert all(500 <= t <= 502 for t in on), on


def test_two_drives_on_one_node_are_refused_by_the_hil() -> None:
    from drive.bus import virtual_pair
    from hil.server import HilDrive, HilGroup

    a, b = virtual_pair()
    try:
        with pytest.raises(ConfigError, match="distinct drive nodes"):
            HilGroup(b, [HilDrive(b, PlantParams(), 1), HilDrive(b, PlantParams(), 1)])
    finally:
        a.shutdown()
        b.shutdown()


def test_two_axis_demo_across_processes_is_the_in_process_run(tmp_path, netns) -> None:
    from drive.tools.bench.loop import BUS

    cfg = _write(tmp_path, TWO)
    done = subprocess.run(netns.cmd("demo", *BUS, "--config", str(cfg), "--out",
                                 str(tmp_path / "xp")),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    report = json.loads((tmp_path / "xp" / "report.json").read_text())
    assert "separate process" in report["clock"] and report["ticks"] == 5000
    assert main(["demo", "--config", str(cfg), "--out", str(tmp_path / "ip")]) == 0
    assert (tmp_path / "xp" / "signals.csv").read_bytes() == (
        tmp_path / "ip" / "signals.csv").read_bytes()


def test_losing_a_node_across_processes_faults_both(tmp_path, netns) -> None:
    """Real time, two processes (SCHED_FIFO where allowed): node 2's emulation goes silent
    0.3 s in. Both drives have torque off within 10 ms of it; or, when this machine's load
    faulted the run earlier, both went off at that fault (by the controller's disable or each
    drive's own watchdog): a faulted run, never a silent one."""
    from drive.tools.bench.loop import BUS

    cfg = _write(tmp_path, TWO)
    rt = ("--rt-priority", "50")
    hil = subprocess.Popen(netns.cmd("hil", *BUS, "--nodes", "1,2", "--realtime",
                                  "--duration", "1.5", "--start-timeout", "60",
                                  "--inject", "kill_hil@0.3,node=2", *rt),
                           stderr=subprocess.PIPE, text=True)
    ctl = subprocess.run(netns.cmd("run", *BUS, "--config", str(cfg), "--position", "10",
                                "--duration", "1.0", "--start-timeout", "60", "--out",
                                str(tmp_path / "o"), *rt),
                         capture_output=True, text=True, timeout=120)
    err = hil.communicate(timeout=60)[1]
    assert "Traceback" not in ctl.stderr + err, ctl.stderr + err
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert ctl.returncode == 3 and report["faults"]  # the loss is a fault, always
    nodes = json.loads(err.strip().splitlines()[-1])["nodes"]
    off = [nodes[n]["torque_off_tick"] for n in ("1", "2")]
    kill = 300
    if off[0] >= kill:
        assert report["faults"][0]["axis"] == "elbow"
        assert all(kill <= t <= kill + 10 for t in off), off
    else:  # a fault before the kill (late set points under load) took both off
        assert all(t >= 0 for t in off), off
    assert math.isfinite(report["wall_s"])


def test_bus_load_of_two_axes_against_a_hand_count() -> None:
    from drive.profiles import for_profile, make_profile
    from drive.protocol import bus_load

    def profiles(name: str, n: int) -> list:
        base = override(ControllerConfig(), {"drive": {"profile": name}})
        return [make_profile(for_profile(override(base, {"loop": {"node_id": k}})))
                for k in range(1, n + 1)]

    # MIT, per axis and tick: an 8-byte command and a 7-byte reply. A classic 11-bit frame:
    # SOF 1 + ID 11 + RTR, IDE, r0 3 + DLC 4 + data + CRC 15 + delimiters, ACK 3 + EOF 7 +
    # IFS 3 = 47 + 8 n bits, plus worst-case stuffing of the 34 + 8 n stuffed bits, one per 4
    command, reply = 47 + 64 + 97 // 4, 47 + 56 + 89 // 4
    assert (command, reply) == (135, 125)
    mit = profiles("mit", 2)
    at_2k = bus_load(mit, 2000.0)
    assert at_2k["total_pct"] == pytest.approx(100.0 * 2 * (135 + 125) * 2000 / 1e6)
    assert at_2k["total_pct"] == pytest.approx(104.0) and not at_2k["fits"]
    assert bus_load(mit, 1000.0)["fits"] and bus_load(mit[:1], 2000.0)["fits"]
    # jointsense: two axes fit at 1 kHz (74 %), not at 2 kHz; the HIL's truth frames (two
    # 8-byte frames per axis and tick) would add 54 % on a HIL bus
    js = bus_load(profiles("jointsense", 2), 1000.0, hil_truth=True)
    assert js["hil_truth_pct"] == pytest.approx(54.0)
    # 73.97 % before the 5-byte Sync at 10 Hz per axis: 47 + 40 + 73 // 4 = 105 bits each
    assert js["total_pct"] - js["hil_truth_pct"] == pytest.approx(73.97 + 2 * 105 * 10 / 1e4)
    assert not bus_load(profiles("jointsense", 2), 2000.0)["fits"]
    assert [a["node"] for a in js["axes"]] == [1, 2]


@pytest.mark.parametrize("command", ["demo", "run"])
def test_an_arm_config_needs_the_arm_scenario(tmp_path, capsys, command) -> None:
    cfg = _write(tmp_path, '[controller]\nkind = "opspace"\n' + TWO)
    extra = ["-i", "virtual"] if command == "run" else []
    assert main([command, *extra, "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'opspace'" in err[0], err


def test_two_mit_actuators_share_the_reply_id(tmp_path) -> None:
    """MIT actuators all answer on the host's ID, naming themselves in the payload: two
    axes on it are one bus, each decoding its own replies."""
    cfg = _write(tmp_path, TWO.replace("[[axis]]", '[[axis]]\nprofile = "mit"', 1))
    system = load_system(cfg)
    assert [c.drive.profile for c in system.axes] == ["mit", "jointsense"]
    out = tmp_path / "o"
    assert main(["demo", "--config", str(cfg), "--drive", "mit", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert [a["drive"]["profile"] for a in report["axes"].values()] == ["mit", "mit"]
    assert all(abs(a["final_position_error_deg"]) < 0.3 for a in report["axes"].values())
