"""The lockstep loop over a python-can bus: determinism, truth isolation, watchdog, echo."""

from __future__ import annotations

import hashlib
import itertools
import math
import os
import signal
import time
from dataclasses import replace

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive import interrupt, record
from drive.bus import virtual_pair
from drive.cli import main
from drive.errors import BusError
from drive.loop import ControlLoop
from drive.protocol import NodeProtocol
from drive.record import COMMAND_COLS
from drive.scenario import demo, hold
from drive.schedule import WARMUP_TICKS
from drive.sim import run_in_process, run_signals
from hil.faults import parse
from hil.server import FAULT, HilDrive

PROTO = NodeProtocol(1)


@pytest.fixture
def buses():
    """Two ends of a fresh virtual bus (controller, HIL), shut down after the test."""
    ctl_bus, hil_bus = virtual_pair()
    yield ctl_bus, hil_bus
    ctl_bus.shutdown()
    hil_bus.shutdown()


_CONTROL_COUNTER = itertools.count(1)


def _control(request: int, fresh: int = 0) -> can.Message:
    """A DriveControl frame (1 enable, 2 disable, 3 clear fault), the next counter, sealed
    with the drive's freshness ``fresh`` (0: a drive that has not ticked yet)."""
    return can.Message(arbitration_id=PROTO.ids["DriveControl"], is_extended_id=False,
                       data=PROTO.control(request, next(_CONTROL_COUNTER) & 0xF, fresh))


def _setpoint(data: bytes) -> can.Message:
    return can.Message(arbitration_id=PROTO.ids["Setpoint"], data=data, is_extended_id=False)


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_two_lockstep_demos_write_identical_signals(tmp_path, capsys) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["demo", "--out", str(a)]) == 0
    assert main(["demo", "--out", str(b)]) == 0
    assert _digest(a / "signals.csv") == _digest(b / "signals.csv")
    for name in ("signals.csv", "bus.log", "report.json", "plot.png"):
        assert (a / name).stat().st_size > 0
    out = capsys.readouterr().out
    assert "final position" in out and "real-time factor" in out


def test_demo_reaches_and_holds_30_degrees_and_detects_the_hand(plant, cfg) -> None:
    sc = demo()
    r = run_in_process(sc.plant_params(plant), cfg, sc)
    err = math.degrees(r.loop.stats.true_load_angle) - 30.0
    assert abs(err) < 0.3  # 1 % of the move
    assert r.loop.stats.peak_contact_force > 10.0  # the hand did strike
    t_detect = r.loop.stats.first_collision_tick * cfg.dt
    assert 2.0 <= t_detect < 2.05
    assert r.hil.status.missed == 0 and r.loop.stats.lost_ticks == 0


class _LyingTruthHil(HilDrive):
    """Sends garbage in every ground-truth frame."""

    def _send(self, fid, data):
        if fid in (self._id_truth, self._id_truth_state):  # all but the Tick byte garbled
            data = bytes(b ^ 0xA5 for b in data[:7]) + data[7:]
        super()._send(fid, data)


def _commands(hil_cls, plant, cfg, tmp_path):
    sc = demo()
    ctl_bus, hil_bus = virtual_pair()
    hil = hil_cls(hil_bus, sc.plant_params(plant), 1)
    loop = ControlLoop(ctl_bus, cfg, sc, tmp_path)
    loop.hello()
    hil.poll(0.0)
    for _ in range(2500):
        hil.publish()
        assert loop.service(0.0)
        hil.poll(0.0)
        hil.advance()
    loop.close()
    ctl_bus.shutdown()
    hil_bus.shutdown()
    d = np.genfromtxt(tmp_path / "signals.csv", delimiter=",", names=True)
    return d


def test_the_controller_never_reads_the_hil_truth(plant, cfg, tmp_path) -> None:
    (tmp_path / "honest").mkdir()
    (tmp_path / "lying").mkdir()
    honest = _commands(HilDrive, plant, cfg, tmp_path / "honest")
    lying = _commands(_LyingTruthHil, plant, cfg, tmp_path / "lying")
    assert not np.array_equal(honest["true_tau_d"], lying["true_tau_d"])  # truth differed
    for col in COMMAND_COLS:
        assert np.array_equal(honest[f"cmd_{col}"], lying[f"cmd_{col}"]), col


