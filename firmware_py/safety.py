"""Live ISO/TS 15066 limits for the step, computed once at configuration time."""

from __future__ import annotations

import math

from firmware_py.config import ControllerConfig
from firmware_py.iso15066 import link_speed_limit


def live_speed_limit(cfg: ControllerConfig) -> float:
    """Link speed limit in rad/s: v_rel_max of the configured regions at the contact radius,
    capped by ``limits.load_speed``; unlimited by ISO when ``safety.speed_limit`` is off."""
    iso = link_speed_limit(cfg) if cfg.safety.speed_limit else math.inf
    return min(iso, cfg.limits.load_speed)
