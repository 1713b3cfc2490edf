"""ISO/TS 15066:2016 Annex A body model (tables A.2, A.3), shipped as package data."""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
from dataclasses import dataclass
from importlib import resources
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from firmware_py.errors import ConfigError

if TYPE_CHECKING:  # config imports this module
    from firmware_py.config import ControllerConfig


@dataclass(frozen=True)
class BodyRegion:
    """One body region: effective spring, mass and force/pressure limits (SI units)."""

    name: str
    k: float  # N/m
    m_h: float  # kg
    f_quasi_static: float  # N
    f_transient: float  # N, nan where transient contact is not permitted
    p_quasi_static: float  # N/cm^2
    p_transient: float  # N/cm^2, nan where transient contact is not permitted
    transient_permitted: bool

    def damping(self, zeta: float = 0.4) -> float:
        """Human damping C = 2 zeta sqrt(K m_H) (seed 000 section 3.2)."""
        return 2.0 * zeta * math.sqrt(self.k * self.m_h)


def _num(text: str) -> float:
    return float(text) if text.strip() else math.nan


@functools.cache
def body_regions() -> dict[str, BodyRegion]:
    """All regions of the shipped table, keyed by name, in table order."""
    text = resources.files("firmware_py.data").joinpath("iso_ts_15066_body_model.csv").read_text()
    out: dict[str, BodyRegion] = {}
    for row in csv.DictReader(text.splitlines()):
        out[row["region"]] = BodyRegion(
            name=row["region"],
            k=float(row["k_n_per_mm"]) * 1000.0,
            m_h=float(row["m_h_kg"]),
            f_quasi_static=float(row["f_quasi_static_n"]),
            f_transient=_num(row["f_transient_n"]),
            p_quasi_static=float(row["p_quasi_static_n_per_cm2"]),
            p_transient=_num(row["p_transient_n_per_cm2"]),
            transient_permitted=row["transient_permitted"].strip() == "yes",
        )
    return out


def body_region(name: str) -> BodyRegion:
    """The region called ``name``; a ConfigError lists the valid names otherwise."""
    regions = body_regions()
    if name not in regions:
        raise ConfigError(f"unknown body region '{name}' (one of: {', '.join(regions)})")
    return regions[name]


# --- Speed, energy and pass limits (seed 000 section 3.2) ------------------------------------

NO_TRANSIENT = "no transient contact (ISO)"
QUASI_STATIC_AFTER_S = 0.5  # contact up to 0.5 s is transient, longer is quasi-static


@dataclass(frozen=True)
class LinkGeometry:
    """What the robot brings to a contact: masses, inertia and contact geometry (SI)."""

    moving_mass: float  # M, kg, total moving mass of the link
    payload: float  # m_L, kg, at the contact radius
    contact_radius: float  # m, pivot to the contact point
    contact_area_cm2: float  # A_s, cm^2
    reflected_inertia: float  # J, kg m^2, load side incl. the payload

    def __post_init__(self) -> None:
        if self.moving_mass < 0 or self.payload < 0:
            raise ConfigError("moving mass and payload must be >= 0")
        if self.contact_radius <= 0 or self.contact_area_cm2 <= 0:
            raise ConfigError("contact radius and contact area must be > 0")
        if self.reflected_inertia < 0:
            raise ConfigError("reflected inertia must be >= 0")

    @classmethod
    def from_config(cls, cfg: ControllerConfig) -> LinkGeometry:
        """Geometry of ``cfg``; J = i^2 J_M + J_L + m_L r^2 (seed 000 eq. 3.6)."""
        s = cfg.safety
        return cls(
            moving_mass=cfg.model.link_mass,
            payload=s.payload,
            contact_radius=s.contact_radius,
            contact_area_cm2=s.contact_area_cm2,
            reflected_inertia=cfg.model.j + s.payload * s.contact_radius**2,
        )

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class EffectiveMass:
    """The robot's effective mass m_R both ways; the larger one (lower speed) is used."""

    iso_eq_3_3: float  # M/2 + m_L, kg
    reflected: float  # J / r^2, kg
    used: str  # "iso_eq_3_3" or "reflected"

    @property
    def value(self) -> float:
        """The m_R the limits use."""
        return self.reflected if self.used == "reflected" else self.iso_eq_3_3

    def as_dict(self) -> dict[str, float | str]:
        return dataclasses.asdict(self)


