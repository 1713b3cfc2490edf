"""Collision-detection floors from a free motion with the identified model.

Rule (docs/commissioning.md): the controller, configured with the identified model, runs a
representative free motion (no contact: up, down through the range and back, at the
configured trajectory limits) on the in-process HIL, once per observer. After the observer has
settled (SETTLE_S from the start), the estimate tau_d_hat of a contact-free motion is all
residual, and the observer's floor is

    floor = max |tau_d_hat| + K_RMS * rms(tau_d_hat)          (N m at the link, K_RMS = 3)

so that no threshold is read off a benchmark or hard-coded. The floors go to
``collision.floors`` (one entry per observer), which replaces the observer's built-in floor.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from drive.errors import ConfigError
from drive.scenario import Scenario
from drive.sim import run_in_process
from firmware_py.config import ControllerConfig
from firmware_py.tomlconf import replace
from hil.params import PlantParams

OBSERVERS = ("lpf_dob", "medob", "hosm", "flex_kf")
SETTLE_S = 0.5  # s from the start: the observer's initial transient is left out
K_RMS = 3.0
MOVES_DEG = (60.0, -30.0, 0.0)  # the free motion's set points, one per third of the run


def free_motion(seconds: float) -> Scenario:
    """Up to 60 deg, down to -30 deg, back to 0, one third of ``seconds`` each."""
    third = seconds / 3.0
    return Scenario("free_motion", seconds,
                    moves=tuple((0.1 + k * third, deg) for k, deg in enumerate(MOVES_DEG)))


def residual_floor(tau_d_hat: np.ndarray) -> float:
    """max |tau_d_hat| + K_RMS rms(tau_d_hat) (the module's rule)."""
    x = np.asarray(tau_d_hat, dtype=float)
    if x.size == 0 or not np.all(np.isfinite(x)):
        raise ConfigError("detection floor: the free-motion estimate is empty or not finite")
    return float(np.max(np.abs(x)) + K_RMS * math.sqrt(float(np.mean(x * x))))


def calibrate_floors(cfg: ControllerConfig, plant: PlantParams,
                     observers: Sequence[str] = OBSERVERS, seconds: float = 6.0
                     ) -> dict[str, float]:
    """Detection floor per observer (N m at the link) by the module's rule."""
    if not (math.isfinite(seconds) and seconds > 3.0 * SETTLE_S):
        raise ConfigError(f"detection floor: the free motion must last > {3 * SETTLE_S:g} s")
    scenario = free_motion(seconds)
    floors: dict[str, float] = {}
    for kind in observers:
        c = replace(cfg, {"observer": {"kind": kind}})
        with tempfile.TemporaryDirectory(prefix="jointsense-floors-") as d:
            run_in_process(plant, c, scenario, Path(d))
            data = np.genfromtxt(Path(d) / "signals.csv", delimiter=",", names=True)
        floors[kind] = residual_floor(data["cmd_tau_d_hat"][data["t"] >= SETTLE_S])
    return floors
