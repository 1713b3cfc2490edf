"""The DBC loads strictly, round-trips, fits the bus budget, and agrees with the code."""

from __future__ import annotations

import ast
import math
import random
from dataclasses import replace
from pathlib import Path

import can
import cantools
import pytest

import drive
import hil
from drive.bus import virtual_pair
from drive.client import DriveClient
from drive.profiles import make_profile
from drive.protocol import (
    E2E_MESSAGES,
    FRESH_MESSAGES,
    NodeProtocol,
    crc8_j1850,
    crc8_register,
    database,
    dbc_path,
    frame_bits,
    load_dbc,
)
from firmware_py.config import ControllerConfig
from firmware_py.step import Command
from hil.params import PlantParams, TorqueSensor
from hil.presets import preset
from hil.server import HilDrive


def test_loads_strictly_from_the_installed_package() -> None:
    db = cantools.database.load_file(dbc_path(), strict=True)
    names = {m.name for m in db.messages}
    assert {"Setpoint", "DriveControl", "Feedback", "FeedbackAux", "Heartbeat", "Telemetry",
            "HilTruth", "HilTruthState"} <= names


@pytest.mark.parametrize("msg", database().messages, ids=lambda m: m.name)
def test_every_message_round_trips_at_its_range_limits(msg) -> None:
    for pick in (lambda s: s.minimum, lambda s: s.maximum):
        values = {s.name: pick(s) for s in msg.signals}
        decoded = msg.decode(msg.encode(values, strict=True), decode_choices=False)
        for s in msg.signals:
            assert decoded[s.name] == pytest.approx(values[s.name], abs=s.scale / 2 + 1e-12)


def test_crc8_j1850_check_value() -> None:
    # the catalogued check value of CRC-8/SAE-J1850 over "123456789"
    assert crc8_j1850(b"123456789") == 0x4B
    # going on from the register after a prefix (the protocol's ID bytes) is the same CRC
    for cut in range(10):
        assert crc8_j1850(b"123456789"[cut:], crc8_register(b"123456789"[:cut])) == 0x4B


def test_seal_covers_the_frame_id() -> None:
    """The E2E checksum is over the node's frame ID and the payload: a frame sealed for node 1
    does not verify as node 2's."""
    data = NodeProtocol(1).setpoint(1.0, 3)
    assert NodeProtocol(1).verify("Setpoint", data, 3)
    assert not NodeProtocol(2).verify("Setpoint", data, 3)
    fid = NodeProtocol(1).ids["Setpoint"]
    assert data[-1] == crc8_j1850(bytes((fid & 0xFF, fid >> 8)) + bytes(4 - 1) + b"\x03"
                                  + data[:-1])


def test_setpoint_end_to_end_protection_rejects_corruption() -> None:
    proto = NodeProtocol(1)
    data = bytearray(proto.setpoint(1.5, 10))
    assert proto.check_setpoint(data, 10) == pytest.approx(1.5)
    data[0] ^= 0x01
    assert proto.check_setpoint(data, 10) is None
    # the CRC covers the frame ID: node 2 does not accept node 1's frame
    assert NodeProtocol(2).check_setpoint(proto.setpoint(1.5, 10), 10) is None


@pytest.mark.parametrize("name", [n for n in E2E_MESSAGES if n != "Sync"])
def test_the_counter_read_from_its_byte_is_the_decoded_one(name) -> None:
    proto, rng = NodeProtocol(1), random.Random(3)
    length = proto.message(name).length
    for _ in range(500):
        data = bytes(rng.randrange(256) for _ in range(length))
        assert proto.counter(name, data) == int(proto.decode(name, data)["Counter"])
    assert proto.counter(name, bytes(length - 1)) is None
    assert proto.counter(name, bytes(length + 1)) is None