def test_watchdog_latches_a_fault_until_an_explicit_clear(plant, buses) -> None:
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    ctl_bus.send(_control(1))
    hil.poll(0.0)
    for k in range(5):  # healthy commands
        hil.publish()
        ctl_bus.send(_setpoint(PROTO.setpoint(1.0, k)))
        hil.poll(0.0)
        hil.advance()
    assert hil.u.torque_on
    last = hil.last_command_tick
    for _ in range(18):  # commands stop: torque stays on until 20 ms have passed
        hil.publish()
        hil.poll(0.0)
        hil.advance()
    assert hil.status.state != FAULT and hil.u.torque_on  # the next tick is the 19th
    hil.publish()
    hil.poll(0.0)
    hil.advance()
    assert hil.status.state == FAULT and hil.status.faults & 0x1 and not hil.u.torque_on
    assert hil.torque_off_tick - last == 20  # off 20 ms after the last set point came
    for _ in range(3):  # valid commands again do not lift it
        hil.publish()
        ctl_bus.send(_setpoint(PROTO.setpoint(1.0, hil.tick)))
        hil.poll(0.0)
        hil.advance()
        assert hil.status.state == FAULT and not hil.u.torque_on and hil.x.iq == pytest.approx(
            0.0, abs=5e-3)  # the current loop's decay, never the 1 A command
    ctl_bus.send(_control(1, hil.emulation.fresh))  # enabling does not lift it either
    hil.poll(0.0)
    assert hil.status.state == FAULT
    ctl_bus.send(_control(3, hil.emulation.fresh))  # only an explicit clear does
    hil.poll(0.0)
    assert hil.status.state != FAULT and hil.status.faults == 0

def test_only_an_enabled_stage_counts_missed_commands(plant, buses) -> None:
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    for _ in range(30):  # disabled (before enable, or after the controller's goodbye)
        hil.publish()
        hil.poll(0.0)
        hil.advance()
    assert hil.status.missed == hil.status.uncommanded == 0
    ctl_bus.send(_control(1, hil.emulation.fresh))
    hil.poll(0.0)
    for _ in range(5):  # enabled, and no set point comes
        hil.publish()
        hil.poll(0.0)
        hil.advance()
    assert hil.status.missed == hil.status.uncommanded == 5 and hil.status.commanded == 0
    for _ in range(3):  # set points again
        hil.publish()
        ctl_bus.send(_setpoint(PROTO.setpoint(0.5, hil.tick)))
        hil.poll(0.0)
        hil.advance()
    assert hil.status.commanded == 3 and hil.status.uncommanded == 5


def test_real_time_feedback_a_period_old_is_skipped_not_answered(plant, cfg, buses) -> None:
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    loop = ControlLoop(ctl_bus, cfg, hold(1.0, 10.0))
    loop.set_check_rates(True)  # real time, on the drive's clock
    delay = {"s": 0.0}
    loop._wall = lambda: time.time() + delay["s"]
    loop.hello()
    hil.poll(0.0)
    answered, gaps = [], []
    w = WARMUP_TICKS
    for k in range(w + 6):  # held up at tick 10 (warm-up: answered) and at w + 2 and w + 3
        delay["s"] = 1.5 * cfg.dt if k in (10, w + 2, w + 3) else 0.0
        hil.publish()
        answered.append(loop.service(0.0))
        gaps.append(loop.fbs[0].gap)
        hil.poll(0.0)
        assert (hil.pending is not None) == answered[-1]  # a skipped tick sends nothing
        hil.advance()
    assert answered == [True] * (w + 2) + [False, False, True, True]
    assert gaps[w + 4:] == [3, 1]  # the step after the skips bridges both
    assert loop.stats.stale == 2 and loop.stats.lost_ticks == 2 and not loop.faulted
    delay["s"] = -5.0  # a stamp on another clock than this host's is not judged
    hil.publish()
    assert loop.service(0.0) and loop.stats.stale == 2


