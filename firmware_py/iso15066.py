"""ISO/TS 15066:2016 Annex A body model (tables A.2, A.3), shipped as package data."""

from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass
from importlib import resources

from firmware_py.errors import ConfigError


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
