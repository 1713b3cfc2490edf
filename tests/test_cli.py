"""Bad input gets one clear line on stderr and exit status 2, never a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest


def _run(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "drive.cli", *args], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


@pytest.mark.parametrize(("args", "message"), [
    (("demo", "-c", "can0"), "a channel was given without an interface"),
    (("demo", "-i", "socketcan", "-c", "nonexistent0"), "cannot open bus socketcan:nonexistent0"),
    (("run",), "name a bus"),
    (("hil",), "name a bus"),
    (("demo", "--plant", "/nonexistent/plant.toml"), "no such file"),
    (("hil", "-i", "virtual", "--duration", "-1"), "--duration must be a finite number of"),
    (("hil", "-i", "virtual", "--duration", "nan"), "--duration must be a finite number of"),
    (("hil", "-i", "virtual", "--start-timeout", "inf"), "--start-timeout must be a finite"),
    (("run", "-i", "virtual", "--duration", "0"), "--duration must be a finite number of"),
    (("run", "-i", "virtual", "--start-timeout", "601"), "seconds > 0 and <= 600"),
    (("hil", "-i", "virtual", "--start-timeout", "601"), "seconds > 0 and <= 600"),
    (("hil", "-i", "virtual", "--preset", "rdht2", "--hold-output"), "not an arm"),
    (("run", "-i", "virtual", "--duration=1e308"), "seconds > 0 and <= 1e+06"),
    (("hil", "-i", "virtual", "--duration=1e308"), "seconds > 0 and <= 1e+06"),
    (("drive", "enable", "-i", "virtual", "--timeout=1e308"), "seconds > 0 and <= 600"),
    (("drive", "probe", "-i", "virtual", "--seconds=1e308"), "seconds > 0 and <= 1e+06"),
    (("demo", "--out", "/proc/self"), "cannot write in output folder /proc/self"),
    (("drive", "monitor", "--log", "/nonexistent.log"), "--log /nonexistent.log: no such file"),
    (("hil", "-i", "virtual", "--nodes="), "--nodes : expected node IDs separated by commas"),
    (("safety", "campaign", "--seed", "-1"), "--seed must be >= 0"),
    (("bench", "accuracy", "--seed", "-1"), "--seed must be >= 0"),
    (("bench", "commission", "--seed", "-1"), "--seed must be >= 0"),
    (("safety", "campaign", "--scheduler", "nan"), "cannot reach the Dask scheduler at nan"),
    (("bench", "commission", "--scheduler", " "), "needs the Dask scheduler's address"),
    (("bench", "commission", "--keep", "/proc/self"), "cannot write in output folder /proc/self"),
])
def test_bad_input_is_one_line_and_exit_2(args, message, tmp_path) -> None:
    done = _run(*args, cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], done.stderr
    assert "Traceback" not in done.stderr


def test_bad_parameter_files_name_the_key(tmp_path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[impedance]\nzeta = 1\n")
    done = _run("demo", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "unknown parameter 'impedance.zeta'" in done.stderr
    plant = tmp_path / "p.toml"
    plant.write_text("[link]\nmass = -1.0\n")
    done = _run("demo", "--plant", str(plant), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "link.mass must be in 0..1000 kg" in done.stderr
    assert "Traceback" not in done.stderr


def test_print_plant_round_trips_through_plant(tmp_path) -> None:
    done = _run("hil", "--print-plant")
    assert done.returncode == 0
    path = tmp_path / "plant.toml"
    path.write_text(done.stdout.replace("k_s = 10000.0", "k_s = 12000.0"))
    from hil.params import load_plant

    assert load_plant(path).gearbox.k_s == 12000.0


def test_a_current_limit_beyond_the_frame_range_is_refused(tmp_path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[limits]\ncurrent = 25.0\n")
    strong = tmp_path / "p.toml"
    strong.write_text("[motor]\ncurrent_limit = 30.0\n")  # the drive would take 25 A
    done = _run("demo", "--config", str(cfg), "--plant", str(strong), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "beyond the jointsense command frame's range" in done.stderr


def test_realtime_without_a_bus_is_refused(tmp_path) -> None:
    done = _run("demo", "--realtime", cwd=tmp_path)
    assert done.returncode == 2 and "--realtime needs a named bus" in done.stderr


def test_resume_with_a_damaged_csv_is_one_line(tmp_path) -> None:
    out = tmp_path / "o"
    done = _run("characterise", "stiction", "--reps", "1", "--out", str(out), "--no-plot")
    assert done.returncode == 0, done.stderr
    csv_path = out / "stiction.csv"
    lines = csv_path.read_text().splitlines()
    original = csv_path.read_text()
    lines[2] = "x" + lines[2]  # a segment number that is not a number
    csv_path.write_text("\n".join(lines) + "\n")
    done = _run("characterise", "stiction", "--resume", str(csv_path), "--no-plot")
    assert done.returncode == 2 and "line 3: damaged row (seg " in done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    cells = original.splitlines()[5].split(",")
    cells[4] = "nan"  # a motor angle the rig never logs
    csv_path.write_text("\n".join([*original.splitlines()[:5], ",".join(cells),
                                   *original.splitlines()[6:]]) + "\n")
    done = _run("characterise", "stiction", "--resume", str(csv_path), "--no-plot")
    assert done.returncode == 2 and "line 6: damaged row (motor_angle 'nan' is not a " \
        "finite number)" in done.stderr, done.stderr
    foreign = original.replace('"reps"', '"repeats"', 1)  # a plan of another shape
    csv_path.write_text(foreign)
    done = _run("characterise", "stiction", "--resume", str(csv_path), "--no-plot")
    assert done.returncode == 2 and "plan does not fit" in done.stderr
    assert csv_path.read_text() == foreign  # a refused resume leaves the file as it was


def test_friction_file_is_found_next_to_its_config(tmp_path) -> None:
    from firmware_py.config import load_config
    from firmware_py.friction import FrictionParams, feedforward_from_config, write_results

    (tmp_path / "cfg").mkdir()
    write_results(tmp_path / "cfg" / "friction.toml",
                  FrictionParams(model="coulomb_viscous", coulomb=0.02, viscous=1e-5), {})
    (tmp_path / "cfg" / "c.toml").write_text('[friction]\nfile = "friction.toml"\n')
    cfg = load_config(tmp_path / "cfg" / "c.toml")  # loaded from another working directory
    assert feedforward_from_config(cfg.friction).coulomb == 0.02


def test_a_binary_or_folder_config_is_one_line_and_a_bom_is_read(tmp_path) -> None:
    binary = tmp_path / "b.toml"
    binary.write_bytes(bytes([0x5B, 0xF7, 0x00, 0xFF]) * 50)
    for path, message in ((binary, "not a text file"), (tmp_path, "is a folder")):
        done = _run("safety", "limits", "--config", str(path))
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf[safety]\nspeed_margin = 0.8\n")
    done = _run("safety", "limits", "--config", str(bom))
    assert done.returncode == 0, done.stderr


def test_an_actuators_file_is_checked_key_by_key(tmp_path) -> None:
    from drive.profiles.mit import actuators
    from firmware_py.errors import ConfigError

    ranges = "p_max = 12.5\nv_max = 50.0\nt_max = 18.0\nkp_max = 500.0\nkd_max = 5.0\n"
    for body, message in ((ranges + "i_max = 40.0\nwraps = \"yes\"\n", "must be true or false"),
                          (ranges.replace("12.5", "true") + "i_max = 40.0\n", "must be a number"),
                          (ranges, "lacks i_max"), ("", "lacks p_max")):
        path = tmp_path / "a.toml"
        path.write_text("[mine]\n" + body)
        with pytest.raises(ConfigError, match=message):
            actuators(path)
    path.write_bytes(b"\xff\xfe[mine]")
    with pytest.raises(ConfigError, match=r"drive\.actuators_file .*not a text file"):
        actuators(path)


@pytest.mark.parametrize(("body", "message"), [
    ("[safety]\ncontact_radius = 1e300\n", "'safety.contact_radius' is out of range"),
    ("[safety]\ncontact_radius = 1e-300\n", "safety.contact_radius must be in 0.01..10 m"),
    ("[safety]\ncontact_area_cm2 = 1e-308\n", "safety.contact_area_cm2 must be in 0.01.."),
    ("[observer]\nbandwidth_hz = 1e-300\n", "observer.bandwidth_hz must be >= 0.01 Hz"),
    ("[observer]\nphase_current_n = 1000000000000\n", "observer.phase_current_n must be in"),
    ("[model]\nmotor_cpr = 100000000000000000\n", "'model.motor_cpr' is out of range"),
    ("[model]\nkt = 1" + "0" * 400 + "\n", "'model.kt' is out of range"),
    ("[model]\nj_m = 1e-12\n", "model.j_m must be in 1e-8..1"),
    ("[collision]\nthreshold = 1e308\n", "'collision.threshold' is out of range"),
    ("[collision]\nthreshold = 500.0\n", "no clamp would be detected"),
    ("[collision]\nrelease_s = 1e9\n", "collision.release_s must be in 0..60 s"),
    ("[friction]\ncoulomb = 0.8\n", "friction.coulomb 0.8 N m is not below the motor's"),
    ("[impedance]\na_d = 1e-308\n", "impedance.a_d must be in 1e-8..10"),
    ("[impedance]\nzeta_d = 1e6\n", "impedance.zeta_d must be in (0, 10]"),
    ("[trajectory]\nmax_speed = 1e-308\n", "trajectory.max_speed must be in 0.001..100"),
    ("[cogging]\namplitude = 5.0\n", "cogging.amplitude must be in [0, 1) N m"),
])
def test_config_values_no_joint_has_are_refused_when_loaded(tmp_path, body, message) -> None:
    """They passed the checks and then overflowed (contact_radius 1e300, a 1e-300 Hz
    bandwidth), ran on with a 98 % error (a 1e17-count encoder), faulted only once running
    (a_d 1e-308) or ran "clean" with detection off (a threshold no joint reaches)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(body)
    done = _run("safety", "limits", "--config", str(cfg))
    assert done.returncode == 2 and message in done.stderr, done.stderr
    done = _run("safety", "limits", "--payload", "inf")
    assert done.returncode == 2 and "'safety.payload' must be finite" in done.stderr


