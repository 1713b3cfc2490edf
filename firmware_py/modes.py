"""The step's state machine, shared by the float step and its fixed-point twin.

disabled -> enabled (hold where the link is) -> running (track); a fault latches until a
clear request while the drive reports none. Flags and integers only, so that the fixed-point
twin and the arm's law run the same code."""

from __future__ import annotations

from typing import Any

DISABLED, ENABLED, RUNNING, FAULT = 0, 1, 2, 3
FAULT_DRIVE, FAULT_OVERTRAVEL, FAULT_OVERSPEED, FAULT_TORQUE = 1, 2, 4, 8


def advance_mode(x: Any, sp: Any, drive_fault: bool, new_faults: int) -> bool:
    """Latch ``new_faults`` into ``x.fault`` and take ``x.mode`` one tick on. True on the tick
    the enabled hold is entered: the caller then seeds its reference where the link is."""
    x.fault |= new_faults
    if x.fault and sp.clear_fault and not drive_fault:
        x.fault = 0
        x.mode = DISABLED
    if x.fault:
        x.mode = FAULT
    elif not sp.enable:
        x.mode = DISABLED
    elif x.mode == DISABLED or x.mode == FAULT:
        x.mode = ENABLED
        x.collision, x.reaction, x.reaction_ticks, x.enabled_ticks = False, 0, 0, 0
        return True
    elif sp.run:
        x.mode = RUNNING
    else:
        x.mode = ENABLED
    return False
