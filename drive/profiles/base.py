"""The interface between the loop and a drive protocol.

A ``DriveProfile`` turns received frames into the step's ``Feedback`` (SI units at the motor
shaft) and the step's current set point into frames, keeps the drive's reported state, and
states its bus budget. It owns no bus and no clock: ``DriveClient`` sends what it returns.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import can

from drive.errors import ProtocolError
from drive.protocol import cyclic_load
from firmware_py.config import ControllerConfig
from firmware_py.controllers import SENSORLESS
from firmware_py.step import Feedback

Clock = Literal["drive", "host"]


@dataclass(slots=True)
class DriveState:
    """What the drive last said about itself (heartbeat or reply), profile-neutral."""

    state: str = "unknown"  # "disabled", "enabled", "fault" or "unknown"
    errors: int = 0  # the profile's own error word, 0 when none
    error_text: str = ""
    firmware: str = ""
    heartbeats: int = 0
    missed_commands: int = 0  # what the drive counted missed in this session (0: no counter)
    raw: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Cyclic:
    """One periodic frame of the budget: frames per loop tick, or at a fixed rate."""

    name: str
    dlc: int
    per_tick: float = 0.0
    hz: float = 0.0


def needs_torque_sensor(cfg: ControllerConfig) -> bool:
    """True when the configured controller closes its loop on a series torque sensor."""
    c = cfg.controller
    return c.kind not in SENSORLESS and c.torque_source == "sensor"


def message(fid: int, data: bytes = b"", rtr: bool = False, dlc: int | None = None) -> can.Message:
    """A classic 11-bit frame as the host sends it."""
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_rx=False,
                       is_remote_frame=rtr, dlc=len(data) if dlc is None else dlc)


class DriveProfile(abc.ABC):
    """One drive protocol for one node."""

    name: ClassVar[str]
    clock: ClassVar[Clock] = "drive"  # who owns the tick: the drive's feedback, or the host
    nodes: ClassVar[tuple[int, int]]  # allowed node IDs, inclusive
    has_load_encoder: ClassVar[bool] = False
    has_phase_current: ClassVar[bool] = False
    has_torque_sensor: ClassVar[bool] = False

    def __init__(self, cfg: ControllerConfig) -> None:
        node = cfg.loop.node_id
        lo, hi = self.nodes
        if not lo <= node <= hi:
            raise ProtocolError(f"{self.name}: node id {node} is out of range {lo}..{hi}")
        self.node_id = node
        self.cfg = cfg
        self.use_aux = cfg.loop.use_load_encoder and self.has_load_encoder
        self.use_sensor = needs_torque_sensor(cfg) and self.has_torque_sensor
        self.fb = Feedback()
        self.status = DriveState()
        self.tick = -1  # tick of the last complete feedback
        self.rejected = 0  # frames on our IDs that could not be decoded
        self.before_sync = 0  # frames that cannot be checked yet (jointsense: no Sync yet)
        self.check_rates = True  # judge cyclic rates on the wall clock (not in lockstep)
        self.fault_reason = ""  # a protocol-level fault the loop must act on

    # -- frame filter: each profile sets _rx and _tx --------------------------------------------
    _rx: frozenset[int]
    _tx: frozenset[int]

    @property
    def rx_ids(self) -> frozenset[int]:
        """The IDs this profile decodes."""
        return self._rx

    @property
    def tx_ids(self) -> frozenset[int]:
        """The IDs the host sends (their echoes are dropped)."""
        return self._tx

    # -- receive ----------------------------------------------------------------------------
    @abc.abstractmethod
    def feed(self, msg: can.Message) -> bool:
        """Take one frame on ``rx_ids``; True once a new tick's feedback is complete in ``fb``."""

    @abc.abstractmethod
    def waiting_for(self) -> str:
        """What an incomplete tick lacks, for error messages."""

    # -- send -------------------------------------------------------------------------------
    def start(self) -> list[can.Message]:
        """Frames that configure the drive before it is enabled (mode, limits)."""
        return []

    @abc.abstractmethod
    def enable(self) -> list[can.Message]:
        """Frames that enable torque."""

    @abc.abstractmethod
    def disable(self) -> list[can.Message]:
        """Frames that take torque off."""

    @abc.abstractmethod
    def clear_errors(self) -> list[can.Message]:
        """Frames that clear latched errors."""

    @abc.abstractmethod
    def estop(self) -> list[can.Message]:
        """Frames that stop the drive at once (latched)."""

    def due(self) -> list[can.Message]:
        """Control frames held until a feedback was complete (jointsense: an enable carries
        the freshness of the feedback just taken); send them after ``feed`` returns True.
        ``command`` sends them ahead of its set point."""
        return []

    @abc.abstractmethod
    def command(self, iq_ref: float) -> list[can.Message]:
        """The set point of this tick (q-current in A at the motor) as frames."""

    def current_range(self) -> float:
        """The largest |q-current| in A that a command frame can carry."""
        return math.inf

    def speed_range(self) -> float:
        """The largest |motor speed| in rad/s the feedback can carry (it saturates there)."""
        return math.inf

    def telemetry(self, cmd: Any) -> list[can.Message]:
        """Optional controller telemetry frames for this tick."""
        return []

    # -- budget -----------------------------------------------------------------------------
    @abc.abstractmethod
    def cyclic(self) -> tuple[Cyclic, ...]:
        """Every periodic frame of a run, per loop tick, both directions."""

    def bus_load(self, rate_hz: float = 1000.0, bitrate: int = 1_000_000) -> dict[str, Any]:
        """Frames per tick and bus load at ``bitrate`` (worst-case stuffing); several axes on
        one bus: ``drive.protocol.bus_load``."""
        rows, per_tick, total = cyclic_load(self.cyclic(), rate_hz, bitrate)
        return {"profile": self.name, "node": self.node_id, "rate_hz": rate_hz,
                "bitrate": bitrate, "frames_per_tick": per_tick, "messages": rows,
                "total_pct": total}
