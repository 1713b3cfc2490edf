"""What every drive emulation provides to ``HilDrive``."""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, ClassVar

import can

if TYPE_CHECKING:
    from hil.server import HilDrive


class Emulation(abc.ABC):
    """The frames of one drive protocol around a profile-neutral ``HilDrive``."""

    def __init__(self, hil: HilDrive) -> None:
        self.hil = hil

    @abc.abstractmethod
    def publish(self) -> bool:
        """Send this tick's cyclic frames; True when the host is expected to answer this tick
        with a set point (lockstep waits for it)."""

    repeats_safely: ClassVar[bool] = False  # its frames carry a counter

    def resend(self) -> None:
        """Lockstep: repeat this tick's frames, a datagram may have been lost. Only a protocol
        with a counter can: without one a repeat is taken for the next tick."""
        if self.repeats_safely:
            self.publish()

    @abc.abstractmethod
    def handle(self, msg: can.Message) -> None:
        """Apply one received frame; frames for other nodes or of no interest are ignored."""

    @abc.abstractmethod
    def fault_ids(self) -> dict:
        """IDs for fault injection: ``feedback`` (list), ``setpoint``, ``control``."""

    def forge(self, tick: int) -> list[tuple[int, bytes]]:
        """A stranger's plausible-looking feedback for ``tick`` (only where frames can be
        sealed: a protocol without a checksum needs no forging to be fooled)."""
        return []

    @abc.abstractmethod
    def reset(self) -> None:
        """The drive rebooted: protocol counters and modes start again."""