def test_files_that_are_no_parameter_file_are_refused_before_they_are_read(tmp_path) -> None:
    import os

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it would wait for a writer forever
    for path in ("/dev/zero", str(fifo)):
        done = _run("safety", "limits", "--config", path)
        assert done.returncode == 2 and "not a regular file" in done.stderr, done.stderr


@pytest.mark.parametrize(("args", "message"), [
    (("demo", "-i", "virtual"), "-i virtual is a bus within one process"),
    (("demo", "--cpus", "0,,1"), "not a list of CPU numbers"),
    (("demo", "--cpus", "1,1"), "not a list of distinct CPU numbers"),
    (("hil", "-i", "virtual", "--inject", "drop@1,node=99"), "node 99, which this HIL does not"),
    (("drive", "probe", "-i", "kvaser"), "cannot open bus kvaser:None: it needs a channel"),
    (("drive", "probe", "-i", "serial", "-c", "/nonexistent/tty"), "cannot open bus serial"),
])
def test_bad_buses_cpus_and_fault_nodes_are_one_line_at_once(args, message, tmp_path) -> None:
    done = _run(*args, cwd=tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and message in lines[0], done.stderr


@pytest.mark.parametrize("args", [("bench", "accuracy", "--short"), ("bench", "faults", "--short"),
                                  ("safety", "campaign")])
def test_an_out_folder_that_cannot_be_is_refused_before_the_run(args, tmp_path) -> None:
    """These wrote --out only after minutes of runs, and a path that could not be a folder
    ended them with a traceback, the results lost."""
    (tmp_path / "afile").write_text("")
    done = _run(*args, "--out", "afile", cwd=tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "cannot create output folder afile" in lines[0]


@pytest.mark.parametrize("args", [
    ("gravity", "--start-timeout", "-1"), ("gravity", "--start-timeout", "0"),
    ("gravity", "--angle-range", "-1000", "1000"), ("friction", "--verify", "-1"),
    ("chirp", "--preset", "puma", "--plant", "p.toml"),
])
def test_characterise_flags_that_passed_unchecked_are_refused(args, tmp_path) -> None:
    (tmp_path / "p.toml").write_text("[gearbox]\nk_s = 12000.0\n")
    done = _run("characterise", *args, "--out", "o", "--no-plot", cwd=tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "error:" in lines[0], done.stderr


def test_a_single_joints_plant_given_to_an_arm_says_so(tmp_path) -> None:
    plant = tmp_path / "p.toml"
    plant.write_text(_run("hil", "--print-plant").stdout)
    done = _run("hil", "-i", "virtual", "--arm", "--plant", str(plant))
    assert done.returncode == 2 and "a single joint's plant (it has 'motor')" in done.stderr


def test_version_is_the_installed_packages() -> None:
    from importlib.metadata import version

    done = _run("--version")
    assert done.returncode == 0 and done.stdout.strip() == f"jointsense {version('jointsense')}"


def test_progress_off_a_terminal_is_a_line_at_every_tenth(capsys) -> None:
    from drive.cli import progress

    show = progress("bench accuracy: runs")
    for k in range(1, 24):
        show(k, 23)
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert captured.out == "" and len(lines) == 10 and lines[-1] == "bench accuracy: runs: 23/23"
    assert all(line.startswith("bench accuracy: runs: ") for line in lines)


@pytest.mark.parametrize("signum, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_while_the_report_is_written_waits_for_the_plot(signum, code, tmp_path,
                                                                 monkeypatch, capsys) -> None:
    """A Ctrl-C once the records were closed had cut the summary and the plot (report.json
    said clean, exit 130, no plot.png): everything is out first, then the stop."""
    import os
    import signal

    from drive.cli import demo as demo_cli
    from drive.cli import main

    printed = demo_cli.print_report

    def signalled(report: dict) -> None:
        os.kill(os.getpid(), getattr(signal, signum))
        printed(report)

    monkeypatch.setattr(demo_cli, "print_report", signalled)
    assert main(["demo", "--out", str(tmp_path)]) == code
    captured = capsys.readouterr()
    assert "wrote " in captured.out and "result          clean run" in captured.out
    assert f"stopped by {signum} once the records, the report and the plots" in captured.err
    assert (tmp_path / "plot.png").stat().st_size > 0 and (tmp_path / "report.json").is_file()


def test_a_ctrl_c_while_the_subcommands_are_imported_is_one_line(monkeypatch, capsys) -> None:
    """build_parser imports every subcommand (about half a second): a Ctrl-C then was a
    KeyboardInterrupt traceback."""
    import drive.cli as cli

    def interrupted() -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["demo"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["jointsense: interrupted"]
