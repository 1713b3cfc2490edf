"""Live ISO/TS 15066 limits for the step, computed once at configuration time."""

from __future__ import annotations

import dataclasses

from firmware_py.config import ControllerConfig
from firmware_py.iso15066 import link_speed_limit


def stall_channel(cfg: ControllerConfig) -> bool:
    """Whether the step flags a stalled link as a collision: where a body part can be pinned,
    with the load encoder and ``collision.stall_fraction`` > 0."""
    return (cfg.safety.clamping and cfg.loop.use_load_encoder
            and cfg.collision.stall_fraction > 0.0)


def speed_margin(cfg: ControllerConfig) -> float:
    """The fraction of the closed-form limit the step shapes at: ``safety.speed_margin``, or
    ``safety.speed_margin_without_stall`` where a body part can be pinned and the stall
    channel is off (its clamp is detected later, and pressed on meanwhile)."""
    s = cfg.safety
    if s.clamping and not stall_channel(cfg):
        return min(s.speed_margin, s.speed_margin_without_stall)
    return s.speed_margin


def live_speed_limit(cfg: ControllerConfig) -> float:
    """Link speed limit in rad/s that the step enforces: ``speed_margin(cfg)`` times the
    closed-form limit of the configured regions at the contact radius (the clamping one when
    ``safety.clamping``), capped by ``limits.load_speed``; no ISO limit when
    ``safety.speed_limit`` is off."""
    if not cfg.safety.speed_limit:
        return cfg.limits.load_speed
    iso = link_speed_limit(cfg, clamped=cfg.safety.clamping)
    return min(speed_margin(cfg) * iso, cfg.limits.load_speed)


def clamp_speed_limit(cfg: ControllerConfig) -> float:
    """Closed-form link speed limit (rad/s) for a body part backed by a fixed surface:
    eq. 3.1 with m_H -> infinity, so mu = m_R (eq. 3.2), and the damped contact's peak."""
    return link_speed_limit(cfg, clamped=True)


def clamping_config(cfg: ControllerConfig) -> ControllerConfig:
    """``cfg`` for a workspace where the configured regions can be pinned against a fixed
    surface: the live limit becomes the clamping one."""
    return dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, clamping=True))