def effective_mass(geom: LinkGeometry) -> EffectiveMass:
    """m_R = M/2 + m_L and J/r^2; the binding one is the larger (conservative)."""
    iso = geom.moving_mass / 2.0 + geom.payload  # seed 000 eq. 3.3
    reflected = geom.reflected_inertia / geom.contact_radius**2
    return EffectiveMass(iso, reflected, "reflected" if reflected > iso else "iso_eq_3_3")


def damped_peak_factor(zeta: float) -> float:
    """Peak contact force of a Kelvin-Voigt contact, per v sqrt(m K), for damping ratio zeta.

    A mass m meeting a spring K and damper C = 2 zeta sqrt(K m) at speed v: the force is
    F(t) = v sqrt(m K) e^(-zeta w t) sin(w_d t + 2 asin zeta) / sqrt(1 - zeta^2); its maximum
    is the jump C v at contact for zeta >= 1/2, else
    exp(-zeta (pi/2 - 3 asin zeta) / sqrt(1 - zeta^2)) (1 for zeta = 0, eq. 3.1)."""
    if zeta >= 0.5:
        return 2.0 * zeta
    return math.exp(-zeta * (0.5 * math.pi - 3.0 * math.asin(zeta)) / math.sqrt(1.0 - zeta**2))


def reduced_mass(m_h: float, m_r: float) -> float:
    """Two-body reduced mass mu = 1/(1/m_H + 1/m_R)."""
    if m_h <= 0 or m_r <= 0:
        raise ConfigError("effective masses must be > 0")
    return 1.0 / (1.0 / m_h + 1.0 / m_r)  # seed 000 eq. 3.2


@dataclass(frozen=True)
class RegionLimits:
    """Inputs and results of the transient-contact limits for one body region."""

    region: str
    transient_permitted: bool
    k: float  # N/m
    m_h: float  # kg
    f_transient: float | None  # N
    f_quasi_static: float  # N
    p_transient: float | None  # N/cm^2
    p_quasi_static: float  # N/cm^2
    area_cm2: float
    m_r_iso: float  # kg, eq. 3.3
    m_r_reflected: float  # kg, J/r^2
    m_r_used: str  # "iso_eq_3_3" or "reflected"
    mu: float  # kg
    v_force: float | None  # m/s
    v_pressure: float | None  # m/s
    v_rel_max: float  # m/s, 0 where transient contact is not permitted
    binding: str | None  # "force" or "pressure"
    energy: float  # J, 1/2 mu v_rel_max^2
    energy_force: float | None  # J, F_T^2 / (2 K)
    reason: str  # why the speed is what it is
    zeta_eff: float = 0.0  # C / (2 sqrt(K mu)), C = 2 zeta sqrt(K m_H)
    peak_factor: float = 1.0  # damped_peak_factor(zeta_eff)
    v_damped: float | None = None  # m/s, eq. 3.1 for the damped contact
    v_allowed: float = 0.0  # m/s, min(v_rel_max, v_damped): what the controller may reach
    clamped: bool = False  # body part backed by a fixed surface: mu = m_R

    def as_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


