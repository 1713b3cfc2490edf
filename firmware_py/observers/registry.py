"""Observer kinds beyond the built-in ones, loaded by ``make_observer``."""

from __future__ import annotations

from typing import Any

from firmware_py.observers.flex_kf import FlexKf
from firmware_py.observers.hosm import Hosm
from firmware_py.observers.medob import Medob

KINDS: dict[str, Any] = {"medob": Medob, "hosm": Hosm, "flex_kf": FlexKf}
