"""Drive profiles: their DBCs, ODrive's own definitions, and each profile against the HIL's
emulation of that drive (watchdog, Estop, clear-errors, state, rates, packing, node filter)."""

from __future__ import annotations

import math
from dataclasses import replace

import can
import cantools
import pytest

from drive.bus import virtual_pair
from drive.cli import main
from drive.client import DriveClient
from drive.errors import ConfigError, ProtocolError
from drive.profiles import PROFILES, for_profile, make_profile
from drive.profiles.mit import ENTER, MitCodec, actuators, to_float, to_uint
from drive.profiles.odrive import (
    AXIS_ERRORS_05,
    AXIS_STATES,
    ODRIVE_ERRORS_06,
    dbc_name,
    heartbeat_layout,
    odrive_dbc,
)
from drive.protocol import dbc_path, frame_bits, load_dbc
from drive.scenario import hold
from drive.sim import run_in_process
from firmware_py.config import ControllerConfig
from firmware_py.step import Command
from hil.params import PlantParams
from hil.server import ENABLED, FAULT, FAULT_RANGE, HilDrive

DBCS = ("jointsense.dbc", "odrive-0.5.dbc", "odrive-0.6.dbc", "mit.dbc")


def _cfg(profile: str, **drive) -> ControllerConfig:
    c = ControllerConfig()
    return for_profile(replace(c, drive=replace(c.drive, profile=profile,
                                                watchdog_confirmed=True, **drive)))


def _plant(profile: str, **drive) -> PlantParams:
    p = PlantParams()
    return replace(p, drive=replace(p.drive, profile=profile, **drive))


class Pair:
    """A client and a HIL drive of one profile on a fresh virtual bus, stepped by hand."""

    def __init__(self, profile: str, cfg_drive: dict | None = None, **plant_drive) -> None:
        self.ctl_bus, self.hil_bus = virtual_pair()
        self.cfg = _cfg(profile, **(cfg_drive or {}))
        self.hil = HilDrive(self.hil_bus, _plant(profile, **plant_drive), self.cfg.loop.node_id)
        self.client = DriveClient(self.ctl_bus, self.cfg)
        self.client.profile.check_rates = False
        self.sent: list[can.Message] = []

    def send(self, request: str, *args) -> None:
        frames = getattr(self.client, request)(*args)
        self.sent += frames
        self.hil.poll(0.0)
        while (msg := self.hil_bus.recv(timeout=0.0)) is not None:
            self.hil.handle(msg)

    def tick(self, iq: float | None) -> bool:
        """One HIL tick: publish, the client reads, optionally answers with ``iq``."""
        self.hil.publish()
        complete = False
        while (msg := self.ctl_bus.recv(timeout=0.0)) is not None:
            if self.client.accepts(msg.arbitration_id):
                complete |= self.client.feed(msg)
        if iq is not None:
            self.sent += self.client.send_setpoint(iq)
        self.hil.poll(0.0)
        self.hil.advance()
        return complete

    def close(self) -> None:
        self.ctl_bus.shutdown()
        self.hil_bus.shutdown()


@pytest.fixture(params=["jointsense", "odrive", "mit"])
def pair(request):
    p = Pair(request.param)
    yield p
    p.close()


@pytest.mark.parametrize("name", DBCS)
def test_every_dbc_loads_strictly(name) -> None:
    db = cantools.database.load_file(dbc_path(name), strict=True)
    assert db.messages


def test_frames_each_profile_sends_decode_with_its_dbc(pair) -> None:
    name = pair.client.profile.name
    dbcs = {"jointsense": ("jointsense.dbc",), "odrive": ("odrive-0.6.dbc",),
            "mit": ("mit.dbc",)}[name]
    pair.send("send_control", "start")
    pair.send("send_control", "enable")
    for _ in range(3):
        pair.tick(0.5)
    pair.sent += pair.client.send_telemetry(Command(tau_d_hat=2.0))
    pair.send("send_control", "clear_errors")
    pair.send("send_control", "disable")
    special = {bytes.fromhex("FFFFFFFFFFFFFF" + b) for b in ("FC", "FD", "FE")}
    for msg in pair.sent:
        if msg.is_remote_frame or bytes(msg.data) in special:
            continue
        fid = msg.arbitration_id & (0x1F if name == "odrive" else 0x7FF)
        if name == "jointsense":
            fid = (fid & 0x1F) | 0x20
        m = load_dbc(dbcs[0]).get_message_by_frame_id(fid)
        assert m.length == len(msg.data)
        sig = m.decode(bytes(msg.data), decode_choices=False)
        assert set(sig) == {s.name for s in m.signals}
        assert all(math.isfinite(float(v)) for v in sig.values())


