"""The collision-test instrument of the HIL: the region's spring, a damping pad and a force
sensor at a contact point (like the commercial ISO/TS 15066 measuring devices).

The force is read at the HIL's internal rate from the true tau_d trace that
``Plant.advance`` already writes (``run_in_process(..., trace=True)``): with no push and no
load torque, tau_d = side * F * lever (``hil/plant.py``), so F = side * tau_d / lever exactly,
sample by sample. The per-tick ``force_peak`` would keep the peak but lose its timing within
a tick, which the 0.5 s quasi-static boundary and the detection time need.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from firmware_py.errors import ConfigError
from firmware_py.iso15066 import PassResult, evaluate_force_record
from hil.params import PlantParams


@dataclass(frozen=True)
class ForceRecord:
    """Force against time at the instrument's sensor (internal rate)."""

    t: npt.NDArray[np.float64]  # s, n / rate: the time of the state sample n is computed from
    f: npt.NDArray[np.float64]  # N, >= 0
    region: str
    contact_start_s: float | None  # first sample with f > 0

    @property
    def peak(self) -> float:
        return float(self.f.max()) if self.f.size else 0.0

    def after(self, t0: float) -> float:
        """The largest force the reaction to a detection at t0 lets build: the maximum at
        t >= t0, from the end of a fall already under way at t0 (the impact's own rebound,
        which no command sent at t0 changes); 0 when the record ends before t0."""
        late = self.f[self.t >= t0]
        rising = np.flatnonzero(np.diff(late) >= 0.0)  # the fall at t0 ends at the first rise
        start = int(rising[0]) if rising.size else late.size - 1
        return float(late[start:].max()) if late.size else 0.0

    def released_at(self, t0: float, level: float) -> float | None:
        """First time >= t0 from which the force stays at or below ``level``; None if never."""
        above = np.flatnonzero((self.t >= t0) & (self.f > level))
        if above.size == 0:
            return t0
        last = above[-1]
        return float(self.t[last + 1]) if last + 1 < self.t.size else None


@dataclass(frozen=True)
class CollisionTestDevice:
    """A fixed collision-test device (or a body part) at the link, as plant overrides."""

    region: str
    surface_deg: float  # link angle at which the pad is touched
    lever: float = 0.5  # m, pivot to contact point
    side: Literal["above", "below"] = "above"
    kind: Literal["device", "clamped", "free"] = "device"
    pad_damping: float = 0.0  # N s/m; 0: the body's 2 zeta sqrt(K m_H)
    start_s: float = 0.0

    def plant_overrides(self) -> dict[str, Any]:
        """The ``contact`` table of a Scenario's plant overrides."""
        return {"contact": {"kind": self.kind, "region": self.region,
                            "surface_deg": self.surface_deg, "lever": self.lever,
                            "side": self.side, "speed": 0.0, "pad_damping": self.pad_damping,
                            "start_s": self.start_s}}


def force_record(trace: array | npt.ArrayLike, plant: PlantParams) -> ForceRecord:
    """The contact force at the internal rate from a run's true tau_d trace."""
    if plant.push.torque != 0.0:
        raise ConfigError("the instrument needs push.torque = 0 (tau_d must be contact only)")
    co = plant.contact
    if co.kind == "none":
        raise ConfigError("the instrument needs a contact (contact.kind is 'none')")
    tau = np.asarray(trace, dtype=float)
    side = 1.0 if co.side == "above" else -1.0
    f = np.maximum(side * tau / co.lever, 0.0)  # tau_d = side F lever, hil/plant.py
    t = np.arange(tau.size) / plant.simulation.rate_hz  # docs/metrics.md, "Timestamps"
    touching = np.flatnonzero(f > 0)
    start = float(t[touching[0]]) if touching.size else None
    return ForceRecord(t=t, f=f, region=co.region, contact_start_s=start)


def judge(rec: ForceRecord, area_cm2: float) -> PassResult:
    """The device pass rule: peak under the transient limit, force from 0.5 s after contact
    under the quasi-static limit, each the lower of force and pressure x ``area_cm2``."""
    return evaluate_force_record(rec.t, rec.f, rec.region, area_cm2, rec.contact_start_s)


def decimate_max(rec: ForceRecord, factor: int) -> tuple[npt.NDArray[np.float64],
                                                         npt.NDArray[np.float64]]:
    """(t, f) reduced by ``factor`` keeping each block's maximum (peaks survive plotting)."""
    n = rec.f.size // factor * factor
    if factor <= 1 or n == 0:
        return rec.t, rec.f
    return rec.t[:n:factor], rec.f[:n].reshape(-1, factor).max(axis=1)

