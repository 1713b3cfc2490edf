"""Live ISO/TS 15066 limits for the step, computed once at configuration time."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from firmware_py.config import ControllerConfig
from firmware_py.iso15066 import body_region, link_speed_limit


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


@dataclass(frozen=True)
class LiveLimits:
    """What the step may do near a person, for the configured regions (link side)."""

    regions: tuple[str, ...]
    contact_radius: float  # m
    transient_speed: float  # rad/s, min v_rel_max / r (eq. 3.1)
    clamp_speed: float  # rad/s, eq. 3.1 with mu = m_R (clamping)
    speed: float  # rad/s, what the step enforces (live_speed_limit)
    transient_force: float  # N, lowest F_T over the regions
    quasi_static_force: float  # N, lowest F_qs over the regions
    quasi_static_torque: float  # N m at the link: F_qs * r

    @property
    def contact_speed(self) -> float:
        """The enforced speed at the contact point, m/s."""
        return self.speed * self.contact_radius

    def as_dict(self) -> dict[str, object]:
        d = dataclasses.asdict(self)
        d["regions"] = list(self.regions)
        return d


def live_limits(cfg: ControllerConfig) -> LiveLimits:
    """Speed, force and torque limits of ``cfg`` (transient and clamping, eq. 3.1 to 3.3)."""
    regs = [body_region(n) for n in cfg.safety.regions]
    r = cfg.safety.contact_radius
    f_qs = min(reg.f_quasi_static for reg in regs)
    return LiveLimits(
        regions=tuple(cfg.safety.regions), contact_radius=r,
        transient_speed=link_speed_limit(cfg), clamp_speed=clamp_speed_limit(cfg),
        speed=live_speed_limit(cfg), transient_force=min(reg.f_transient for reg in regs),
        quasi_static_force=f_qs, quasi_static_torque=f_qs * r,
    )


def clamping_config(cfg: ControllerConfig) -> ControllerConfig:
    """``cfg`` for a workspace where the configured regions can be pinned against a fixed
    surface: the live limit becomes the clamping one."""
    return dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, clamping=True))