def test_odrive_messages_follow_can_simple() -> None:
    """IDs, lengths and signal layouts of every message used, both firmware lines."""
    want = {"Heartbeat": (1, 8), "Estop": (2, 0), "Set_Axis_State": (7, 4),
            "Get_Encoder_Estimates": (9, 8), "Set_Controller_Mode": (11, 8),
            "Set_Input_Torque": (14, 4), "Set_Limits": (15, 8), "Get_Iq": (20, 8),
            "Get_Bus_Voltage_Current": (23, 8)}
    for fw in ("0.5", "0.6"):
        db = odrive_dbc(fw)
        for name, (cmd, dlc) in want.items():
            m = db.get_message_by_name(name)
            assert (m.frame_id, m.length) == (cmd, dlc)
            for s in m.signals:
                assert s.byte_order == "little_endian"
        enc = db.get_message_by_name("Get_Encoder_Estimates")
        assert enc.encode({"Pos_Estimate": 1.5, "Vel_Estimate": -2.0}) == bytes.fromhex(
            "0000c03f000000c0")  # IEEE float32, little-endian
        hb = db.get_message_by_name("Heartbeat")
        assert [(s.name, s.start, s.length) for s in hb.signals][:2] == [
            ("Axis_Error", 0, 32), ("Axis_State", 32, 8)]
    hb5 = [(s.start, s.length) for s in odrive_dbc("0.5").get_message_by_name(
        "Heartbeat").signals[2:]]
    assert hb5 == [(40, 1), (48, 1), (56, 1), (63, 1)]
    hb6 = [(s.name, s.start, s.length) for s in odrive_dbc("0.6").get_message_by_name(
        "Heartbeat").signals[2:]]
    assert hb6 == [("Procedure_Result", 40, 8), ("Trajectory_Done_Flag", 48, 1)]
    assert odrive_dbc("0.5").get_message_by_name("Clear_Errors").length == 0
    assert odrive_dbc("0.6").get_message_by_name("Clear_Errors").length == 1
    assert odrive_dbc("0.6").get_message_by_name("Get_Torques").frame_id == 0x1C
    err = odrive_dbc("0.6").get_message_by_name("Get_Error")
    assert [(s.name, s.start, s.length) for s in err.signals] == [
        ("Active_Errors", 0, 32), ("Disarm_Reason", 32, 32)]
    # 0.5.6 motor errors above bit 31 decode (ODrive's own DBC declares 32 of the 64 bits)
    motor = odrive_dbc("0.5").get_message_by_name("Get_Motor_Error")
    word = (1 << 35) | (1 << 33) | 0x8
    assert motor.decode(word.to_bytes(8, "little"))["Motor_Error"] == word


def test_odrive_codes_match_odrive_enums() -> None:
    import odrive.enums as enums  # a test-only dependency: ODrive's own definitions

    assert {e.value: e.name for e in enums.ODriveError} == ODRIVE_ERRORS_06
    assert {e.value: e.name for e in enums.AxisError} == AXIS_ERRORS_05
    states = {e.name: e.value for e in enums.AxisState}
    for value, name in AXIS_STATES.items():
        assert states[name] == value
    for fw in ("0.5", "0.6"):  # every state the DBC names (a probe lists a homing drive too)
        sig = odrive_dbc(fw).get_message_by_name(dbc_name("Heartbeat", fw)).get_signal_by_name(
            "Axis_State")
        assert {int(v): str(n) for v, n in sig.choices.items()} == AXIS_STATES
    assert {e.name: e.value for e in enums.ControlMode}["TORQUE_CONTROL"] == 1
    assert {e.name: e.value for e in enums.InputMode}["PASSTHROUGH"] == 1
    assert max(e.value for e in enums.MotorError) >= 1 << 32  # why Motor_Error is 64 bits


