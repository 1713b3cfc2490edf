"""The HIL's drive emulations: one module per drive profile, each the test double of a drive
one can buy (or of the jointsense drive), with its state machine, cyclic messages and limits."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from drive.errors import ConfigError

if TYPE_CHECKING:
    from hil.drives.base import Emulation
    from hil.server import HilDrive

EMULATIONS = {"jointsense": "hil.drives.jointsense:JointsenseDrive",
              "odrive": "hil.drives.odrive:ODriveDrive",
              "mit": "hil.drives.mit:MitDrive"}


def make_emulation(hil: HilDrive) -> Emulation:
    """The emulation named by the plant's ``[drive] profile``."""
    name = hil.params.drive.profile
    try:
        module, cls = EMULATIONS[name].split(":")
    except KeyError:
        raise ConfigError(f"unknown drive profile '{name}'") from None
    return getattr(importlib.import_module(module), cls)(hil)