@pytest.mark.parametrize("name", sorted(FRESH_MESSAGES))
def test_a_frame_from_another_tick_with_the_same_counter_never_checks(name) -> None:
    """The 1 kHz frames' CRC covers the tick's 32-bit freshness: a replay 16 k ticks old has
    the counter of the tick it is replayed into, and fails the CRC. CRC-8 finds every
    difference within 8 adjacent bits, so no replay under 256 ticks old passes whose carry
    stays there, and of all others, about 1 in 128 to 256 (a collision)."""
    proto = NodeProtocol(1)
    msg = proto.message(name)
    rng = random.Random(7)
    passed = short = 0
    for _ in range(4000):
        t, age = rng.randrange(2**32), 16 * rng.randrange(1, 4096)
        good = proto.seal(name, bytes(rng.randrange(256) for _ in range(msg.length)), t)
        assert proto.verify(name, good, t)
        diff = t ^ (t + age) & 0xFFFFFFFF
        span = diff.bit_length() - (diff & -diff).bit_length() + 1
        if proto.verify(name, good, t + age):
            assert span > 8, (t, age)
            passed += 1
        short += span <= 8
    assert short > 200 and passed <= 4000 / 64
    for age in range(16, 256, 16):  # a replay of the last 256 ticks, from ticks with no carry
        t = rng.randrange(2**24) << 8
        good = proto.seal(name, bytes(msg.length), t)
        assert not proto.verify(name, good, t + age)


def test_a_drive_control_reads_its_hosts_count_back_and_never_checks_an_epoch_away() -> None:
    """A DriveControl sends the low 24 bits of its host's freshness and seals all 32: the
    drive reads the full count back at any later tick, while one with the same low bits
    from 2^24 k ticks away fails its CRC (they differ in the high byte alone). A frame
    sealed before any feedback stands for no count, and a count whose low bits are all ones
    is still read as a count."""
    proto = NodeProtocol(1)
    for count in (0, 5, 0x00FFFFF0, 0x00FFFFFF, 0x12345678):
        data = proto.control(1, 3, count, 20)
        for later in (0, 1, 20, 1000):
            sig, seen = proto.check_control(data, count + later)
            assert seen == count and int(sig["Request"]) == 1 and int(sig["WatchdogMs"]) == 20
        for k in range(1, 256):
            assert proto.check_control(data, (count + (k << 24)) & 0xFFFFFFFF) is None
    sig, seen = proto.check_control(proto.control(0, 1, None), 0x0ABCDEF0)
    assert seen is None and int(sig["Request"]) == 0
    assert proto.check_control(proto.control(1, 3, 5)[:-1], 5) is None


