"""The drive protocol over the DBC: frame IDs per node, codec, end-to-end check, bus load.

``dbc/jointsense.dbc`` is the single source of truth; it lists node 1 and this module maps
frame IDs to other nodes: ID = (node_id << 5) | command for drive frames, 0x700 + node_id and
0x720 + node_id for the HIL's ground-truth frames.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources
from typing import Any

import cantools
from cantools.database.can import Database, Message

from drive.errors import ProtocolError

DBC_NODE = 1
TRUTH_MESSAGES = ("HilTruth", "HilTruthState")
CONTROLLER_TX = ("DriveControl", "Setpoint", "Telemetry")
DRIVE_TX = ("Heartbeat", "Feedback", "FeedbackAux", "SensorTorque")


def dbc_path() -> str:
    """Path of the shipped DBC file."""
    return str(resources.files("drive").joinpath("dbc", "jointsense.dbc"))


@functools.cache
def database() -> Database:
    """The DBC, loaded strictly once."""
    db = cantools.database.load_file(dbc_path(), strict=True)
    assert isinstance(db, Database)
    return db


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8 = _crc8_table()


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final xor 0xFF)."""
    crc = 0xFF
    for b in data:
        crc = _CRC8[crc ^ b]
    return crc ^ 0xFF


@dataclass(frozen=True)
class NodeProtocol:
    """Frame IDs and codecs of the drive with ``node_id``."""

    node_id: int = DBC_NODE

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 31:
            raise ProtocolError(f"node id {self.node_id} is out of range 1..31")

    def message(self, name: str) -> Message:
        try:
            return database().get_message_by_name(name)
        except KeyError:
            raise ProtocolError(f"message '{name}' is not in the DBC") from None

    @functools.cached_property
    def ids(self) -> dict[str, int]:
        """Frame ID of every DBC message for this node."""
        out = {}
        for msg in database().messages:
            if msg.name in TRUTH_MESSAGES:
                out[msg.name] = msg.frame_id - DBC_NODE + self.node_id
            else:
                out[msg.name] = (self.node_id << 5) | (msg.frame_id & 0x1F)
        return out

    @functools.cached_property
    def names(self) -> dict[int, str]:
        return {v: k for k, v in self.ids.items()}

    def encode(self, name: str, signals: dict[str, Any], strict: bool = False) -> bytes:
        """Encode; ``strict`` range-checks (at the boundary), the hot path skips it."""
        try:
            return self.message(name).encode(signals, scaling=True, strict=strict)
        except (KeyError, ValueError, cantools.database.EncodeError) as exc:
            raise ProtocolError(f"cannot encode {name}: {exc}") from None

    @functools.cached_property
    def _ranges(self) -> dict[str, tuple[tuple[str, float, float], ...]]:
        return {m.name: tuple((s.name, float(s.minimum), float(s.maximum)) for s in m.signals
                              if s.minimum is not None and s.maximum is not None)
                for m in database().messages}

    def signal_range(self, name: str, signal: str) -> tuple[float, float]:
        """(minimum, maximum) of a signal in the DBC."""
        for sig, lo, hi in self._ranges[name]:
            if sig == signal:
                return lo, hi
        raise ProtocolError(f"signal {name}.{signal} has no range in the DBC")

    def encode_saturated(self, name: str, signals: dict[str, Any]) -> bytes:
        """Hot-path encode with every value clamped to its DBC range (measurements saturate
        like a real sensor instead of wrapping or failing)."""
        for sig, lo, hi in self._ranges[name]:
            v = signals[sig]
            signals[sig] = lo if v < lo else hi if v > hi else v
        return self.message(name).encode(signals, scaling=True, strict=False)

    def decode(self, name: str, data: bytes | bytearray) -> dict[str, Any]:
        try:
            return self.message(name).decode(bytes(data), decode_choices=False)  # type: ignore[return-value]
        except (ValueError, cantools.database.DecodeError) as exc:
            raise ProtocolError(f"cannot decode {name}: {exc}") from None

    def setpoint(self, iq_ref: float, counter: int) -> bytes:
        """The Setpoint frame with its rolling counter and CRC (end-to-end protection)."""
        data = bytearray(self.encode("Setpoint", {"IqRef": iq_ref, "Counter": counter & 0xFF,
                                                  "Checksum": 0}))
        data[3] = self._setpoint_crc(data)
        return bytes(data)

    def check_setpoint(self, data: bytes | bytearray) -> tuple[float, int] | None:
        """(IqRef, Counter) of a Setpoint frame, or None when its length or CRC is wrong."""
        if len(data) != 4 or data[3] != self._setpoint_crc(data):
            return None
        sig = self.decode("Setpoint", data)
        return float(sig["IqRef"]), int(sig["Counter"])

    def _setpoint_crc(self, data: bytes | bytearray) -> int:
        fid = self.ids["Setpoint"]
        return crc8_j1850(bytes((fid & 0xFF, fid >> 8)) + bytes(data[:3]))


def frame_bits(dlc: int) -> int:
    """Worst-case bits of a classic CAN frame with an 11-bit ID, stuffing and 3-bit IFS."""
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def bus_load(bitrate: int = 1_000_000, include_truth: bool = False,
             telemetry_every_ms: int | None = None, include_sensor: bool = False,
             include_aux: bool = True) -> dict[str, Any]:
    """Bus load of one axis from the DBC's cycle times, worst-case bit stuffing; the optional
    frames (FeedbackAux, SensorTorque) as the drive's sensors make it send them."""
    rows = {}
    total = 0.0
    for msg in database().messages:
        if msg.name in TRUTH_MESSAGES and not include_truth:
            continue
        if (msg.name == "SensorTorque" and not include_sensor) or (
                msg.name == "FeedbackAux" and not include_aux):
            continue
        cycle = msg.cycle_time
        if msg.name == "Telemetry" and telemetry_every_ms:
            cycle = telemetry_every_ms
        if not cycle:
            continue
        bits_per_s = frame_bits(msg.length) * 1000.0 / cycle
        rows[msg.name] = {"dlc": msg.length, "cycle_ms": cycle, "bits": frame_bits(msg.length),
                          "load_pct": 100.0 * bits_per_s / bitrate}
        total += bits_per_s
    return {"bitrate": bitrate, "messages": rows, "total_pct": 100.0 * total / bitrate}