def test_odrive_ids_follow_the_node() -> None:
    c = ControllerConfig()
    cfg = replace(c, loop=replace(c.loop, node_id=5, use_load_encoder=False),
                  drive=replace(c.drive, profile="odrive", watchdog_confirmed=True))
    prof = make_profile(cfg)
    assert prof.enable()[0].arbitration_id == (5 << 5) | 0x07
    assert prof.command(1.0)[0].arbitration_id == (5 << 5) | 0x0E


def test_heartbeat_layout_tells_the_firmware() -> None:
    assert heartbeat_layout(bytes([0, 0, 0, 0, 8, 0, 0, 0x80])) == "0.5"
    assert heartbeat_layout(bytes([0, 0, 0, 0, 8, 4, 1, 0])) == "0.6"
    assert heartbeat_layout(bytes([0, 0, 0, 0, 8, 0, 0, 0])) is None


def test_odrive_firmware_detected_from_get_version_and_heartbeat() -> None:
    for fw in ("0.5", "0.6"):
        p = Pair("odrive", {"firmware": "auto"}, firmware=fw)
        try:
            p.send("send_control", "start")
            p.send("send_control", "enable")
            while (msg := p.ctl_bus.recv(timeout=0.0)) is not None:
                p.client.feed(msg)
            for _ in range(250):
                p.tick(0.0)
            prof = p.client.profile
            assert prof.version_answered == (fw == "0.6")
            assert prof.fw == fw
        finally:
            p.close()


def _enabled_run(pair: Pair, ticks: int = 50, iq: float = 0.5) -> None:
    pair.send("send_control", "start")
    pair.send("send_control", "enable")
    for _ in range(ticks):
        pair.tick(iq)
    assert pair.hil.status.state == ENABLED and pair.hil.u.torque_on


def test_watchdog_takes_torque_off_within_its_timeout(pair) -> None:
    _enabled_run(pair)
    wd = pair.hil.status.watchdog_ticks
    assert wd == 20  # 20 ms at 1 kHz
    on = []
    for _ in range(wd + 1):
        pair.tick(None)  # the controller is gone
        on.append(pair.hil.u.torque_on)
    assert on.index(False) <= wd - 1  # off within the timeout, and it stays off
    assert not any(on[on.index(False):])
    latched = pair.client.profile.name != "mit"  # MIT limps until the next command
    assert (pair.hil.status.state == FAULT) == latched
    pair.tick(0.5)
    pair.tick(0.5)
    assert pair.hil.u.torque_on == (not latched)


def test_estop_takes_torque_off(pair) -> None:
    _enabled_run(pair)
    pair.send("send_control", "estop")
    pair.tick(0.5)
    assert not pair.hil.u.torque_on


def test_odrive_estop_latches_until_clear_errors() -> None:
    for profile in ("odrive",):
        p = Pair(profile)
        try:
            _enabled_run(p)
            p.send("send_control", "estop")
            p.tick(0.5)
            assert not p.hil.u.torque_on
            p.send("send_control", "enable")  # refused while the error latches
            p.tick(0.5)
            assert not p.hil.u.torque_on
            p.send("send_control", "clear_errors")
            p.send("send_control", "enable")
            p.tick(0.5)
            p.tick(0.5)
            assert p.hil.u.torque_on
        finally:
            p.close()


def test_odrive_set_limits_with_a_nan_or_negative_current_is_refused() -> None:
    """A NaN limit made every torque pass the range check (abs(iq) > nan is false)."""
    from drive.profiles.odrive import dbc_name
    from drive.protocol import codec

    p = Pair("odrive")
    try:
        _enabled_run(p)
        emu = p.hil.emulation
        limit = emu.current_limit
        m = emu.db.get_message_by_name(dbc_name("Set_Limits", emu.fw))
        for n, bad in enumerate((math.nan, -1.0, math.inf), 1):
            data = codec(m).encode({"Velocity_Limit": 10.0, "Current_Limit": bad})
            p.hil.handle(can.Message(arbitration_id=emu.ids["Set_Limits"], data=data,
                                     is_extended_id=False))
            assert emu.current_limit == limit and p.hil.status.bad_frames == n, bad
        p.tick(1.2 * limit)  # a set point beyond the limit is still refused and latched
        p.tick(0.5)
        assert p.hil.status.faults & FAULT_RANGE and not p.hil.u.torque_on
    finally:
        p.close()