def test_real_time_feedback_too_old_to_answer_in_its_period_is_skipped(plant, cfg,
                                                                      buses) -> None:
    """Feedback 0.9 period old, with answers that take 0.3 period, would reach the drive
    after its period, dropped as late: it is skipped; feedback 0.3 period old is answered."""
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    loop = ControlLoop(ctl_bus, cfg, hold(1.0, 10.0))
    loop.set_check_rates(True)
    clock = {"delay": 0.0, "reads": 0}

    def wall() -> float:
        # the loop reads its wall clock when a tick's feedback is complete and again once
        # the set points are out: a tick's second read is 0.3 period later
        clock["reads"] += 1
        return time.time() + clock["delay"] + (0.3 * cfg.dt if clock["reads"] == 2 else 0.0)

    loop._wall = wall
    loop.hello()
    hil.poll(0.0)
    answered = []
    w = WARMUP_TICKS
    for k in range(w + 4):
        clock["delay"] = {w: 0.9 * cfg.dt, w + 2: 0.3 * cfg.dt}.get(k, 0.0)
        clock["reads"] = 0
        hil.publish()
        answered.append(loop.service(0.0))
        hil.poll(0.0)
        hil.advance()
    assert answered[w:] == [False, True, True, True]
    assert loop.stats.stale == 1 and not loop.faulted and hil.status.bad_frames == 0


def test_set_points_a_tick_late_are_dropped_as_missed_not_refused(plant, cfg,
                                                                  buses) -> None:
    """Six set points in a row reach the drive after its tick ended (the loop or the bus was
    held up). The drive drops each as late, counts its tick missed and holds its set point;
    nothing is refused, so the run goes on and the watchdog judges a longer gap."""
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    loop = ControlLoop(ctl_bus, cfg, hold(1.0, 10.0))
    loop.hello()
    hil.poll(0.0)
    w = WARMUP_TICKS
    for k in range(w + 8):
        hil.publish()
        if w < k <= w + 6:  # the last tick's set point comes after this tick's Feedback
            hil.poll(0.0)
        assert loop.service(0.0)
        if not w <= k < w + 6:
            hil.poll(0.0)
        hil.advance()
    st = hil.status
    assert st.late == 6 and st.bad_frames == 0 and st.missed == 6 and st.watchdog_trips == 0
    assert not loop.faulted and loop.client.profile.drive_rejections == 0


def test_a_replayed_or_older_set_point_is_refused_not_taken_as_late(plant, buses) -> None:
    """Only the first set point for a tick that ended without one is late. A second one
    for it, one for a tick that had its own, or one two ticks old is refused."""
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    ctl_bus.send(_control(1))
    hil.poll(0.0)
    t = hil.tick
    hil.handle(_setpoint(PROTO.setpoint(1.0, t)))
    hil.advance()  # tick t had its set point
    hil.handle(_setpoint(PROTO.setpoint(1.0, t)))  # its replay
    assert hil.status.bad_frames == 1 and hil.status.late == 0
    hil.advance()  # tick t + 1 ends without one
    late = _setpoint(PROTO.setpoint(1.0, t + 1))
    hil.handle(late)
    assert hil.status.late == 1 and hil.status.bad_frames == 1 and hil.pending is None
    hil.handle(late)  # the same again
    hil.handle(_setpoint(PROTO.setpoint(1.0, t)))  # two ticks old
    assert hil.status.late == 1 and hil.status.bad_frames == 3


@pytest.mark.parametrize("age", (16, 32, 256, 4096))
def test_a_set_point_replayed_into_a_tick_with_its_counter_is_refused(plant, buses,
                                                                       age) -> None:
    """A set point 16 k ticks old carries the counter of the tick it is replayed into; the
    CRC over that tick's freshness refuses it, as it does when it comes as a late one."""
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    ctl_bus.send(_control(1))
    hil.poll(0.0)
    for _ in range(age + 1):
        hil.advance()
    t = hil.tick
    hil.handle(_setpoint(PROTO.setpoint(5.0, t - age)))  # ahead of the tick's own
    assert hil.pending is None and hil.status.bad_frames == 1
    hil.handle(_setpoint(PROTO.setpoint(1.0, t)))
    assert hil.pending is not None and hil.status.bad_frames == 1
    hil.advance()  # tick t + 1 ends without one: a replay of t + 1 - age is no late one
    hil.handle(_setpoint(PROTO.setpoint(5.0, t + 1 - age)))
    assert hil.status.late == 0 and hil.status.bad_frames == 2