@pytest.mark.parametrize("name", E2E_MESSAGES)
def test_every_e2e_frame_detects_any_single_and_double_bit_error(name) -> None:
    proto = NodeProtocol(1)
    msg = proto.message(name)
    assert msg.signals[-1].name == "Checksum" and msg.signals[-1].start == 8 * msg.length - 8
    assert name == "Sync" or any(s.name == "Counter" and s.length == 4 for s in msg.signals)
    fresh = 0x12345678 if name in FRESH_MESSAGES else None
    good = proto.seal(name, bytes(range(1, msg.length + 1)), fresh)
    assert proto.verify(name, good, fresh) and not proto.verify(name, good[:-1], fresh)
    bits = 8 * msg.length
    for i in range(bits):
        for j in range(i, bits):
            bad = bytearray(good)
            bad[i // 8] ^= 1 << (i % 8)
            if j != i:
                bad[j // 8] ^= 1 << (j % 8)
            assert not proto.verify(name, bad, fresh)


def test_node_addressing_keeps_axes_apart() -> None:
    ids = [set(NodeProtocol(n).ids.values()) for n in range(1, 32)]
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            assert not ids[a] & ids[b]
    assert NodeProtocol(1).ids["Setpoint"] == 0x22
    assert NodeProtocol(5).ids["Setpoint"] == (5 << 5) | 2


def test_bus_load_of_one_axis_is_under_40_percent() -> None:
    # 4-byte set point + 8-byte feedback + 7-byte aux at 1 kHz, telemetry 100 Hz, heartbeat
    # and 5-byte sync 10 Hz
    by_hand = (95 + 135 + 125) * 1000 + 135 * 100 + (135 + 105) * 10
    assert frame_bits(8) == 135 and frame_bits(4) == 95 and frame_bits(7) == 125
    assert frame_bits(5) == 105
    load = make_profile(ControllerConfig()).bus_load()
    assert load["total_pct"] == pytest.approx(100 * by_hand / 1e6)
    assert load["total_pct"] < 40.0
    # the profile's budget is the DBC's cycle times
    for name, row in load["messages"].items():
        cycle_ms = database().get_message_by_name(name).cycle_time
        assert row["per_tick"] == pytest.approx(1.0 / cycle_ms)


def _signal_names_used_in_code() -> set[str]:
    """Signal names the code spells out: keys of signal dicts and ``sig["Name"]`` lookups."""
    used: set[str] = set()

    def signal_like(node: ast.AST | None) -> bool:
        return (isinstance(node, ast.Constant) and isinstance(node.value, str)
                and node.value[:1].isupper() and node.value.isidentifier())

    for pkg in (drive, hil):
        for path in Path(pkg.__file__).parent.rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Dict) and node.keys and all(map(signal_like, node.keys)):
                    used.update(k.value for k in node.keys)  # type: ignore[union-attr]
                elif isinstance(node, ast.Subscript) and signal_like(node.slice):
                    used.add(node.slice.value)  # type: ignore[attr-defined]
    return used


def test_every_name_the_code_uses_is_in_the_dbc() -> None:
    used = _signal_names_used_in_code()
    dbs = [load_dbc(p.name) for p in Path(dbc_path()).parent.glob("*.dbc")]
    names = {m.name for db in dbs for m in db.messages}
    signals = {s.name for db in dbs for m in db.messages for s in m.signals}
    assert {"IqRef", "MotorAngle", "ExternalTorque"} <= used
    unknown = used - signals - names
    assert not unknown, f"code uses signal names missing from the DBC: {sorted(unknown)}"


def test_frames_the_code_sends_decode_with_every_signal() -> None:
    """Every frame sent by the HIL and the client decodes strictly with all its signals."""
    ctl_bus, hil_bus = virtual_pair()
    try:
        client = DriveClient(ctl_bus, preset("puma").controller_config())  # needs the sensor
        sensed = PlantParams(torque_sensor=TorqueSensor(present=True))  # sends SensorTorque too
        hil_drive = HilDrive(hil_bus, sensed, 1)
        seen = set()

        def decode(bus: can.BusABC) -> None:
            while (msg := bus.recv(timeout=0.0)) is not None:
                m = database().get_message_by_frame_id(msg.arbitration_id)
                sig = m.decode(msg.data, decode_choices=False)
                assert set(sig) == {s.name for s in m.signals}
                assert all(math.isfinite(float(v)) for v in sig.values())
                seen.add(m.name)
                client.feed(msg)

        hil_drive.publish()
        decode(ctl_bus)
        client.send_control("enable")
        client.send_setpoint(0.5)  # answers the feedback just taken
        client.send_telemetry(Command(tau_d_hat=3.0, collision=True))
        decode(hil_bus)
        assert seen == {m.name for m in database().messages}
    finally:
        ctl_bus.shutdown()
        hil_bus.shutdown()


def test_client_ignores_truth_and_its_own_frames() -> None:
    proto = NodeProtocol(1)
    ctl_bus, other = virtual_pair()
    try:
        client = DriveClient(ctl_bus, ControllerConfig())
        for name in ("HilTruth", "HilTruthState", "Setpoint", "DriveControl", "Telemetry"):
            assert not client.accepts(proto.ids[name])
            data = bytes(proto.message(name).length)
            frame = can.Message(arbitration_id=proto.ids[name], data=data)
            assert client.feed(frame) is False
        assert client.fb.motor_angle == 0.0
    finally:
        ctl_bus.shutdown()
        other.shutdown()


def test_bus_load_with_the_torque_sensor_frame() -> None:
    """SensorTorque (4 bytes, 1 kHz) is sent only by a drive with a sensor; the seed 001
    joints have no load encoder, so their axis stays under 40 % too."""
    base = preset("puma").controller_config()
    load = make_profile(base).bus_load()
    assert load["messages"]["SensorTorque"]["per_tick"] == 1.0
    assert "SensorTorque" not in make_profile(ControllerConfig()).bus_load()["messages"]
    no_aux = replace(base, loop=replace(base.loop, use_load_encoder=False))
    assert make_profile(no_aux).bus_load()["total_pct"] < 40.0
