"""Faults and hostile frames: nothing corrupt is acted on, no frame crashes a process, every
fault is surfaced (a faulted run sends disable, keeps its records and exits non-zero)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drive.bus import virtual_pair
from drive.cli import main
from drive.guard import FeedbackGuard, GuardState
from drive.loop import ControlLoop
from drive.profiles import for_profile, make_profile
from drive.profiles.jointsense import E2EReceiver, JointsenseProfile
from drive.protocol import NodeProtocol
from drive.record import spilled_rows
from drive.scenario import demo, hold
from drive.sim import run_in_process
from drive.tools.bench import faults as bench_faults
from firmware_py.config import ControllerConfig
from firmware_py.step import Controller, Feedback
from hil.faults import parse
from hil.params import PlantParams
from hil.server import ENABLED, FAULT, HilDrive

PROTO = NodeProtocol(1)


def _frame(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def test_e2e_receiver_takes_only_the_next_counter() -> None:
    r = E2EReceiver()
    assert r.check(5, b"a") == "ok"
    assert r.check(5, b"a") == "duplicate"
    assert r.check(5, b"b") == "conflict"  # the same tick with other content: forged
    assert r.check(0, b"c").startswith("stale")  # 5 behind: a replay
    assert r.check(6, b"d") == "ok" and r.gap == 0
    assert r.check(9, b"e") == "ok" and r.gap == 2  # two lost
    assert r.check(1, b"f") == "ok" and r.gap == 7  # wraps at 16


def _drive_and_host(plant: PlantParams, ticks: int, tamper) -> JointsenseProfile:
    """A drive publishing ``ticks`` ticks to a host profile; ``tamper(t, frames, history)``
    gives what reaches the host at tick t (``history``: every tick's frames so far). The
    host's feedback must be tick t's own whenever it completes one."""
    ctl, bus = virtual_pair()
    try:
        hil, host = HilDrive(bus, plant, 1), make_profile(ControllerConfig())
        history: list[list[can.Message]] = []
        first = None
        for t in range(ticks):
            hil.publish()
            frames = []
            while (m := ctl.recv(timeout=0.0)) is not None:
                if m.arbitration_id in host.rx_ids:
                    frames.append(m)
            history.append(frames)
            real = next(PROTO.decode("Feedback", m.data) for m in frames
                        if m.arbitration_id == PROTO.ids["Feedback"])
            for m in tamper(t, frames, history):
                if host.feed(m):
                    assert host.fb.motor_angle == real["MotorAngle"], t
                    first = t - host.fb.tick if first is None else first
                    assert host.fb.tick == (t - first) & 0xFF, t  # on by the drive's ticks
            hil.advance()
        return host
    finally:
        ctl.shutdown()
        bus.shutdown()


@pytest.mark.parametrize("age", range(1, 41))
def test_a_replayed_feedback_is_refused_at_every_age(plant, age) -> None:
    """A feedback replayed ``age`` ticks late, just ahead of the tick's own frames, is never
    taken. Ages 8 to 15 (+ 16 k) step a 4-bit counter 1 to 8 ahead: the CRC over the tick's
    freshness refuses them, and the tick's own frames are taken after."""
    def replay(t, frames, history):
        old = [m for m in history[t - age] if m.arbitration_id in (PROTO.ids["Feedback"],
               PROTO.ids["FeedbackAux"])] if t >= age else []
        return [*old, *frames]

    host = _drive_and_host(plant, 60, replay)
    assert host.tick == 59 and not host.fault_reason and host.lost == 0
    assert sum(host.rejections.values()) == 2 * (60 - age)


def test_a_tick_whose_aux_was_refused_is_counted_and_the_next_keeps_its_own_tick(plant) -> None:
    """A tick whose FeedbackAux is refused never completes; the next complete tick is stamped
    with its own tick, not the one after the last complete tick."""
    def corrupt(t, frames, history):
        if t in (20, 33):
            aux = next(m for m in frames if m.arbitration_id == PROTO.ids["FeedbackAux"])
            aux.data = bytes(aux.data[:-1]) + bytes((aux.data[-1] ^ 1,))
        return frames

    host = _drive_and_host(plant, 50, corrupt)
    assert host.tick == 49 and host.rejected == 2


def test_host_frames_before_the_drives_sync_are_counted_not_taken(plant) -> None:
    """The 1 kHz frames cannot be checked before the drive's Sync: a host that has seen none
    counts them and takes nothing, then takes every tick from the first Sync on."""
    def no_sync_before_50(t, frames, history):
        return [m for m in frames if t >= 50 or m.arbitration_id != PROTO.ids["Sync"]]

    host = _drive_and_host(plant, 60, no_sync_before_50)
    assert host.before_sync == 2 * 50 + 1 and not host.rejected and host.lost == 0  # + a heartbeat
    assert host.tick == 50 % 16 + 9  # the first complete tick is its counter


def test_a_heartbeat_replayed_ten_reports_late_is_refused(plant) -> None:
    """Ten heartbeats late, a 4-bit counter looks 6 ahead; the heartbeat's CRC covers the
    freshness of its tick, so the replay is refused and the state it reports is not taken."""
    hb = PROTO.ids["Heartbeat"]

    def replay(t, frames, history):
        if t == 1605:
            return [*(m for m in history[600] if m.arbitration_id == hb), *frames]
        return frames

    host = _drive_and_host(plant, 1700, replay)
    assert host.status.heartbeats == 17 and host.rejected == 1 and not host.fault_reason
    assert host.status.missed_commands == 0


def test_a_forged_sync_before_the_drives_own_stops_the_host_and_nothing_is_taken(plant) -> None:
    """A stranger's Sync with another count, ahead of the drive's first: every frame after
    fails its CRC, the drive's own Sync disagrees, and three refused frames are a fault."""
    forged = _frame(PROTO.ids["Sync"], PROTO.sync(1000))

    def forge_first(t, frames, history):
        return [forged, *frames] if t == 0 else frames

    host = _drive_and_host(plant, 5, forge_first)
    assert host.tick == -1 and host.fault_reason.startswith("3 ")
    assert host.rejections["Sync: disagrees with the feedback's freshness (stale or replayed, "
                           "or the drive restarted)"] >= 1


@contextlib.contextmanager
def _hil_end() -> Iterator[can.BusABC]:
    """The HIL's end of a fresh in-process bus pair, both ends shut down after."""
    ctl, hil = virtual_pair()
    try:
        yield hil
    finally:
        ctl.shutdown()
        hil.shutdown()


def test_drive_refuses_an_out_of_range_setpoint_and_never_clamps_it(plant) -> None:
    ctl, bus = virtual_pair()
    try:
        hil = HilDrive(bus, plant, 1)
        hil.enable()
        hil.handle(_frame(PROTO.ids["Setpoint"], PROTO.setpoint(19.0, 0)))  # valid CRC, 19 A
        assert hil.pending is None and hil.status.state == FAULT
        assert hil.status.faults & 0x40  # command out of range
        hil.publish()
        fb = None
        while (m := ctl.recv(timeout=0.0)) is not None:
            if m.arbitration_id == PROTO.ids["Feedback"]:
                fb = PROTO.decode("Feedback", m.data)
        assert fb is not None and fb["Fault"] == 1 and fb["Rejected"] == 1
        hil.advance()
        assert hil.applied == 0.0 and not hil.u.torque_on
    finally:
        ctl.shutdown()
        bus.shutdown()


def test_drive_control_needs_checksum_and_next_counter(plant) -> None:
    with _hil_end() as bus:
        hil = HilDrive(bus, plant, 1)
        for garbage in (b"\x01\x00", b"\x01\x00\x00\x00", bytes(7), bytes(8)):
            hil.handle(_frame(PROTO.ids["DriveControl"], garbage))
        assert hil.status.state == 0 and hil.status.bad_frames == 4

        def control(req: int, counter: int) -> can.Message:
            return _frame(PROTO.ids["DriveControl"], PROTO.control(req, counter, 0))

        hil.handle(control(1, 4))
        assert hil.status.state == ENABLED
        hil.handle(control(2, 5))
        assert hil.status.state == 0
        hil.handle(control(1, 4))  # a replay of counter 4, the enable: refused
        assert hil.status.state == 0 and hil.status.bad_frames == 5


class _Hosts:
    """Host profiles on one HIL drive, each handed the drive's frames of a tick by hand."""

    def __init__(self, plant: PlantParams) -> None:
        self.ctl_bus, hil_bus = virtual_pair()
        self.hil = HilDrive(hil_bus, plant, 1)
        self.sent: list[can.Message] = []

    def host(self) -> JointsenseProfile:
        p = make_profile(for_profile(ControllerConfig()))
        assert isinstance(p, JointsenseProfile)
        return p

    def take(self, frames: list[can.Message]) -> None:
        self.sent += frames
        for m in frames:
            self.hil.handle(m)

    def fed(self, p: JointsenseProfile) -> JointsenseProfile:
        """``p`` after the drive's Sync and this tick's feedback (as a stranger would forge
        them: the host needs only their freshness here)."""
        em = self.hil.emulation
        p.feed(_frame(PROTO.ids["Sync"], PROTO.sync(em.fresh)))
        assert [p.feed(_frame(fid, data)) for fid, data in em.forge(self.hil.tick)][-1]
        return p

    def request(self, p: JointsenseProfile, name: str) -> None:
        """``name`` from ``p``: what goes at once, then what it held for the next feedback."""
        self.take(getattr(p, name)())
        self.take(self.fed(p).due())

    def close(self) -> None:
        self.ctl_bus.shutdown()
        self.hil.bus.shutdown()


@pytest.fixture
def hosts(plant) -> Iterator[_Hosts]:
    h = _Hosts(plant)
    yield h
    h.close()


def test_a_new_host_session_is_taken_and_a_stop_is_never_refused(hosts: _Hosts) -> None:
    """Each process is a new host whose control counter starts again (commission runs one
    per step; ``jointsense drive estop`` is one). The drive takes its opening ``none`` once
    the last session has ended (no torque, quiet for a watchdog period); within a session an
    out-of-window frame stays refused, but a disable, a stop, is carried out."""
    st = hosts.hil.status
    first = hosts.host()
    hosts.request(first, "enable")  # the opener, then the enable with the feedback's freshness
    assert st.state == ENABLED and st.bad_frames == 0
    hosts.request(hosts.host(), "enable")  # a second host while the first one runs: refused
    assert st.bad_frames == 2
    hosts.take(hosts.host().estop())  # a stop from another host is not
    assert st.state == 0 and st.bad_frames == 2
    hosts.hil.advance()
    hosts.request(first, "enable")  # the first host's count goes on, with the next feedback
    assert st.state == ENABLED and st.bad_frames == 2
    hosts.take(first.disable())
    for _ in range(st.watchdog_ticks - 1):
        hosts.hil.advance()
    hosts.request(hosts.host(), "enable")  # still within a watchdog period of the first host's last
    assert st.state == 0 and st.bad_frames == 4
    hosts.hil.advance()
    stray = hosts.host()
    stray.enable()  # its opener is lost: an enable without it is not a session
    hosts.take(hosts.fed(stray).due())
    assert st.state == 0 and st.bad_frames == 5
    hosts.request(hosts.host(), "enable")
    assert st.state == ENABLED and st.bad_frames == 5
    assert st.refused_control == 5  # each one a control frame


def test_an_ended_sessions_hello_and_enable_replayed_to_an_idle_drive_are_not_acted_on(
        hosts: _Hosts) -> None:
    """The enable carries the freshness of the feedback its host had taken: replayed after
    its session ended, the hello opens a session (it asks for nothing) and the enable is
    refused as older than a watchdog period."""
    st = hosts.hil.status
    host = hosts.host()
    hosts.request(host, "enable")
    assert st.state == ENABLED
    recorded = list(hosts.sent)  # a stranger's recording: the hello, then the enable
    hosts.take(host.disable())
    for _ in range(3 * st.watchdog_ticks):
        hosts.hil.advance()
    hosts.take(recorded)
    assert st.state == 0 and st.refused_control == 1 and st.faults == 0
    for _ in range(st.watchdog_ticks):  # the replayed hello's session ends as any other
        hosts.hil.advance()
    hosts.request(hosts.host(), "enable")  # and a real host gets on
    assert st.state == ENABLED and st.refused_control == 1


def test_an_enable_replayed_within_its_session_is_refused_once_its_freshness_is_old(
        hosts: _Hosts) -> None:
    """13 to 15 frames on, a replay carries a counter the session's window takes; the drive
    still refuses it, its freshness older than a watchdog period and than the session's last
    request."""
    st = hosts.hil.status
    host = hosts.host()
    hosts.request(host, "enable")
    enable = hosts.sent[-1]
    for _ in range(13):  # a request per tick (a disable each: a host stopping, say)
        hosts.hil.advance()
        hosts.take(hosts.fed(host).disable())
    assert st.state == 0 and st.refused_control == 0
    hosts.take([enable])  # its counter is 3 ahead of the last taken: inside the window
    assert st.state == 0 and st.refused_control == 1


def test_an_enable_from_before_a_drive_restart_is_refused_at_its_old_count(
        hosts: _Hosts) -> None:
    """A restart moves the drive's freshness on to its next 2^24 epoch: a session recorded
    before it and replayed once the restarted drive has ticked as long never checks (the
    counts differ in their high byte, which the enable's CRC covers)."""
    st = hosts.hil.status
    for _ in range(30):
        hosts.hil.advance()
    hosts.request(hosts.host(), "enable")
    assert st.state == ENABLED
    recorded = list(hosts.sent)
    hosts.hil.reset()
    for _ in range(30):  # the restarted drive's 30th tick, as the recording's was
        hosts.hil.advance()
    hosts.take(recorded)  # the hello opens a session; the enable fails its CRC
    assert st.state != ENABLED and st.refused_control == 1 and st.bad_frames == 1


def test_a_stop_drops_an_enable_held_for_a_feedback(hosts: _Hosts) -> None:
    """A held enable never goes after a stop that came before its feedback."""
    host = hosts.host()
    hosts.take(host.enable())
    hosts.take(host.disable())
    assert hosts.fed(host).due() == [] and hosts.hil.status.state == 0


def test_guard_rules() -> None:
    cfg = ControllerConfig()
    g = FeedbackGuard(cfg, use_load=True)
    s = GuardState()
    fb = Feedback(motor_angle=10.0, motor_speed=0.0, iq=0.0, load_angle=10.0 / cfg.model.ratio)
    assert g.check(s, fb, 0.0, True) == ""
    fb.motor_angle += 3.0  # 3 rad in 1 ms at the motor: 3000 rad/s
    assert "motor encoder jumped" in g.check(s, fb, 0.0, True)
    s = GuardState()
    fb = Feedback(motor_angle=10.0, load_angle=10.0 / cfg.model.ratio)
    g.check(s, fb, 0.0, True)
    fb.load_angle += 0.01  # 10 mrad per tick: 10 rad/s at the link
    assert "load encoder jumped" in g.check(s, fb, 0.0, True)
    s = GuardState()
    fb = Feedback(motor_angle=10.0, load_angle=10.0 / cfg.model.ratio)
    g.check(s, fb, 0.0, True)
    for _ in range(40):  # the load creeps away from the motor at 1 mrad per tick
        fb.load_angle += 0.001
        why = g.check(s, fb, 0.0, True)
        if why:
            break
    assert "encoders disagree" in why
    s = GuardState()
    fb = Feedback(motor_angle=0.0, load_angle=0.0, iq=0.0)
    results = [g.check(s, fb, 5.0, True) for _ in range(30)]  # 5 A asked, 0 A measured
    assert results[5] == "" and "does not follow" in results[-1]
    # a drive that was running follows a new session's set points before its first report
    # since the hello says enabled: taken as disabled, that current is not followed ...
    fb = Feedback(motor_angle=0.0, load_angle=0.0, iq=-6.7)
    s = GuardState()
    assert "does not follow" in [g.check(s, fb, -6.7, False) for _ in range(30)][-1]
    # ... while a state not known yet (None) judges no current
    s = GuardState()
    assert {g.check(s, fb, -6.7, None) for _ in range(30)} == {""}
    assert "non-finite" in g.check(GuardState(), Feedback(motor_angle=math.nan), 0.0, True)


def test_the_first_state_report_since_hello_does_not_judge_the_current() -> None:
    """A running drive's status frame sent before the session's enable took effect says
    disabled: the current is not judged on it; the second report since hello is the state."""
    from drive.loop import Axis

    bus = can.Bus(interface="virtual", channel="first-report")
    try:
        a = Axis(bus, ControllerConfig(), "j", False)
        st = a.client.profile.status
        assert a.reported_enabled() is True  # nothing reported yet: the enable is assumed
        a.hb_at_hello, st.heartbeats, st.state = 4, 5, "disabled"
        assert a.reported_enabled() is None
        st.heartbeats = 6
        assert a.reported_enabled() is False
        st.state = "enabled"
        assert a.reported_enabled() is True
    finally:
        bus.shutdown()


@pytest.mark.parametrize("spec, reason", [
    ("drop@0.3:0.02", "feedback lost"),
    ("forge@0.3", "motor encoder jumped"),
    ("setpoint_forge@0.3:0.05,value=30", "the drive reports a fault"),
    ("jump@0.3,value=0.5", "an encoder jump"),
    ("stuck_load@0.3:0.5", "encoders disagree"),
    ("current_offset@0.3:0.5,value=3", "does not follow"),
    ("delay@0.3:0.01,value=3", "refused our commands"),
])
def test_injected_faults_fault_the_run_and_send_disable(spec, reason, tmp_path) -> None:
    sc = demo()
    plant = replace(sc.plant_params(PlantParams()), faults=(parse(spec),))
    res = run_in_process(plant, ControllerConfig(), sc, tmp_path)
    assert res.loop.faulted and reason in res.loop.faults[0].reason
    fault_t = res.loop.faults[0].t
    assert 0.3 <= fault_t < 0.35
    # disable went out on the tick of the fault, and the drive's stage went off
    log = can.LogReader(str(tmp_path / "bus.log"))
    disables = [m.timestamp for m in log if m.arbitration_id == PROTO.ids["DriveControl"]
                and PROTO.decode("DriveControl", m.data)["Request"] == 2]
    assert disables and min(abs(t - fault_t) for t in disables) <= 0.006
    assert res.hil.torque_off_tick >= 0
    rows = (tmp_path / "signals.csv").read_text().count("\n") - 1
    assert rows == res.loop.stats.ticks


# 1 to 4 lost ticks (the 5 ms feedback timeout faults at 5), at 23 phases of the move and hold
LOST = tuple((0.15 + 0.0771 * i, (1, 2, 3, 4)[i % 4]) for i in range(23))
DROPS = tuple(parse(f"drop@{t:.4f}" + (f":{n / 1e3:.3f}" if n > 1 else "")) for t, n in LOST)


@pytest.mark.parametrize("kind, load, arithmetic, detects", [
    ("lpf_dob", True, "float", True), ("lpf_dob", False, "fixed", True),
    ("flex_kf", True, "float", True), ("flex_kf", True, "fixed", True),
    ("flex_kf", False, "float", False), ("flex_kf", False, "fixed", False),
    ("medob", True, "float", True), ("hosm", True, "float", False),
    ("hosm", False, "float", False)])
def test_lost_feedback_ticks_make_no_collision_and_miss_no_hand(kind, load, arithmetic,
                                                                 detects) -> None:
    """Dropped feedback frames mid-move: the step advances its observer through the lost
    ticks, so n ticks of motion are not read as one tick's acceleration. No collision before
    the hand, the hand detected where the observer detects it (flex_kf without the load
    encoder and hosm hold thresholds above this hand), no fault, every lost tick counted."""
    sc = replace(demo(), duration_s=2.2)
    plant = replace(sc.plant_params(PlantParams()), faults=DROPS)
    cfg = ControllerConfig()
    cfg = replace(cfg, observer=replace(cfg.observer, kind=kind),
                  loop=replace(cfg.loop, use_load_encoder=load, arithmetic=arithmetic))
    res = run_in_process(plant, cfg, sc)
    st = res.loop.stats
    assert not res.loop.faulted and st.lost_ticks == sum(n for _, n in LOST)
    hit = round(plant.contact.start_s * 1000) + 100  # the hand reaches the link at 2.0 s
    if detects:
        assert hit <= st.first_collision_tick <= hit + 20
    else:
        assert st.first_collision_tick < 0


def _replayed_estimates(res, cfg: ControllerConfig, sc, skip: set[int]) -> dict[int, float]:
    """tau_d hat of a fresh step fed the frames the drive made in ``res`` (the injector's
    untampered copies), without the ticks in ``skip``, each later one with its gap."""
    from firmware_py.step import Command, Setpoint, make_controller

    pr = res.hil.injector.pristine
    fid, aid = PROTO.ids["Feedback"], PROTO.ids["FeedbackAux"]
    ticks = sorted(t for t, i in pr if i == fid)
    ctl = make_controller(cfg)
    x, cmd, sp = ctl.initial_state(), Command(), Setpoint()
    out: dict[int, float] = {}
    prev = None
    for t in ticks:
        if t - ticks[0] in skip:
            continue
        f = PROTO.decode("Feedback", pr[(t, fid)])
        la = PROTO.decode("FeedbackAux", pr[(t, aid)])["LoadAngle"]
        fb = Feedback(motor_angle=float(f["MotorAngle"]), motor_speed=float(f["MotorSpeed"]),
                      iq=float(f["Iq"]), load_angle=float(la),
                      gap=1 if prev is None else t - prev)
        prev = t
        sc.setpoint((t - ticks[0]) * cfg.dt, sp)
        ctl.step(x, fb, sp, cmd)
        out[t] = cmd.tau_d_hat
    return out


@pytest.mark.parametrize("index", range(3))
def test_on_drawn_plants_a_bridged_tick_moves_the_estimate_by_less_than_the_threshold(
        index) -> None:
    """Three plants of the commissioning benchmark's draw (seed 11), closed-loop runs with 1
    to 4 lost ticks at 23 phases, the drive holding its set point: a step that saw every
    frame the drive made, and one that bridged the lost ticks, part by less than the
    collision threshold, each observer, float and fixed, with and without the load
    encoder (with the bridge taken out, by 3 to 126 times the threshold)."""
    import random

    from drive.tools.commission.bench import draw_plant
    from firmware_py.tomlconf import from_mapping

    rng = random.Random(11)
    for _ in range(index + 1):
        tables = draw_plant(rng)
    base = from_mapping(PlantParams, tables, "")
    sc = replace(demo(), duration_s=2.0)
    lost = {round(t * 1000) + j for t, n in LOST for j in range(n)}
    for kind, load, arithmetic in (("flex_kf", True, "float"), ("flex_kf", True, "fixed"),
                                   ("medob", True, "float"), ("flex_kf", False, "float"),
                                   ("lpf_dob", False, "float"), ("lpf_dob", True, "fixed")):
        cfg = ControllerConfig()
        cfg = replace(cfg, observer=replace(cfg.observer, kind=kind),
                      loop=replace(cfg.loop, use_load_encoder=load, arithmetic=arithmetic))
        res = run_in_process(replace(sc.plant_params(base), faults=DROPS), cfg, sc)
        assert res.loop.stats.lost_ticks == len(lost)
        every, bridged = (_replayed_estimates(res, cfg, sc, s) for s in (set(), lost))
        threshold = Controller(cfg).threshold  # the fixed twin's is the same
        worst = max(abs(bridged[k] - every[k]) for k in bridged)
        assert worst < threshold, (kind, load, arithmetic, worst, threshold)


def test_feedback_loss_is_a_fault_within_5_ms() -> None:
    sc = demo()
    plant = replace(sc.plant_params(PlantParams()), faults=(parse("kill_hil@0.3"),))
    res = run_in_process(plant, ControllerConfig(), sc)
    f = res.loop.faults[0]
    assert f.reason.startswith("feedback lost: jointsense node 1 sent no complete feedback")
    assert f.tick - 300 <= 5  # the drive's last feedback was tick 299


def test_short_fault_matrix_passes() -> None:
    """The CI matrix: every type in it detected, nothing acted on, complete, non-zero exits."""
    result = bench_faults.run_all(short=True, workers=2, cross=False)
    misses = [r for r in result["faults"] if not bench_faults._passes(r)]
    assert not misses, misses
    by_type = {r["type"]: r for r in result["faults"]}
    assert by_type["replay"]["detected"] and not by_type["replay"]["faulted"]
    assert by_type["kill_controller"]["safe_state_s"] <= 0.020  # the drive's 20 ms watchdog


def test_the_matrix_counts_old_feedback_the_step_took(monkeypatch) -> None:
    """``acted_on`` compares each step's input with the frame the drive sent for that tick:
    with the E2E check taken out, the 12-tick replay at rest is taken and counted."""
    spec = next(s for k, s in bench_faults.CASES if k == "replay" and "value=12" in s)
    assert bench_faults._passes(bench_faults.run_case("replay", spec))
    monkeypatch.setattr(NodeProtocol, "verify",
                        lambda self, name, data, fresh=None: len(data) == self._frames[name][0])
    rec = bench_faults.run_case("replay", spec)
    assert rec["acted_on"] > 0 and not bench_faults._passes(rec)


def test_the_matrix_fails_a_lost_tick_read_as_a_collision(monkeypatch) -> None:
    """``false_collision``: with the step's bridge of lost ticks taken out, the 2 ms drop
    mid-move flags a collision long before the hand, and the case misses."""
    spec = next(s for k, s in bench_faults.CASES if k == "drop" and s.endswith(":0.002"))
    rec = bench_faults.run_case("drop", spec)
    assert not rec["false_collision"] and bench_faults._passes(rec)
    monkeypatch.setattr(Controller, "_bridge", lambda self, x, inp, gap: None)
    rec = bench_faults.run_case("drop", spec)
    assert rec["false_collision"] and not rec["faulted"] and not bench_faults._passes(rec)


def test_a_faulted_demo_exits_non_zero_with_its_report(tmp_path, capsys) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text('faults = [{kind = "jump", start_s = 0.3, value = 0.5}]\n')
    out = tmp_path / "out"
    assert main(["demo", "--plant", str(plant), "--out", str(out)]) == 3
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("result          FAULTED at 0.300 s: motor angle moved")
    report = json.loads((out / "report.json").read_text())
    assert report["result"] == "faulted" and report["exit_code"] == 3
    assert report["faults"][0]["reason"].startswith("motor angle moved")
    rows = (out / "signals.csv").read_text().count("\n") - 1
    assert rows == report["ticks"]


def _wait_for_rows(path, rows: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if spilled_rows(path) > rows:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {rows} rows")


@pytest.mark.parametrize("sig, code, name", [(15, 143, "SIGTERM"), (2, 130, "SIGINT")])
@pytest.mark.parametrize("group", [False, True])
def test_signals_disable_flush_and_report(tmp_path, sig, code, name, group) -> None:
    """To the demo alone, or to its process group as Ctrl-C is (the plot worker then ignores
    SIGINT, and dies of SIGTERM: the demo draws the plot itself)."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "drive.cli", "demo", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=group)
    try:
        _wait_for_rows(out / "signals.csv", 400, 60.0)  # it has started stepping
        (os.killpg if group else os.kill)(proc.pid, sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, stderr
    assert "Traceback" not in stderr
    report = json.loads((out / "report.json").read_text())
    assert report["result"] == name and report["exit_code"] == code
    assert stdout.splitlines()[0].startswith(f"result          stopped by {name}")
    rows = (out / "signals.csv").read_text().count("\n") - 1
    assert rows == report["ticks"] and 0 < rows < 5000
    log = list(can.LogReader(str(out / "bus.log")))
    last_ctl = [m for m in log if m.arbitration_id == PROTO.ids["DriveControl"]][-1]
    assert PROTO.decode("DriveControl", last_ctl.data)["Request"] == 2  # disable sent
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("toml, message", [
    ("[model]\nratio = 1e-9\n", "model.ratio must be in 1..10000"),
    ("[loop]\nrate_hz = 1e9\n", "loop.rate_hz must be in 100..10000 Hz"),
    ("[collision]\nretract_deg = -5.0\n", "collision.retract_deg must be in (0, 90]"),
    ("[observer]\nbandwidth_hz = 600.0\n", "below the loop's Nyquist frequency 500 Hz"),
    ("[limits]\ncurrent = 12.0\n", "above the drive's own limit 10 A"),
    ("[limits]\nposition_max_deg = 400.0\n", "within +-360 deg"),
    ("[limits]\nload_speed = 1e6\n", "limits.load_speed must be in (0, 100]"),
])
def test_unsafe_configurations_are_refused(toml, message, tmp_path, capsys) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    assert main(["demo", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_an_impossible_initial_angle_is_refused(tmp_path, capsys) -> None:
    p = tmp_path / "p.toml"
    p.write_text("[simulation]\ninitial_deg = 1e6\n")
    assert main(["demo", "--plant", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "simulation.initial_deg must be within +-180 deg" in capsys.readouterr().err


frames = st.builds(lambda fid, data, rtr: can.Message(arbitration_id=fid, data=data,
                                                      is_extended_id=False, is_remote_frame=rtr,
                                                      dlc=len(data)),
                   st.one_of(st.integers(0, 0x7FF), st.sampled_from(
                       [0x20, 0x21, 0x22, 0x23, 0x24, 0x25, 0x29, 0x34, 0x3C, 0x00, 0x01,
                        0x701, 0x721])),
                   st.binary(max_size=8), st.booleans())


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, max_size=20))
def test_no_frame_raises_out_of_any_profile(msgs) -> None:
    for name in ("jointsense", "odrive", "mit"):
        base = ControllerConfig()
        prof = make_profile(for_profile(replace(base, drive=replace(
            base.drive, profile=name, watchdog_confirmed=True))))
        prof.check_rates = False
        for m in msgs:
            if m.arbitration_id in prof.rx_ids:
                try:
                    prof.feed(m)
                except Exception as exc:  # the only exception a profile may raise is its verdict
                    from drive.errors import ProtocolError

                    assert isinstance(exc, ProtocolError)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, max_size=30))
def test_random_frames_never_change_the_drives_command(msgs) -> None:
    """Without one valid, sealed, current set point, the emulated drives apply nothing."""
    for name in ("jointsense", "odrive", "mit"):
        p = PlantParams()
        with _hil_end() as bus:
            hil = HilDrive(bus, replace(p, drive=replace(p.drive, profile=name)), 1)
            hil.status.state = ENABLED
            for m in msgs:
                hil.handle(m)
            if name == "jointsense":  # only a sealed set point with the right counter moves it
                assert hil.pending is None or any(
                    PROTO.check_setpoint(m.data, hil.emulation.fresh) is not None for m in msgs)
            hil.advance()
            assert math.isfinite(hil.applied) and abs(hil.applied) <= p.motor.current_limit


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(st.lists(frames, max_size=30))
def test_the_receive_path_never_raises(msgs) -> None:
    ctl, other = virtual_pair()
    try:
        loop = ControlLoop(ctl, ControllerConfig(), hold(1.0, 0.0))
        for m in msgs:
            loop.on_frame(m)  # never raises, whatever the frame
        assert loop.stats.ticks == 0 or not loop.faulted or loop.faults
    finally:
        ctl.shutdown()
        other.shutdown()


def test_an_interrupted_fault_matrix_reports_the_cases_it_finished(
        ctrl_c_after_first, tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    """Ctrl-C in the second case: the first case's row is printed and written to --out,
    marked as interrupted with no verdict, and the exit is 130."""
    from drive.tools.bench import faults

    ctrl_c_after_first(faults, "run_case")
    argv = ["bench", "faults", "--short", "--no-cross", "--workers", "1", "--json",
            "--out", str(tmp_path)]
    assert main(argv) == 130
    out = json.loads(capsys.readouterr().out)
    n = sum(kind in faults.SHORT for kind, _ in faults.CASES)
    assert out["interrupted"] == f"after 1 of {n} cases: no verdict"
    assert out["passed"] is None and [r["type"] for r in out["faults"]] == ["drop"]
    assert out["faults"][0]["detected"] and not out["faults"][0]["crashed"]
    md = (tmp_path / "faults.md").read_text()
    assert f"**Interrupted after 1 of {n} cases: no verdict.**" in md
    assert "| drop |" in md and json.loads((tmp_path / "faults.json").read_text()) == out