def test_a_controller_always_a_tick_late_trips_the_watchdog(plant, buses) -> None:
    """A late set point does not feed the watchdog: a controller whose every set point comes
    a tick late has the stage off 20 ms (the watchdog) after its last one in time."""
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    ctl_bus.send(_control(1))
    hil.poll(0.0)
    hil.handle(_setpoint(PROTO.setpoint(1.0, hil.tick)))
    first = hil.tick
    hil.advance()
    for _ in range(25):
        hil.advance()
        hil.handle(_setpoint(PROTO.setpoint(1.0, hil.tick - 1)))
    st = hil.status
    assert st.late == 25 and st.bad_frames == 0 and st.watchdog_trips == 1
    assert hil.torque_off_tick == first + 20 and not hil.u.torque_on


def test_a_held_up_hil_takes_the_set_points_that_came_before_its_deadline(plant,
                                                                           buses) -> None:
    """A real-time HIL read its socket past the tick's deadline: a set point stamped before
    the deadline is this tick's (a drive's mailbox has it at its period), one stamped after
    it is held for the next tick and dropped there as late."""
    from hil.server import HilGroup, _mailbox

    ctl_bus, hil_bus = buses
    group = HilGroup(hil_bus, [HilDrive(hil_bus, plant, 1)])
    hil = group.drives[0]
    ctl_bus.send(_control(1))
    group.poll(0.0)
    held: list[can.Message] = []
    group.publish()
    ctl_bus.send(_setpoint(PROTO.setpoint(1.0, hil.tick)))
    _mailbox(group, time.time(), held)  # the deadline passed after it came
    assert group.commanded(every=True) and not held
    group.latch()
    group.publish()
    due = time.time() - 1e-3  # the deadline was a millisecond before this set point came
    ctl_bus.send(_setpoint(PROTO.setpoint(1.0, hil.tick)))
    _mailbox(group, due, held)
    assert not group.commanded(every=True) and len(held) == 1
    group.latch()
    group.publish()
    group.handle(held[0])
    assert hil.status.late == 1 and hil.status.bad_frames == 0 and hil.pending is None


def test_corrupted_setpoints_are_not_applied(plant, buses) -> None:
    hil = HilDrive(buses[1], plant, 1)
    data = bytearray(PROTO.setpoint(5.0, 0))
    data[1] ^= 0x40
    hil.handle(_setpoint(data))
    assert hil.pending is None and hil.status.bad_frames == 1
    # a set point for another tick is not taken for this one
    hil.handle(_setpoint(PROTO.setpoint(5.0, 9)))
    assert hil.pending is None


def test_loop_ignores_its_own_echo(cfg, buses) -> None:
    loop = ControlLoop(buses[0], cfg, hold(1.0, 10.0))
    assert loop.on_frame(_setpoint(PROTO.setpoint(1.0, 0))) is False
    assert loop.stats.ticks == 0


def test_records_survive_an_interrupt(plant, cfg, tmp_path, monkeypatch) -> None:
    sc = hold(2.0, 10.0)
    calls = {"n": 0}
    original = ControlLoop._tick

    def interrupted(self):
        calls["n"] += 1
        if calls["n"] == 700:
            raise KeyboardInterrupt
        original(self)

    monkeypatch.setattr(ControlLoop, "_tick", interrupted)
    result = run_in_process(plant, cfg, sc, tmp_path)
    assert result.loop.stopped == "SIGINT"
    rows = (tmp_path / "signals.csv").read_text().splitlines()
    assert len(rows) == 1 + 699  # header + every tick stepped before the interrupt
    assert (tmp_path / "bus.log").read_text().count("\n") > 699 * 3


@pytest.mark.parametrize("signum, name", [(signal.SIGINT, "SIGINT"),
                                           (signal.SIGTERM, "SIGTERM")])
