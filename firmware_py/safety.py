"""Live ISO/TS 15066 limits for the step, computed once at configuration time."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.iso15066 import LinkGeometry, body_region, effective_mass, link_speed_limit


def live_speed_limit(cfg: ControllerConfig) -> float:
    """Link speed limit in rad/s: v_rel_max of the configured regions at the contact radius,
    capped by ``limits.load_speed``; unlimited by ISO when ``safety.speed_limit`` is off."""
    iso = link_speed_limit(cfg) if cfg.safety.speed_limit else math.inf
    return min(iso, cfg.limits.load_speed)


def clamp_speed_limit(cfg: ControllerConfig) -> float:
    """Link speed limit (rad/s) for a body part backed by a fixed surface (clamping).

    Eq. 3.1 with m_H -> inf, so mu -> m_R (eq. 3.2): v = min(F_T, p_T A_s) / sqrt(m_R K),
    the lowest over ``safety.regions``, at the contact radius. Rigid robot: conservative,
    the drivetrain compliance only lowers the real peak."""
    if not cfg.safety.regions:
        raise ConfigError("safety.regions is empty: no ISO/TS 15066 clamping speed limit")
    geom = LinkGeometry.from_config(cfg)
    m_r = effective_mass(geom).value
    speeds = []
    for name in cfg.safety.regions:
        reg = body_region(name)
        if not reg.transient_permitted:
            raise ConfigError(f"region {name} permits no transient contact")
        f_max = min(reg.f_transient, reg.p_transient * geom.contact_area_cm2)
        speeds.append(f_max / math.sqrt(m_r * reg.k) / geom.contact_radius)
    return min(speeds)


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
    """``cfg`` with ``limits.load_speed`` capped at the clamping limit, for a workspace where
    the configured regions can be pinned against a fixed surface."""
    cap = min(cfg.limits.load_speed, clamp_speed_limit(cfg))
    return dataclasses.replace(cfg, limits=dataclasses.replace(cfg.limits, load_speed=cap))
