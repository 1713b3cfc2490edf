"""Detection floors from a free move: what each observer reads when nothing touches the link.

The rule (docs/metrics.md, "Detection floors"): run a representative free motion with no
contact and, for each observer, floor = max|tau_d_hat| + 3 rms(tau_d_hat) over the samples
after the observer has settled. The result is the ``collision.floors`` table of the config.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from drive.errors import UsageError
from drive.scenario import Scenario
from drive.sim import run_in_process
from firmware_py.config import ControllerConfig
from firmware_py.tomlconf import replace
from hil.params import PlantParams

OBSERVERS = ("lpf_dob", "medob", "hosm", "flex_kf")
SETTLE_S = 0.2  # the step's 0.1 s warm-up, then 0.1 s more for the observer to settle
MOVE_DEG = 30.0  # 0 -> 30 -> 0 deg at the configured speed and acceleration


def free_move(seconds: float) -> Scenario:
    """Out to MOVE_DEG at 0.1 s and back at half time: speed, acceleration and standstill."""
    return Scenario("free_move", seconds, moves=((0.1, MOVE_DEG), (0.1 + seconds / 2, 0.0)))


def calibrate_floors(cfg: ControllerConfig, plant: PlantParams,
                     observers: Iterable[str] = OBSERVERS,
                     seconds: float = 3.0) -> dict[str, float]:
    """floor = max|tau_d_hat| + 3 rms(tau_d_hat) after SETTLE_S of a free move, per observer."""
    if not seconds > 2 * SETTLE_S:
        raise UsageError(f"the free move must last more than {2 * SETTLE_S:g} s")
    plant = replace(plant, {"contact": {"kind": "none"}, "push": {"torque": 0.0}})
    out = {}
    for kind in observers:
        c = replace(cfg, {"observer": {"kind": kind}, "collision": {"reaction": "none"}})
        with tempfile.TemporaryDirectory(prefix="jointsense-floors-") as d:
            run_in_process(plant, c, free_move(seconds), Path(d))
            sig = np.genfromtxt(Path(d) / "signals.csv", delimiter=",", names=True)
        est = sig["cmd_tau_d_hat"][sig["t"] >= SETTLE_S]
        out[kind] = float(np.max(np.abs(est)) + 3.0 * np.sqrt(np.mean(est**2)))
    return out