def test_a_signal_while_the_records_are_written_waits_for_them(plant, cfg, tmp_path,
                                                               monkeypatch, signum,
                                                               name) -> None:
    """Ctrl-C or SIGTERM during the write-out of signals.csv and bus.log (the CLI's handlers
    installed) completes both files, then stops the run: nothing recorded is lost."""
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    whole.mkdir()
    cut.mkdir()
    assert not run_in_process(plant, cfg, hold(0.3, 10.0), whole).loop.stopped
    real = record._spilled_frames

    def signalled(raw):
        os.kill(os.getpid(), signum)  # the handler runs at once, mid write-out
        yield from real(raw)

    monkeypatch.setattr(record, "_spilled_frames", signalled)
    with interrupt.handled():
        try:
            result = run_in_process(plant, cfg, hold(0.3, 10.0), cut)
        except KeyboardInterrupt:  # SIGTERM's Terminated too
            pytest.fail("the signal tore the write-out")
    assert result.loop.stopped == name
    for f in ("signals.csv", "bus.log"):
        assert _digest(cut / f) == _digest(whole / f), f
    assert not list(cut.glob("*.bin"))


def test_the_records_a_killed_run_left_are_formatted_by_the_next_run(plant, cfg, tmp_path,
                                                                     capsys) -> None:
    """SIGKILL leaves signals.bin and bus.bin unformatted, and the next run into the same
    folder wrote over them. It now formats them first, beside its own records, and says so;
    the rows are those a closed recorder writes, up to the last whole row spilled."""
    whole, out = tmp_path / "whole", tmp_path / "out"
    whole.mkdir()
    out.mkdir()
    run_in_process(plant, cfg, hold(0.3, 10.0), whole)
    rows = (whole / "signals.csv").read_bytes().split(b"\r\n")
    frames = list(can.LogReader(str(whole / "bus.log")))
    killed = record.SignalRecorder(out / "signals.csv")  # writes the header, as a run does
    table = np.genfromtxt(whole / "signals.csv", delimiter=",", skip_header=1)
    (out / "signals.bin").write_bytes(table.astype("<f8").tobytes()[:-12])  # a torn last row
    log = record.BusRecorder(out / "bus.log", block_bytes=1)
    for msg in frames:
        log(msg, msg.timestamp)
    with open(out / "bus.bin", "ab") as f:
        f.write(record._FRAME.pack(9.0, 0x21, 0, 8) + b"abc")  # a torn last frame
    del killed, log  # killed: neither recorder is closed
    assert main(["demo", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    got = sorted(p.name for p in out.glob("*.killed-*"))
    assert len(got) == 2 and f"a killed run's records: {got[1]}, {got[0]}" in said
    text = (out / got[1]).read_bytes().split(b"\r\n")
    assert text[0] == rows[0] and text[1:-1] == rows[1:-2]  # all but the torn last row
    back = list(can.LogReader(str(out / got[0])))
    assert [(m.arbitration_id, bytes(m.data), m.timestamp) for m in back] == [
        (m.arbitration_id, bytes(m.data), m.timestamp) for m in frames]
    assert not list(out.glob("*.bin"))


def test_scratch_signals_equal_the_csv_a_recorded_run_writes(plant, cfg, tmp_path) -> None:
    # the tools' in-memory read (no CSV, no bus log) against the CSV, the same tick for tick
    sc = hold(0.3, 10.0)
    run_in_process(plant, cfg, sc, tmp_path)
    csv = np.genfromtxt(tmp_path / "signals.csv", delimiter=",", names=True)
    _, table = run_signals(plant, cfg, sc)
    assert table.dtype.names == csv.dtype.names
    assert len(table) == len(csv) == 300
    for name in csv.dtype.names:
        np.testing.assert_array_equal(table[name], csv[name], err_msg=name)
    assert np.isnan(table["true_tau_d"]).sum() < 2  # the truth is attached, not left blank


def test_a_run_without_hil_truth_plots_without_a_warning(plant, cfg, tmp_path) -> None:
    """A real drive sends no truth: the contact panel has nothing to label, and matplotlib
    must not warn about an empty legend on every run."""
    import warnings

    from drive.report import plot_signals

    run_in_process(plant, cfg, hold(0.2, 10.0), tmp_path)
    lines = (tmp_path / "signals.csv").read_text().splitlines()
    names = lines[0].split(",")
    truth = [k for k, n in enumerate(names) if n.startswith("true_")]
    rows = [",".join("" if k in truth else v for k, v in enumerate(r.split(",")))
            for r in lines[1:]]
    (tmp_path / "real.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_signals(tmp_path / "real.csv", tmp_path / "real.png", cfg.model.ratio)
    assert (tmp_path / "real.png").stat().st_size > 0


def test_hil_process_ends_when_no_controller_comes_or_it_stops(plant, buses) -> None:
    from firmware_py.tomlconf import replace as override
    from hil.server import serve

    quick = override(plant, {"simulation": {"lockstep_timeout_s": 0.05}})
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, quick, 1)
    with pytest.raises(BusError, match="no controller on the bus"):
        serve(hil, 1.0, start_timeout=0.05)
    ctl_bus.send(_control(1))  # a controller that enables the stage, then is gone
    out = serve(hil, 1.0, start_timeout=0.05, resend_s=0.01)
    # as the drive's watchdog would: torque off and a latched fault; the figures are kept
    assert out["stopped"] == "watchdog" and out["watchdog_trips"] == 1
    assert out["controller_lost"].startswith("no set point for 0.05 s at tick 0")
    assert hil.status.state == FAULT and not hil.u.torque_on and out["ticks"] == 0
    # one that answered three ticks first: torque off in the tick after its last set point
    hil = HilDrive(hil_bus, quick, 1)
    ctl_bus.send(_control(1))
    for k in range(3):
        ctl_bus.send(_setpoint(PROTO.setpoint(0.5, k)))
    out = serve(hil, 1.0, start_timeout=0.05, resend_s=0.01)
    assert out["stopped"] == "watchdog" and out["ticks"] == 3 and out["commanded"] == 3
    assert out["torque_off_after_last_command_ms"] == 1.0 and hil.torque_off_tick == 3


def test_a_real_time_hil_whose_host_only_enables_trips_its_watchdog_and_serves_on(
        plant, buses) -> None:
    """``jointsense drive enable`` alone sends no set point. A real-time HIL held its
    warm-up's lockstep tick for one: the drive sat enabled, reported so, and after
    ``lockstep_timeout_s`` the HIL process ended its run. It is a drive on the wall clock
    from that tick: its watchdog trips within its period, and it serves on."""
    from firmware_py.tomlconf import replace as override
    from hil.server import serve

    quick = override(plant, {"simulation": {"lockstep_timeout_s": 0.05}})
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, quick, 1)
    ctl_bus.send(_control(1))
    out = serve(hil, 0.2, realtime=True, start_timeout=0.05, resend_s=0.01)
    assert "stopped" not in out and out["ticks"] == 200 and out["commanded"] == 0
    assert out["watchdog_trips"] == 1 and hil.status.state == FAULT and not hil.u.torque_on
    assert 0 < hil.torque_off_tick <= hil.status.watchdog_ticks + 1


def test_a_hil_stopped_by_sigterm_still_reports_its_figures(plant, buses) -> None:
    """The demo terminates the HIL process when the controller faulted: its counters and
    timing so far are still its output."""
    from drive.errors import Terminated
    from hil.server import serve

    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    ctl_bus.send(_control(1))  # a controller is there, and enables the stage
    publish = hil.publish_feedback

    def stopped_at_tick_3() -> None:
        if hil.tick == 3:
            raise Terminated()
        publish()

    hil.publish_feedback = stopped_at_tick_3
    for k in range(3):  # the controller answers ticks 0, 1, 2 ahead
        ctl_bus.send(_setpoint(PROTO.setpoint(0.5, k)))
    out = serve(hil, 1.0, start_timeout=0.05)
    assert out["stopped"] == "SIGTERM" and out["commanded"] == 3 and out["missed"] == 0


def test_a_hil_stopped_before_any_controller_came_reports_zero_counters(plant, buses,
                                                                         monkeypatch) -> None:
    """It printed only "interrupted": the README promises its counters on SIGINT/SIGTERM."""
    from hil import server

    def interrupted(self: server.HilGroup, timeout: float) -> bool:
        raise KeyboardInterrupt

    monkeypatch.setattr(server.HilGroup, "wait_for_controller", interrupted)
    out = server.serve(HilDrive(buses[1], plant, 1), 1.0, start_timeout=5.0)
    assert out["stopped"] == "SIGINT" and out["ticks"] == 0 and out["commanded"] == 0


def test_a_hil_without_a_duration_serves_until_it_is_stopped(plant, buses) -> None:
    """With no duration (``jointsense hil``'s default) the HIL serves past the 5 s that was
    the default, until SIGINT or SIGTERM, and reports the ticks it finished."""
    from drive.errors import Terminated
    from hil.server import serve

    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, plant, 1)
    ctl_bus.send(_control(1))
    publish = hil.publish_feedback

    def answered() -> None:
        if hil.tick == 6000:
            raise Terminated()
        publish()
        ctl_bus.send(_setpoint(PROTO.setpoint(0.0, hil.tick)))

    hil.publish_feedback = answered
    out = serve(hil, None, start_timeout=0.05)
    assert out["stopped"] == "SIGTERM" and out["ticks"] == 6000
    assert out["commanded"] == 6000 and out["missed"] == 0