def region_limits(region: BodyRegion | str, geom: LinkGeometry, zeta: float = 0.4,
                  clamped: bool = False) -> RegionLimits:
    """Maximum relative speed and energy of a transient contact with ``region``.

    ``v_rel_max`` is eq. 3.1 (an undamped spring). With the human damping of seed 000
    section 3.2, C = 2 zeta sqrt(K m_H), the peak force of a heavy body part is the damper's
    jump C v at contact and exceeds eq. 3.1's; ``v_damped`` bounds that peak too, and
    ``v_allowed`` is the lower of the two. ``clamped``: the body part is backed by a fixed
    surface, so mu = m_R (eq. 3.2 with m_H -> infinity)."""
    reg = body_region(region) if isinstance(region, str) else region
    m = effective_mass(geom)
    mu = m.value if clamped else reduced_mass(reg.m_h, m.value)
    common = dict(
        region=reg.name, transient_permitted=reg.transient_permitted, k=reg.k, m_h=reg.m_h,
        f_quasi_static=reg.f_quasi_static, p_quasi_static=reg.p_quasi_static,
        area_cm2=geom.contact_area_cm2, m_r_iso=m.iso_eq_3_3, m_r_reflected=m.reflected,
        m_r_used=m.used, mu=mu,
    )
    if not reg.transient_permitted:
        return RegionLimits(
            **common, f_transient=None, p_transient=None, v_force=None, v_pressure=None,
            v_rel_max=0.0, binding=None, energy=0.0, energy_force=None, reason=NO_TRANSIENT,
        )
    root = math.sqrt(mu * reg.k)
    v_force = reg.f_transient / root  # seed 000 eq. 3.1
    v_pressure = reg.p_transient * geom.contact_area_cm2 / root  # seed 000 eq. 3.1
    binding = "force" if v_force <= v_pressure else "pressure"
    v = min(v_force, v_pressure)
    zeta_eff = reg.damping(zeta) / (2.0 * root)  # zeta sqrt(m_H / mu)
    factor = damped_peak_factor(zeta_eff)
    v_damped = v / factor
    return RegionLimits(
        **common, f_transient=reg.f_transient, p_transient=reg.p_transient,
        v_force=v_force, v_pressure=v_pressure, v_rel_max=v, binding=binding,
        energy=0.5 * mu * v**2,  # seed 000 eq. 3.4, 3.5
        energy_force=reg.f_transient**2 / (2.0 * reg.k),  # seed 000 eq. 3.4 with eq. 3.1
        reason=f"{binding} limit binds" + ("; contact damping binds" if factor > 1 else ""),
        zeta_eff=zeta_eff, peak_factor=factor, v_damped=v_damped,
        v_allowed=min(v, v_damped), clamped=clamped,
    )


def all_region_limits(geom: LinkGeometry, zeta: float = 0.4,
                      clamped: bool = False) -> dict[str, RegionLimits]:
    """region_limits for every region of the table, in table order."""
    return {name: region_limits(reg, geom, zeta, clamped) for name, reg in body_regions().items()}


def link_speed_limit(cfg: ControllerConfig, clamped: bool = False) -> float:
    """Load-side speed limit (rad/s): min over cfg.safety.regions of v_allowed / r, for a free
    body part or (``clamped``) one backed by a fixed surface; no design margin."""
    if not cfg.safety.regions:
        raise ConfigError("safety.regions is empty: no ISO/TS 15066 speed limit")
    geom = LinkGeometry.from_config(cfg)
    speeds = []
    for name in cfg.safety.regions:
        lim = region_limits(name, geom, cfg.safety.human_zeta, clamped)
        if not lim.transient_permitted:
            raise ConfigError(f"region {name} permits no transient contact")
        speeds.append(lim.v_allowed / geom.contact_radius)
    return min(speeds)


# --- Collision test device pass rule ---------------------------------------------------------


@dataclass(frozen=True)
class PassResult:
    """A force record judged against one region: transient (peak) and quasi-static checks,
    each against the lower of the force limit and the pressure limit times the contact area;
    the energy is information only."""

    region: str
    passed: bool
    contact_start_s: float | None
    area_cm2: float  # A_s, the contact area the pressure limits are multiplied by
    peak_force: float  # N
    peak_limit: float | None  # N, min(F_T, p_T A_s)
    peak_binding: str | None  # "force" or "pressure": which one gives peak_limit
    peak_ok: bool
    peak_margin_pct: float | None  # against peak_limit
    quasi_static_force: float  # N, max over t >= start + 0.5 s
    quasi_static_limit: float  # N, min(F_qs, p_qs A_s)
    quasi_static_binding: str  # "force" or "pressure"
    quasi_static_ok: bool
    quasi_static_margin_pct: float  # against quasi_static_limit
    energy: float  # J, F_peak^2 / (2 K), information
    energy_limit: float | None  # J, F_T^2 / (2 K), information
    energy_margin_pct: float | None  # information: the same ranking as the force margin
    notes: tuple[str, ...]

    def as_dict(self) -> dict[str, object]:
        d = dataclasses.asdict(self)
        d["notes"] = list(self.notes)
        return d


def binding_limit(force: float, pressure: float, area_cm2: float) -> tuple[float, str]:
    """The lower of a force limit (N) and a pressure limit (N/cm^2) times the area, and which
    one it is (ISO/TS 15066 Annex A: both apply)."""
    p_force = pressure * area_cm2
    return (force, "force") if force <= p_force else (p_force, "pressure")