def test_odrive_errors_and_state_reach_the_host() -> None:
    p = Pair("odrive")
    try:
        _enabled_run(p, ticks=120)
        assert p.client.profile.status.state == "enabled"
        p.send("send_control", "estop")
        for _ in range(101):
            p.tick(0.0)
        st = p.client.profile.status
        assert st.state == "fault" and "ESTOP_REQUESTED" in st.error_text
        assert p.client.fb.drive_fault
        p.send("send_control", "clear_errors")
        for _ in range(101):
            p.tick(0.0)
        assert p.client.profile.status.state == "disabled" and not p.client.fb.drive_fault
    finally:
        p.close()


def test_torque_refused_when_not_closed_loop() -> None:
    p = Pair("odrive")
    try:
        p.send("send_control", "start")
        for _ in range(20):  # never enabled: IDLE
            p.tick(2.0)
        assert p.hil.x.iq == pytest.approx(0.0, abs=1e-9) and p.hil.applied == 0.0
    finally:
        p.close()
    p = Pair("odrive")
    try:
        p.send("send_control", "enable")  # closed loop, but never set to torque control
        for _ in range(20):
            p.tick(2.0)
        assert p.hil.applied == 0.0
    finally:
        p.close()


def test_a_drive_in_the_wrong_state_faults_the_run(monkeypatch) -> None:
    """The host stops when the drive reports it is not enabled: a faulted run, disable sent."""
    from drive.loop import ControlLoop

    def start_only(self) -> None:
        self._hb_at_hello = self.client.profile.status.heartbeats
        self._log_all(self.client.send_control("start"))  # never enable

    monkeypatch.setattr(ControlLoop, "hello", start_only)
    res = run_in_process(_plant("odrive"), _cfg("odrive"), hold(1.0, 10.0))
    assert res.loop.faulted
    assert "odrive drive node 1 is disabled: expected enabled" in res.loop.faults[0].reason
    assert res.loop.faults[0].t <= 0.25  # two heartbeats, 100 ms apart


def test_too_slow_encoder_rate_is_a_clear_error() -> None:
    prof = make_profile(_cfg("odrive"))
    db = odrive_dbc("0.6")
    iq = db.get_message_by_name("Get_Iq").encode({"Iq_Setpoint": 0.0, "Iq_Measured": 0.0})
    enc = db.get_message_by_name("Get_Encoder_Estimates").encode(
        {"Pos_Estimate": 0.0, "Vel_Estimate": 0.0})
    with pytest.raises(ProtocolError, match=r"every 10\.0 ms.*encoder_msg_rate_ms = 1"):
        for k in range(30):
            prof.feed(can.Message(arbitration_id=0x34, data=iq, timestamp=0.01 * k))
            prof.feed(can.Message(arbitration_id=0x29, data=enc, timestamp=0.01 * k))
    prof = make_profile(_cfg("odrive"))
    with pytest.raises(ProtocolError, match=r"no Get_Iq.*iq_msg_rate_ms = 1"):
        for k in range(40):
            prof.feed(can.Message(arbitration_id=0x29, data=enc, timestamp=0.001 * k))


def test_hil_sends_cyclic_messages_at_their_configured_rates() -> None:
    p = Pair("odrive", encoder_ms=10, heartbeat_ms=50, iq_ms=10)
    try:
        seen: dict[int, int] = {}
        for _ in range(100):
            p.hil.publish()
            while (msg := p.ctl_bus.recv(timeout=0.0)) is not None:
                seen[msg.arbitration_id] = seen.get(msg.arbitration_id, 0) + 1
            p.hil.advance()
        assert seen[0x29] == 10 and seen[0x34] == 10 and seen[0x21] == 2
    finally:
        p.close()