def test_a_lockstep_hil_ends_a_tick_whose_set_point_it_refused(plant, buses) -> None:
    """A lockstep controller answers each feedback once. When the HIL refuses that answer,
    the tick ends without it (missed) after the resend wait, and the next feedback flags the
    refusal under a new counter: no deadlock, and no repeat of a tick with other bytes."""
    from firmware_py.tomlconf import replace as override
    from hil.server import serve

    quick = override(plant, {"simulation": {"lockstep_timeout_s": 0.05}})
    ctl_bus, hil_bus = buses
    hil = HilDrive(hil_bus, quick, 1)
    ctl_bus.send(_control(1))
    publish = hil.publish_feedback

    def answered() -> None:  # the controller answers each feedback as it comes
        publish()
        data = bytearray(PROTO.setpoint(0.5, hil.tick))
        if hil.tick == 2:
            data[0] ^= 0x10  # corrupted on the way
        ctl_bus.send(_setpoint(bytes(data)))

    hil.publish_feedback = answered
    out = serve(hil, 0.005, start_timeout=0.05, resend_s=0.01)
    assert out["commanded"] == 4 and out["uncommanded"] == 1 and out["ticks"] == 5
    feedback = []
    while (msg := ctl_bus.recv(0.0)) is not None:
        if msg.arbitration_id == PROTO.ids["Feedback"]:
            feedback.append(PROTO.decode("Feedback", msg.data))
    assert [int(f["Counter"]) for f in feedback] == [0, 1, 2, 3, 4]  # no tick sent twice
    assert [int(f["Rejected"]) for f in feedback] == [0, 0, 0, 1, 0]


