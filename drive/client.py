"""Host-side client of one drive: a ``DriveProfile`` on a bus.

It hands the profile only the frames on the profile's receive IDs: the HIL's ground-truth
frames and the host's own echoes (``udp_multicast`` echoes every frame) never reach it.
"""

from __future__ import annotations

import can

from drive.profiles import make_profile
from drive.profiles.base import DriveProfile
from firmware_py.config import ControllerConfig
from firmware_py.step import Command, Feedback


class DriveClient:
    """Frame filter and sender for the drive of ``cfg.loop.node_id`` on ``bus``."""

    def __init__(self, bus: can.BusABC, cfg: ControllerConfig,
                 profile: DriveProfile | None = None) -> None:
        self.bus = bus
        self.profile = profile or make_profile(cfg)
        self.rx_ids = self.profile.rx_ids
        self.tx_ids = self.profile.tx_ids

    @property
    def fb(self) -> Feedback:
        return self.profile.fb

    def waiting_for(self) -> str:
        return self.profile.waiting_for()

    def accepts(self, frame_id: int) -> bool:
        """True for the frames this client decodes (never truth, never its own)."""
        return frame_id in self.rx_ids

    def feed(self, msg: can.Message) -> bool:
        """Take one received frame; True once a new tick's feedback is complete in ``fb``."""
        return self.profile.feed(msg)

    def send(self, frames: list[can.Message]) -> list[can.Message]:
        for msg in frames:
            self.bus.send(msg)
        return frames

    def send_control(self, request: str) -> list[can.Message]:
        """``start``, ``enable``, ``disable``, ``clear_errors`` or ``estop``."""
        return self.send(getattr(self.profile, request)())

    def send_setpoint(self, iq_ref: float) -> list[can.Message]:
        return self.send(self.profile.command(iq_ref))

    def send_telemetry(self, cmd: Command) -> list[can.Message]:
        return self.send(self.profile.telemetry(cmd))