def test_hil_answers_rtr_requests() -> None:
    p = Pair("odrive", bus_voltage_ms=0)
    try:
        p.hil.sense()
        p.ctl_bus.send(can.Message(arbitration_id=0x37, is_remote_frame=True, dlc=8,
                                   is_extended_id=False))
        p.hil.poll(0.0)
        msg = p.ctl_bus.recv(timeout=0.0)
        assert msg is not None and msg.arbitration_id == 0x37
        sig = odrive_dbc("0.6").get_message_by_name("Get_Bus_Voltage_Current").decode(msg.data)
        assert sig["Bus_Voltage"] == pytest.approx(24.0)
    finally:
        p.close()


def test_mit_packing_at_the_range_limits_and_clamping() -> None:
    act = actuators()["AK80-9"]
    codec = MitCodec(act)
    assert (act.p_max, act.v_max, act.t_max, act.kp_max, act.kd_max) == (12.5, 50, 18, 500, 5)
    top = codec.pack_command(12.5, 50.0, 500.0, 5.0, 18.0)
    assert top == bytes.fromhex("ffffffffffffffff")
    assert codec.pack_command(-12.5, -50.0, 0.0, 0.0, -18.0) == bytes(8)
    assert codec.pack_command(99.0, 1e3, 1e4, 50.0, 1e3) == top  # clamped before packing
    mid = codec.unpack_command(codec.pack_command(0.0, 0.0, 250.0, 2.5, 0.0))
    assert mid["Position"] == pytest.approx(0.0, abs=25 / 65535)
    assert mid["Kp"] == pytest.approx(250.0, abs=500 / 4095)
    assert to_uint(0.0, -18.0, 18.0, 12) == 2048  # (0 + 18) 4095 / 36, rounded
    assert to_float(4095, -18.0, 18.0, 12) == 18.0
    with pytest.raises(ProtocolError):
        to_uint(math.nan, -1.0, 1.0, 12)
    reply = codec.pack_reply(3, 12.5, -50.0, 0.0, 75, 0)
    assert len(reply) == 8 and reply[0] == 3 and reply[1:3] == b"\xff\xff"
    assert len(MitCodec(actuators()["hil"]).pack_reply(3, 0.0, 0.0, 0.0)) == 7


@pytest.mark.parametrize("model", sorted(actuators()))
def test_a_mit_torque_at_a_limit_is_packed_within_it(model) -> None:
    """The torque field's 12-bit code nearest a limit can lie above it, and a drive refuses
    a command above its limit: the torque is rounded toward zero there."""
    codec = MitCodec(actuators()[model])
    t_max = codec.act.t_max
    for top in (t_max * k / 1009 for k in range(1, 1010)):
        for t in (top, -top):
            back = codec.unpack_command(codec.pack_command(0.0, 0.0, 0.0, 0.0, t))["Torque"]
            assert abs(back) <= top and abs(back - t) < 2 * t_max / 4095, (t, back)
    for t in (1e-5 * t_max, -1e-5 * t_max):  # within half a code of zero: not across it
        back = codec.unpack_command(codec.pack_command(0.0, 0.0, 0.0, 0.0, t))["Torque"]
        assert back * t > 0 and abs(back) <= t_max / 4095, (t, back)


def test_the_hil_applies_a_mit_command_at_its_current_limit() -> None:
    pair = Pair("mit")
    try:
        lim = pair.hil.params.motor.current_limit
        pair.send("send_control", "enable")
        pair.tick(None)
        pair.tick(-lim)  # the saturated command is applied, not refused
        assert pair.hil.status.bad_frames == 0 and pair.hil.applied < -0.99 * lim
    finally:
        pair.close()


def test_mit_position_wraps_and_is_unwrapped() -> None:
    """The HIL actuator's position wraps over +-12.5 rad; the profile follows the motor
    through three wraps to within one position LSB."""
    p = Pair("mit")
    try:
        p.send("send_control", "enable")
        p.tick(0.0)
        lsb = 25.0 / 65535
        for _ in range(100):
            p.hil.x.th_m += 0.8  # 0.8 rad per tick: well inside half the span
            assert p.tick(0.0)
            assert p.client.fb.motor_angle == pytest.approx(p.hil.sensors.motor_angle,
                                                            abs=2 * lsb)
        assert p.client.fb.motor_angle > 75.0
    finally:
        p.close()