def test_clear_fault_clears_latched_bits_in_any_state(plant, buses) -> None:
    hil = HilDrive(buses[1], plant, 1)
    hil.status.state = 1  # enabled
    bad = bytearray(PROTO.setpoint(1.0, 0))
    bad[0] ^= 0x10
    hil.handle(_setpoint(bad))
    assert hil.status.faults & 0x2
    hil.handle(_control(3, hil.emulation.fresh))
    assert hil.status.faults == 0 and hil.status.state == 1


@settings(max_examples=40, deadline=None)
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4))
def test_the_csv_keeps_every_float_exactly_and_a_missing_value_empty(tmp_path_factory,
                                                                     values) -> None:
    """A recorded float reads back bit for bit; NaN (and a truth that never came) is an
    empty field; integer columns are integers."""
    from drive.record import COLUMNS, TRUTH_COLS, SignalRecorder
    from firmware_py.step import Command, Feedback, Setpoint

    path = tmp_path_factory.mktemp("rec") / "signals.csv"
    rec = SignalRecorder(path)
    fb = Feedback(motor_angle=values[0], motor_speed=values[1], drive_fault=1)
    cmd = Command(iq_ref=values[2], collision=True)
    rec.tick(7, 0.007, [fb], [Setpoint(position=values[3])], [cmd])
    rec.truth(7, (TRUTH_COLS.index("true_tau_d"),), [values[0]])
    rec.close()
    header, row = (line.split(",") for line in path.read_text().splitlines())
    got = dict(zip(header, row, strict=True))
    assert header == list(COLUMNS) and got["tick"] == "7" and got["drive_fault"] == "1"
    assert got["cmd_collision"] == "1" and got["true_load_angle"] == ""
    for name, v in [("motor_angle", values[0]), ("motor_speed", values[1]),
                    ("cmd_iq_ref", values[2]), ("sp_position", values[3]),
                    ("true_tau_d", values[0])]:
        assert got[name] == ("" if math.isnan(v) else repr(v)), name
        if not math.isnan(v):
            assert float(got[name]) == v


