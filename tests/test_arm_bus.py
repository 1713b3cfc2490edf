"""The seed 003 arm (rdht2) on the bus: two nodes, the operational-space controller, the HIL
arm, in and across processes; losing a node; bad arm configs."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from drive.cli import main
from drive.scenario import arm_demo
from drive.sim import run_in_process
from firmware_py.config import system_from_mapping
from firmware_py.tomlconf import dumps
from hil.faults import parse
from hil.presets import arm_preset
from hil.server import arm_group


def _short() -> object:
    """The arm demo cut to its first second (enable, the start of the circle)."""
    return replace(arm_demo(), duration_s=1.0)


def test_arm_demo_in_process_is_clean_on_both_nodes(tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert main(["demo", "--preset", "rdht2", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["ticks"] == round(1000 * arm_demo().duration_s)
    assert report["missed_ticks"] == 0 and not report["faults"]
    assert [a["drive"]["node"] for a in report["axes"].values()] == [1, 2]
    assert all(a["drive"]["state"] == "enabled" for a in report["axes"].values())
    arm = report["arm"]
    assert arm["error_to_reference_mm"] is not None and arm["sigma_min_m"] > 0
    d = np.genfromtxt(out / "signals.csv", delimiter=",", names=True)
    push = np.hypot(d["true_fx"], d["true_fy"])  # the HIL's force reached the record
    assert push.max() == pytest.approx(np.hypot(3.0, 5.2), rel=1e-6)
    assert np.isfinite(d["fx_hat"]).all() and np.isfinite(d["px"]).all()
    assert "end effector" in capsys.readouterr().out


def test_losing_either_arm_node_faults_both_within_10_ms() -> None:
    pr = arm_preset("rdht2")
    system = system_from_mapping(pr.config)
    nodes = [c.loop.node_id for c in system.axes]
    for lost in nodes:
        params = pr.arm_params()
        joints = tuple(replace(p, faults=(parse(f"kill_hil@0.5,node={lost}"),))
                       for p in params.joints)
        params = replace(params, joints=joints)
        r = run_in_process(params.joints, system, _short(),
                           hil=lambda bus, p=params: arm_group(bus, p, nodes))
        first = r.loop.faults[0]
        assert first.axis == system.names[lost - 1] and "feedback lost" in first.reason
        assert 0 <= first.tick - 500 <= 10
        assert all(500 <= d.torque_off_tick <= 510 for d in r.hil.drives)


@pytest.mark.parametrize(("change", "message"), [
    (lambda c: c["opspace"].update(k_e=[[120.0, 0.0], [0.0, -5.0]]), "k_e"),
    (lambda c: c["axis"][1].update(node=1), "both have node 1"),
    (lambda c: c["axis"][1].pop("model"), "axis 'elbow' has no [axis.model]"),
])
def test_bad_arm_configs_are_one_line_and_exit_2(tmp_path, capsys, change, message) -> None:
    import copy

    config = copy.deepcopy(arm_preset("rdht2").config)
    change(config)
    path = tmp_path / "arm.toml"
    path.write_text(dumps(config))
    assert main(["demo", "--preset", "rdht2", "--config", str(path), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_arm_demo_across_processes_is_the_in_process_run(tmp_path, monkeypatch, netns) -> None:
    """The controller and ``jointsense hil --arm`` as two processes in a namespace, lockstep:
    the same run as in-process, bit for bit (but the arm's force truth, which only the
    in-process HIL hands to the record)."""
    import drive.cli.demo as demo
    from drive.tools.bench.loop import BUS

    script = (f"import dataclasses\nimport drive.cli.demo as d\nfrom drive.cli import main"
              f"\nfrom drive.scenario import arm_demo\nd.arm_demo = lambda: "
              f"dataclasses.replace(arm_demo(), duration_s=1.0)\nraise SystemExit(main("
              f"['demo', '--preset', 'rdht2', *{list(BUS)!r}, '--out', "
              f"{str(tmp_path / 'xp')!r}]))\n")
    done = subprocess.run(["ip", "netns", "exec", netns.name, sys.executable, "-c", script],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    report = json.loads((tmp_path / "xp" / "report.json").read_text())
    assert "separate process" in report["clock"] and report["ticks"] == 1000
    monkeypatch.setattr(demo, "arm_demo", _short)
    assert main(["demo", "--preset", "rdht2", "--out", str(tmp_path / "ip")]) == 0
    xp = np.genfromtxt(tmp_path / "xp" / "signals.csv", delimiter=",", names=True)
    ip = np.genfromtxt(tmp_path / "ip" / "signals.csv", delimiter=",", names=True)
    assert xp.dtype.names == ip.dtype.names
    for c in xp.dtype.names:
        if c not in ("true_fx", "true_fy"):
            assert np.array_equal(xp[c], ip[c], equal_nan=True), c


def test_run_holds_the_arm_at_a_point_against_a_hil_process(tmp_path, netns) -> None:
    """``jointsense run --xy`` drives the arm (controller.kind = 'opspace') against
    ``jointsense hil --preset rdht2`` in another process, lockstep: the end effector goes
    3 cm from its start pose to the point and holds it there, with no missed tick."""
    import math
    import signal

    from drive.tools.bench.loop import BUS
    from firmware_py.arm import fk

    pr = arm_preset("rdht2")
    cfg = tmp_path / "arm.toml"
    cfg.write_text(dumps(pr.config))
    x0, y0 = fk(pr.geometry, tuple(math.radians(d) for d in pr.initial_deg))
    target = (x0 - 0.03, y0)
    hil = subprocess.Popen(netns.cmd("hil", *BUS, "--preset", "rdht2", "--start-timeout", "60"),
                           stderr=subprocess.PIPE, text=True)  # no duration: until SIGINT
    try:
        done = subprocess.run(netns.cmd("run", *BUS, "--lockstep", "--config", str(cfg),
                                        "--xy", repr(target[0]), repr(target[1]),
                                        "--duration", "1.5", "--start-timeout", "60",
                                        "--out", str(tmp_path / "o")),
                              capture_output=True, text=True, timeout=300)
    finally:
        hil.send_signal(signal.SIGINT)
        _, err = hil.communicate(timeout=60)
    assert "Traceback" not in done.stderr + err, done.stderr + err
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert done.returncode == 0, report["result_text"]
    assert report["ticks"] == 1500 and report["missed_ticks"] == 0
    end = report["arm"]["end_effector_m"]
    assert math.dist(end, target) < 2e-3, (end, target)  # from 30 mm away
    assert math.dist(report["arm"]["setpoint_m"], target) < 1e-12


@pytest.mark.parametrize(("flags", "message"), [
    ([], "give --xy X Y (m)"),
    (["--xy", "1.0", "1.0"], "--xy 1 1: this arm reaches 0.01 to 0.63 m from its base"),
    (["--xy", "nan", "0.3"], "this arm reaches"),
    (["--xy", "0.0", "0.0"], "this arm reaches"),  # the base: refused, not moved to r_min
    (["--xy", "0.2", "0.3", "--scenario", "demo"], "give one of them"),
    (["--position", "10"], "--position is a joint's angle"),
])
def test_bad_arm_set_points_for_run_are_one_line(tmp_path, capsys, flags, message) -> None:
    cfg = tmp_path / "arm.toml"
    cfg.write_text(dumps(arm_preset("rdht2").config))
    assert main(["run", "-i", "virtual", "-c", "arm", "--config", str(cfg), *flags,
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists()  # refused before anything ran


def test_a_joint_takes_no_cartesian_point(tmp_path, capsys) -> None:
    assert main(["run", "-i", "virtual", "--xy", "0.2", "0.3", "--out", str(tmp_path)]) == 2
    assert "--xy is an arm's end-effector point" in capsys.readouterr().err