def test_a_reply_from_the_wrong_node_is_ignored() -> None:
    prof = make_profile(_cfg("mit"))
    codec = prof.codec
    assert not prof.feed(can.Message(arbitration_id=0, data=codec.pack_reply(2, 1.0, 0.0, 0.0)))
    assert prof.foreign == 1 and prof.fb.motor_angle == 0.0
    assert prof.feed(can.Message(arbitration_id=0, data=codec.pack_reply(1, 1.0, 0.0, 0.0)))
    assert prof.fb.motor_angle == pytest.approx(1.0, abs=1e-3)
    assert not prof.feed(can.Message(arbitration_id=0, data=b"\x01\x02"))  # wrong length
    assert prof.rejected == 1
    # ODrive: a frame of another node never reaches the profile
    ends = virtual_pair()
    try:
        od = DriveClient(ends[0], _cfg("odrive"))
        assert not od.accepts((2 << 5) | 0x09) and od.accepts((1 << 5) | 0x09)
    finally:
        for bus in ends:
            bus.shutdown()


def test_bus_load_per_profile() -> None:
    loads = {name: make_profile(_cfg(name)).bus_load() for name in PROFILES}
    js = loads["jointsense"]
    assert js["frames_per_tick"] == pytest.approx(3.0 + 0.1 + 0.02)  # with FeedbackAux, Sync
    assert loads["odrive"]["frames_per_tick"] == pytest.approx(3.01)
    assert loads["mit"]["frames_per_tick"] == pytest.approx(2.0)
    want = (frame_bits(4) + 2 * frame_bits(8)) * 1000 + frame_bits(8) * 10
    assert loads["odrive"]["total_pct"] == pytest.approx(100.0 * want / 1e6)


@pytest.mark.parametrize("argv, message", [
    (["demo", "--drive", "canopen"], "unknown drive profile 'canopen'"),
    (["demo", "--drive", "odrive", "--firmware", "0.4"], "unknown firmware '0.4'"),
    (["demo", "--drive", "mit", "--actuator", "AK99"], "unknown MIT actuator model 'AK99'"),
    (["demo", "--drive", "mit", "--actuator", "AK80-9"], "beyond its +-12.5 rad position"),
    (["demo", "--firmware", "0.5"], "--firmware applies to the odrive profile only, and "
     "this drive is jointsense"),
    (["demo", "--drive", "odrive", "--actuator", "AK80-9"], "--actuator applies to the mit "
     "profile only"),
    (["hil", "--drive", "mit", "--firmware", "0.6", "-i", "virtual", "-c", "x", "--duration",
      "0.01"], "--firmware applies to the odrive profile only, and this drive is mit"),
    (["hil", "--drive", "mit", "--actuator", "AK99", "-i", "virtual", "-c", "x",
      "--duration", "0.01", "--start-timeout", "0.01"], "unknown MIT actuator model"),
    (["run", "-i", "virtual", "-c", "nobody-here", "--drive", "odrive", "--start-timeout",
      "0.3"], "no complete feedback from drive node 1 within 0.3 s (no Get_Encoder_Estimates"),
    (["run", "-i", "virtual", "-c", "nobody-here", "--drive", "mit", "--lockstep",
      "--start-timeout", "0.3"], "no reply from MIT actuator 1"),
])
def test_bad_drive_input_is_one_line_and_exit_2(argv, message, capsys, tmp_path) -> None:
    assert main([*argv, *(["--out", str(tmp_path)] if argv[0] != "hil" else [])]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert message in lines[-1] and all(ln.startswith("warning:") for ln in lines[:-1])


def test_a_current_limit_beyond_the_frame_is_refused(tmp_path, capsys) -> None:
    cfg = tmp_path / "c.toml"
    strong = tmp_path / "p.toml"
    strong.write_text("[motor]\ncurrent_limit = 30.0\n")  # the drive would take it
    cfg.write_text("[limits]\ncurrent = 19.0\n[drive]\nprofile = \"mit\"\n")
    argv = ["demo", "--config", str(cfg), "--plant", str(strong), "--out", str(tmp_path)]
    assert main(argv) == 2
    assert "beyond the mit command frame's range" in capsys.readouterr().err
    cfg.write_text("[limits]\ncurrent = 25.0\n")  # the jointsense Setpoint carries 20 A
    assert main(argv) == 2
    assert "beyond the jointsense command frame's range 20 A" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="is the actuator's own ID"):
        make_profile(_cfg("mit", host_id=1))