def test_the_end_of_a_run_does_not_wait_on_a_bus_that_never_falls_quiet(cfg, buses,
                                                                       monkeypatch) -> None:
    """A HIL that ticks on after the goodbye, or a stranger's frames every 20 ms, keep the
    last drain's linger from ever expiring: it stops after DRAIN_MOST_S of the clock."""
    import drive.loop as loop_mod

    loop = ControlLoop(buses[0], cfg, hold(1.0, 10.0))
    clock = {"t": 0.0}

    def tick() -> float:
        clock["t"] += 1e-3
        return clock["t"]

    frames = []

    def chatter(timeout: float | None = None) -> can.Message:
        frames.append(timeout)
        return can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False)

    monkeypatch.setattr(loop_mod.time, "monotonic", tick)
    monkeypatch.setattr(loop.bus, "recv", chatter)
    loop.drain(0.05)
    assert 0 < len(frames) <= round(loop_mod.DRAIN_MOST_S / 1e-3)
    assert all(0.0 < t <= 0.05 for t in frames)


def test_a_killed_runs_spill_without_a_header_is_kept_under_a_name_of_its_own(tmp_path) -> None:
    """Without a readable header the spill is renamed, not formatted; a second one from the
    same second must not replace the first (the name was checked for the CSV's suffix)."""
    kept = []
    for k in range(2):
        (tmp_path / "signals.bin").write_bytes(bytes([k]) * 16)
        os.utime(tmp_path / "signals.bin", (1e9, 1e9))
        (tmp_path / "signals.csv").write_text("")
        kept.append(record._recover_signals(tmp_path / "signals.csv"))
    assert kept[0] != kept[1] and [p.read_bytes() for p in kept] == [b"\0" * 16, b"\1" * 16]


@pytest.mark.parametrize("before, during, note", [
    (0x20, 0, "errors counter jump (latched before this run)"),
    (0x20, 0x2, "errors bad checksum, counter jump (some latched before this run)"),
    (0x20, 0x20, "errors counter jump (latched before this run)"),
    (0, 0x2, "errors bad checksum, observer")])
def test_the_report_says_which_drive_errors_were_latched_before_the_run(
        plant, cfg, capsys, before, during, note) -> None:
    """A drive keeps its errors until cleared: a clean run on a drive that a refusal left
    with "counter jump" says it found them, and a bit only the run set is not put on its
    past."""
    from drive.report import print_report, summarise

    def latched(bus: can.BusABC) -> HilDrive:
        d = HilDrive(bus, plant, cfg.loop.node_id)
        d.status.faults = before
        advance = d.advance

        def then_during() -> None:
            advance()
            if d.tick == 300:
                d.status.faults |= during

        d.advance = then_during  # type: ignore[method-assign]
        return d

    sc = hold(0.5, 10.0)
    res = run_in_process(plant, cfg, sc, hil=latched)
    report = summarise(res.loop, sc, res.wall_s, 0, "virtual", "lockstep")
    print_report(report)
    assert report["result"] == "clean" and note in capsys.readouterr().out


def test_a_drive_found_in_fault_says_so_and_how_to_clear_it(plant, cfg) -> None:
    """A drive left in fault (a lone ``drive enable`` trips its watchdog): the run faults on
    its first feedback and says the fault came from before it; one that faults mid-run
    does not."""
    from hil.server import FAULT_WATCHDOG

    def faulted(bus: can.BusABC) -> HilDrive:
        d = HilDrive(bus, plant, cfg.loop.node_id)
        d.fault(FAULT_WATCHDOG)
        return d

    res = run_in_process(plant, cfg, hold(0.3, 10.0), hil=faulted)
    why = res.loop.faults[0].reason
    assert why.startswith("the drive reports a fault") and res.loop.stats.fault_tick >= 0
    assert why.endswith("from before this run: clear it with `jointsense drive clear-errors`")
    sc = demo()
    plant = replace(sc.plant_params(plant), faults=(parse("drive_fault@0.3"),))
    res = run_in_process(plant, cfg, sc)
    assert "from before this run" not in res.loop.faults[0].reason
