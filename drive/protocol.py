"""The drive protocol over the DBC: frame IDs per node, codec, end-to-end check, bus load.

``dbc/jointsense.dbc`` is the single source of truth; it lists node 1 and this module maps
frame IDs to other nodes: ID = (node_id << 5) | command for drive frames, 0x700 + node_id and
0x720 + node_id for the HIL's ground-truth frames.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from importlib import resources
from typing import Any

import cantools
from cantools.database.can import Database, Message

from drive.codec import Codec, compile_message, compile_saturating
from drive.errors import ProtocolError

DBC_NODE = 1
TRUTH_MESSAGES = ("HilTruth", "HilTruthState")
E2E_MESSAGES = ("Heartbeat", "DriveControl", "Setpoint", "Feedback", "FeedbackAux",
                "SensorTorque", "Sync")
# their CRC also covers the 32-bit freshness of the tick they are sent in, which is not sent
FRESH_MESSAGES = frozenset(("Setpoint", "Feedback", "FeedbackAux", "SensorTorque",
                            "Heartbeat", "DriveControl"))
COUNTER_MASK = 0xF  # E2E counters are 4 bits (AUTOSAR E2E profile 1 layout)
FRESH_MASK = 0xFFFFFFFF
NO_FRESHNESS = FRESH_MASK  # what a DriveControl sealed before any Feedback stands for
CONTROL_FRESH_MASK = 0xFFFFFF  # the bits of its freshness a DriveControl sends


def dbc_path(name: str = "jointsense.dbc") -> str:
    """Path of a shipped DBC file."""
    return str(resources.files("drive").joinpath("dbc", name))


@functools.cache
def load_dbc(name: str) -> Database:
    """A shipped DBC, loaded strictly once."""
    db = cantools.database.load_file(dbc_path(name), strict=True)
    assert isinstance(db, Database)
    return db


def database() -> Database:
    """The jointsense DBC (the HIL's truth frames live there too)."""
    return load_dbc("jointsense.dbc")


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8 = _crc8_table()


def crc8_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final xor 0xFF); ``crc``: the register after
    a prefix (``crc8_register``), to go on from there."""
    for b in data:
        crc = _CRC8[crc ^ b]
    return crc ^ 0xFF


def crc8_register(prefix: bytes) -> int:
    """The CRC-8 register after ``prefix`` (before the final xor)."""
    return crc8_j1850(prefix) ^ 0xFF


def truth_ids(node_id: int) -> dict[str, int]:
    """IDs of the HIL's ground-truth frames for ``node_id`` (any profile): 0x700 + n, 0x720 + n
    with n = node_id mod 32."""
    return {name: database().get_message_by_name(name).frame_id - DBC_NODE + (node_id & 0x1F)
            for name in TRUTH_MESSAGES}


@dataclass(frozen=True)
class NodeProtocol:
    """Frame IDs and codecs of the drive with ``node_id``."""

    node_id: int = DBC_NODE

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 31:
            raise ProtocolError(f"node id {self.node_id} is out of range 1..31")
        # every codec and saturating encoder compiled now, not on the clock's first ticks (the
        # telemetry's encoder, 2 ms, had been built within a later host session's first ticks)
        self._frames  # noqa: B018
        self._saturating  # noqa: B018

    def message(self, name: str) -> Message:
        try:
            return database().get_message_by_name(name)
        except KeyError:
            raise ProtocolError(f"message '{name}' is not in the DBC") from None

    @functools.cached_property
    def ids(self) -> dict[str, int]:
        """Frame ID of every DBC message for this node."""
        out = truth_ids(self.node_id)
        for msg in database().messages:
            if msg.name not in TRUTH_MESSAGES:
                out[msg.name] = (self.node_id << 5) | (msg.frame_id & 0x1F)
        return out

    @functools.cached_property
    def names(self) -> dict[int, str]:
        return {v: k for k, v in self.ids.items()}

    @functools.cached_property
    def _frames(self) -> dict[str, tuple[int, int, Codec, tuple[int, int] | None]]:
        """Per message: its length, the CRC register after its ID bytes, its codec, and
        (byte, shift) of its Counter (None: it has none)."""
        out = {}
        for msg in database().messages:
            fid = self.ids[msg.name]
            out[msg.name] = (msg.length, crc8_register(bytes((fid & 0xFF, fid >> 8))),
                             codec(msg), _counter_at(msg))
        return out

    def encode(self, name: str, signals: dict[str, Any], strict: bool = False) -> bytes:
        """Encode; ``strict`` range-checks through cantools (at the boundary), the hot path
        uses the precompiled codec (bit-identical, tests/test_codec.py)."""
        try:
            if strict:
                return self.message(name).encode(signals, scaling=True, strict=True)
            return self._frames[name][2].encode(signals)
        except (KeyError, ValueError, OverflowError, cantools.database.EncodeError) as exc:
            raise ProtocolError(f"cannot encode {name}: {exc}") from None

    def signal_range(self, name: str, signal: str) -> tuple[float, float]:
        """(minimum, maximum) of a signal in the DBC."""
        sig = self.message(name).get_signal_by_name(signal)
        if sig.minimum is None or sig.maximum is None:
            raise ProtocolError(f"signal {name}.{signal} has no range in the DBC")
        return float(sig.minimum), float(sig.maximum)

    @functools.cached_property
    def _saturating(self) -> dict[str, Callable[[dict[str, Any]], bytes]]:
        return {m.name: saturating_encoder(m) for m in database().messages}

    def encode_saturated(self, name: str, signals: dict[str, Any]) -> bytes:
        """Hot-path encode with every value clamped to its DBC range."""
        return self._saturating[name](signals)

    def decode(self, name: str, data: bytes | bytearray) -> dict[str, Any]:
        try:
            return self._frames[name][2].decode(bytes(data))
        except KeyError:
            raise ProtocolError(f"message '{name}' is not in the DBC") from None
        except (ValueError, cantools.database.DecodeError) as exc:
            raise ProtocolError(f"cannot decode {name}: {exc}") from None

    def seal(self, name: str, data: bytes | bytearray, fresh: int | None = None) -> bytes:
        """``data`` with its last byte set to the E2E checksum (CRC-8 over the ID, for a
        ``FRESH_MESSAGES`` frame its tick's ``fresh``ness, and the rest)."""
        out = bytearray(data)
        out[-1] = self._crc(name, out, fresh)
        return bytes(out)

    def verify(self, name: str, data: bytes | bytearray, fresh: int | None = None) -> bool:
        """True when ``data`` has the message's length and a valid E2E checksum."""
        return len(data) == self._frames[name][0] and data[-1] == self._crc(name, data, fresh)

    def _crc(self, name: str, data: bytes | bytearray, fresh: int | None) -> int:
        reg = self._frames[name][1]
        if (fresh is None) == (name in FRESH_MESSAGES):
            raise ProtocolError(f"{name}: its checksum " + (
                "covers its tick's freshness" if fresh is None else "has no freshness"))
        if fresh is not None:  # the implicit freshness (AUTOSAR SecOC's, without a MAC)
            reg = crc8_j1850((fresh & FRESH_MASK).to_bytes(4, "big"), reg) ^ 0xFF
        return crc8_j1850(data[:-1], reg)

    def setpoint(self, iq_ref: float, fresh: int) -> bytes:
        """The Setpoint answering the feedback of freshness ``fresh``: its low 4 bits as the
        counter, all 32 in the CRC (end-to-end protection)."""
        return self.seal("Setpoint", self.encode("Setpoint", {
            "IqRef": iq_ref, "Counter": fresh & COUNTER_MASK, "Checksum": 0}), fresh)

    def sync(self, fresh: int) -> bytes:
        """The sealed Sync frame carrying the freshness ``fresh``."""
        return self.seal("Sync", self.encode("Sync", {"Freshness": fresh & FRESH_MASK,
                                                      "Checksum": 0}))

    def control(self, request: int, counter: int, fresh: int | None,
                watchdog_ms: int = 0) -> bytes:
        """A sealed DriveControl: ``fresh`` is the freshness of the last Feedback the host
        took (None: none yet); its low 24 bits are sent, so the drive can judge its age, and
        all 32 are in the CRC."""
        fresh = NO_FRESHNESS if fresh is None else fresh & FRESH_MASK
        return self.seal("DriveControl", self.encode("DriveControl", {
            "Request": request, "Mode": 0, "WatchdogMs": watchdog_ms, "Counter": counter,
            "Freshness": fresh & CONTROL_FRESH_MASK, "Checksum": 0}, strict=True), fresh)

    def check_control(self, data: bytes | bytearray,
                      fresh: int) -> tuple[dict[str, Any], int | None] | None:
        """The signals of a DriveControl received at freshness ``fresh``, and the count its
        Freshness stands for (the latest with those low bits; None: sealed before any
        feedback); None when its length or its CRC for that count is wrong (a frame from
        2^24 or more ticks away differs in the high byte only, which CRC-8 always finds)."""
        if len(data) != self._frames["DriveControl"][0]:
            return None
        sig = self.decode("DriveControl", data)
        low = int(sig["Freshness"])
        if low == NO_FRESHNESS & CONTROL_FRESH_MASK and self.verify("DriveControl", data,
                                                                    NO_FRESHNESS):
            return sig, None
        seen = fresh - ((fresh - low) & CONTROL_FRESH_MASK)
        return (sig, seen) if self.verify("DriveControl", data, seen & FRESH_MASK) else None

    def check_setpoint(self, data: bytes | bytearray, fresh: int) -> float | None:
        """IqRef of a Setpoint for the tick of freshness ``fresh``, or None when its length,
        counter or CRC is wrong for that tick."""
        if not self.verify("Setpoint", data, fresh):
            return None
        sig = self.decode("Setpoint", data)
        if int(sig["Counter"]) != fresh & COUNTER_MASK:
            return None
        return float(sig["IqRef"])

    def counter(self, name: str, data: bytes | bytearray) -> int | None:
        """The Counter a frame of ``name`` carries, unchecked (read from its byte, not
        decoded: the hot path checks the CRC first); None when its length is wrong."""
        length, _, _, at = self._frames[name]
        if at is None:
            raise ProtocolError(f"{name} has no Counter")
        return data[at[0]] >> at[1] & COUNTER_MASK if len(data) == length else None


def _counter_at(msg: Message) -> tuple[int, int] | None:
    """(byte, shift) of ``msg``'s 4-bit little-endian Counter, which sits within one byte;
    None when it has none."""
    sig = next((s for s in msg.signals if s.name == "Counter"), None)
    if sig is None:
        return None
    if sig.length != 4 or sig.byte_order != "little_endian" or sig.start % 8 > 4:
        raise ProtocolError(f"{msg.name}: its Counter is not 4 bits within one byte")
    return sig.start // 8, sig.start % 8


@functools.cache
def codec(msg: Message) -> Codec:
    """The precompiled codec of ``msg`` (``drive/codec.py``), built once."""
    return compile_message(msg)


@functools.cache
def saturating_encoder(msg: Message) -> Callable[[dict[str, Any]], bytes]:
    """A hot-path encoder of ``msg`` that clamps every value to its DBC range (measurements
    saturate like a real sensor instead of wrapping or failing), built once."""
    return compile_saturating(msg, codec(msg).encode_values)


def frame_bits(dlc: int) -> int:
    """Worst-case bits of a classic CAN frame with an 11-bit ID, stuffing and 3-bit IFS."""
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


BUS_BUDGET_PCT = 100.0  # a tick's frames must go out within the tick (worst-case stuffing)


def cyclic_load(frames: Iterable[Any], rate_hz: float, bitrate: int
                ) -> tuple[dict[str, dict[str, float]], float, float]:
    """(per-frame rows, frames per tick, load in %) of cyclic frames (``name``, ``dlc``,
    ``per_tick``, ``hz``) at ``rate_hz`` ticks per second on a ``bitrate`` bus."""
    rows: dict[str, dict[str, float]] = {}
    bits = per_tick = 0.0
    for c in frames:
        n = c.per_tick + c.hz / rate_hz
        b = frame_bits(c.dlc) * n * rate_hz
        rows[c.name] = {"dlc": c.dlc, "per_tick": n, "load_pct": 100.0 * b / bitrate}
        bits += b
        per_tick += n
    return rows, per_tick, 100.0 * bits / bitrate


def bus_load(profiles: Sequence[Any], rate_hz: float = 1000.0, bitrate: int = 1_000_000,
             hil_truth: bool = False) -> dict[str, Any]:
    """Bus load of N axes on one bus: every axis's ``DriveProfile.bus_load``, their sum, and
    with ``hil_truth`` the HIL's two 8-byte truth frames per axis and tick (a HIL bus only).
    ``fits``: the total is within ``BUS_BUDGET_PCT``."""
    axes = [p.bus_load(rate_hz, bitrate) for p in profiles]
    truth = 2 * len(axes) * frame_bits(8) * rate_hz * 100.0 / bitrate if hil_truth else 0.0
    total = sum(a["total_pct"] for a in axes) + truth
    return {"rate_hz": rate_hz, "bitrate": bitrate, "axes": axes,
            "frames_per_tick": sum(a["frames_per_tick"] for a in axes)
            + (2 * len(axes) if hil_truth else 0), "hil_truth_pct": truth,
            "total_pct": total, "fits": total <= BUS_BUDGET_PCT}