def margin_pct(limit: float, value: float) -> float:
    """Margin to a limit in %: (limit - value) / limit * 100."""
    return (limit - value) / limit * 100.0


def evaluate_force_record(
    t: npt.ArrayLike,
    f: npt.ArrayLike,
    region: BodyRegion | str,
    area_cm2: float,
    contact_start_s: float | None = None,
) -> PassResult:
    """Judge a test-device force record (t in s, f in N) against ``region``'s limits, with
    the pressure limits taken over the contact area ``area_cm2``.

    Contact starts at ``contact_start_s`` or, if not given, at the first sample with f > 0.
    Quasi-static force is the max over t >= start + 0.5 s. Limits are maximum permissible
    values: a force equal to the limit passes. No contact at all passes with 100 % margins.
    """
    reg = body_region(region) if isinstance(region, str) else region
    if not (math.isfinite(area_cm2) and area_cm2 > 0):
        raise ConfigError("force record: the contact area must be finite and > 0")
    t_arr = np.asarray(t, dtype=float)
    f_arr = np.asarray(f, dtype=float)
    if t_arr.ndim != 1 or t_arr.shape != f_arr.shape:
        raise ConfigError("force record: t and f must be 1-D arrays of the same length")
    if not (np.all(np.isfinite(t_arr)) and np.all(np.isfinite(f_arr))):
        raise ConfigError("force record: t and f must be finite")
    if t_arr.size > 1 and np.any(np.diff(t_arr) <= 0):
        raise ConfigError("force record: t must be strictly increasing")

    notes: list[str] = []
    start = contact_start_s
    if start is None:
        touching = np.flatnonzero(f_arr > 0)
        start = float(t_arr[touching[0]]) if touching.size else None
    in_contact = t_arr >= start if start is not None else np.zeros(t_arr.shape, dtype=bool)
    peak = float(f_arr[in_contact].max()) if in_contact.any() else 0.0
    contact = peak > 0
    if not contact:
        notes.append("no contact in the record")

    late = t_arr >= start + QUASI_STATIC_AFTER_S if start is not None else in_contact
    qs = max(float(f_arr[late].max()), 0.0) if late.any() else 0.0
    if contact and not late.any():
        notes.append("record ends before contact start + 0.5 s: quasi-static phase not seen")
    qs_limit, qs_by = binding_limit(reg.f_quasi_static, reg.p_quasi_static, area_cm2)
    qs_ok = qs <= qs_limit
    energy = peak**2 / (2.0 * reg.k)  # seed 000 eq. 3.4 with eq. 3.1: E = F^2 / (2 K)

    peak_by: str | None = None
    if reg.transient_permitted:
        peak_limit, peak_by = binding_limit(reg.f_transient, reg.p_transient, area_cm2)
        peak_ok = peak <= peak_limit
        peak_margin: float | None = margin_pct(peak_limit, peak)
        e_limit: float | None = reg.f_transient**2 / (2.0 * reg.k)  # eq. 3.4 at v_rel_max
        e_margin: float | None = margin_pct(e_limit, energy)
    else:
        peak_limit = e_limit = peak_margin = e_margin = None
        peak_ok = not contact
        if contact:
            notes.append(f"{reg.name}: {NO_TRANSIENT}")
        else:
            peak_margin = e_margin = 100.0
    if not peak_ok and peak_limit is not None:
        notes.append(f"peak force {peak:.1f} N above the transient {peak_by} limit "
                     f"{peak_limit:g} N")
    if not qs_ok:
        notes.append(f"force after 0.5 s {qs:.1f} N above the quasi-static {qs_by} limit "
                     f"{qs_limit:g} N")
    return PassResult(
        region=reg.name, passed=peak_ok and qs_ok, contact_start_s=start, area_cm2=area_cm2,
        peak_force=peak, peak_limit=peak_limit, peak_binding=peak_by, peak_ok=peak_ok,
        peak_margin_pct=peak_margin, quasi_static_force=qs, quasi_static_limit=qs_limit,
        quasi_static_binding=qs_by, quasi_static_ok=qs_ok,
        quasi_static_margin_pct=margin_pct(qs_limit, qs), energy=energy,
        energy_limit=e_limit, energy_margin_pct=e_margin, notes=tuple(notes),
    )