def test_no_load_encoder_profile_runs_motor_only() -> None:
    assert not _cfg("odrive").loop.use_load_encoder
    assert not _cfg("mit").loop.use_load_encoder
    assert _cfg("jointsense").loop.use_load_encoder
    c = ControllerConfig()
    medob = replace(c, observer=replace(c.observer, kind="medob"),
                    drive=replace(c.drive, profile="odrive"))
    with pytest.raises(ConfigError, match="needs the load encoder"):
        run_in_process(_plant("odrive"), medob, hold(0.1, 0.0))


def test_mit_enter_motor_mode_frame() -> None:
    assert make_profile(_cfg("mit")).enable()[0].data == bytearray(ENTER)


def test_bench_accuracy_runs_a_sensor_set_over_a_drive_profile() -> None:
    from drive.errors import UsageError
    from drive.tools.bench import accuracy

    assert accuracy.split_set("motor_only@odrive") == (False, "odrive")
    assert accuracy.split_set("load_encoder") == (True, "jointsense")
    assert accuracy.bench_config("lpf_dob", "motor_only@mit").drive.profile == "mit"
    assert accuracy.bars_of("motor_only@odrive") == accuracy.BARS["motor_only"]
    with pytest.raises(UsageError, match="unknown sensor set"):
        accuracy.split_set("both@odrive")


def test_a_sessions_missed_commands_are_its_own_and_survive_the_counters_wrap() -> None:
    """The drive counts missed commands per host session in a wrapping byte; the host sums
    its differences. A second host's run reports its own misses, not the first one's."""
    p = Pair("jointsense")
    try:
        _enabled_run(p, ticks=10)
        for k in range(290):  # 3 misses, each a tick without a set point (within the watchdog)
            p.tick(None if k in (5, 6, 150) else 0.5)
        assert p.client.profile.status.missed_commands == 3 == p.hil.status.missed
        p.send("send_control", "disable")
        for _ in range(30):  # quiet for longer than the watchdog: the session has ended
            p.tick(None)
        p.client = DriveClient(p.ctl_bus, p.cfg)  # a new host
        p.client.profile.check_rates = False
        _enabled_run(p, ticks=10)
        for k in range(200):
            p.tick(None if k == 20 else 0.5)
        assert p.client.profile.status.heartbeats >= 2
        assert p.client.profile.status.missed_commands == 1 and p.hil.status.missed == 4
    finally:
        p.close()


def test_the_hosts_missed_count_reads_the_wrap_and_a_restarted_count() -> None:
    prof = make_profile(_cfg("jointsense"))
    since = prof._missed_since
    assert since(250, 1) == 250  # the first heartbeat: the session's count so far
    assert since(4, 2) == 10  # wrapped past 255
    assert since(4, 3) == 0
    assert since(1, 4) == 1  # fell, heartbeats in a row: the drive's count restarted
    assert since(200, 7) == 199  # heartbeats lost in between: a large rise is a rise


def test_a_joining_hosts_enable_waits_for_a_feedback_and_goes_with_its_set_point() -> None:
    """A host joining a running drive sends a ``none`` at once and holds its enable for the
    freshness of the next feedback (``docs/faults.md``): the enable and that tick's set point
    arrive together, so the tick is commanded, not missed; the next one without a set point
    is missed."""
    p = Pair("jointsense")
    try:
        p.hil.publish()  # the drive runs with its stage off; the host has no Sync yet
        p.send("send_control", "start")
        p.send("send_control", "enable")  # the hello: a none goes, the enable is held
        p.hil.advance()
        st = p.hil.status
        assert st.state != ENABLED and st.missed == 0 and st.refused_control == 0
        assert p.tick(0.5)  # the Sync and feedback: the enable goes ahead of the set point
        assert st.state == ENABLED and st.commanded == 1 and st.missed == 0
        p.tick(None)
        assert st.missed == 1 and st.uncommanded == 1
        p.tick(0.5)
        assert st.commanded == 2 and st.missed == 1
    finally:
        p.close()
