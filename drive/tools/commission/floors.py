"""Collision-detection floors from a free motion with the identified model.

Rule (docs/commissioning.md): the controller, configured with the identified model, runs a
representative free motion (no contact: up, down through the range and back, at the
configured trajectory limits) on the in-process HIL, once per observer. After the observer has
settled (SETTLE_S from the start), the estimate tau_d_hat of a contact-free motion is all
residual. The step already raises its threshold with speed, the recent reference acceleration
and the friction its dead zone leaves out (the allowance a(t) = cmd.threshold - the floor it
was run with), so the floor covers what that allowance leaves:

    e(t) = max(0, |tau_d_hat(t)| - a(t))
    floor = max e + K_RMS * rms(e)                            (N m at the link, K_RMS = 3)

so that no threshold is read off a benchmark or hard-coded, and the motion's own error is not
counted twice. The floors go to ``collision.floors`` (one entry per observer), which replaces
the observer's built-in floor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drive.errors import ConfigError
from drive.scenario import Scenario
from drive.sim import run_signals
from firmware_py.config import ControllerConfig
from firmware_py.step import Controller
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


def residual_floor(tau_d_hat: np.ndarray, allowance: np.ndarray | float = 0.0) -> float:
    """max e + K_RMS rms(e), e = max(0, |tau_d_hat| - allowance) (the module's rule)."""
    x = np.asarray(tau_d_hat, dtype=float)
    a = np.broadcast_to(np.asarray(allowance, dtype=float), x.shape)
    if x.size == 0 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(a))):
        raise ConfigError("detection floor: the free-motion estimate is empty or not finite")
    e = np.maximum(0.0, np.abs(x) - a)
    return float(np.max(e) + K_RMS * math.sqrt(float(np.mean(e * e))))


def calibrate_floors(cfg: ControllerConfig, plant: PlantParams,
                     observers: Sequence[str] | None = None, seconds: float = 6.0
                     ) -> dict[str, float]:
    """Detection floor per observer (N m at the link) by the module's rule: the ones named,
    or every observer the configured sensors can feed."""
    requested = tuple(observers or ())
    if not (math.isfinite(seconds) and seconds > 3.0 * SETTLE_S):
        raise ConfigError(f"detection floor: the free motion must last > {3 * SETTLE_S:g} s")
    scenario = free_motion(seconds)
    floors: dict[str, float] = {}
    for kind in requested or OBSERVERS:
        c = replace(cfg, {"observer": {"kind": kind}})
        try:
            base = Controller(c).threshold  # what the run's threshold stands on
        except ConfigError:
            if kind in requested:
                raise
            continue  # an observer the joint's sensors cannot feed (medob, motor encoder only)
        data = run_signals(plant, c, scenario)[1]
        m = data["t"] >= SETTLE_S
        floors[kind] = residual_floor(data["cmd_tau_d_hat"][m], data["cmd_threshold"][m] - base)
    return floors
