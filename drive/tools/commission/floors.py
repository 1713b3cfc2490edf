"""Collision-detection floors from a free motion with the identified model.

Rule (docs/commissioning.md): the controller, configured with the identified model, runs a
representative free motion (no contact: up, down through the range and back, at the
configured trajectory limits) once, on the in-process HIL or on the drive's bus. Every
observer's estimate of that motion is then the step replayed on the recorded feedback (the
step is pure, and an observer reads only the feedback: ``replay``). After the observer has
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
from pathlib import Path
from typing import Any

import numpy as np

from drive.errors import ConfigError
from drive.loop import ControlLoop
from drive.record import FEEDBACK_COLS
from drive.scenario import Scenario
from drive.sim import run_controller_on_bus, run_signals
from firmware_py.config import ControllerConfig
from firmware_py.step import Command, Controller, Feedback, Setpoint
from firmware_py.tomlconf import replace
from hil.params import PlantParams

OBSERVERS = ("lpf_dob", "medob", "hosm", "flex_kf")
SETTLE_S = 0.5  # s from the start: the observer's initial transient is left out
K_RMS = 3.0
MOVES_DEG = (60.0, -30.0, 0.0)  # the free motion's set points, one per third of the run


def free_motion(seconds: float) -> Scenario:
    """Up to 60 deg, down to -30 deg, back to 0, one third of ``seconds`` each."""
    if not (math.isfinite(seconds) and seconds > 3.0 * SETTLE_S):
        raise ConfigError(f"detection floor: the free motion must last > {3 * SETTLE_S:g} s")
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


def replay(ctl: Controller, data: Any, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(tau_d_hat, threshold) that the step ``ctl`` computes from a run's recorded feedback
    and the scenario's set points, tick by tick as the loop called it."""
    x, fb, sp, cmd = ctl.initial_state(), Feedback(), Setpoint(), Command()
    cols = [np.asarray(data[c], dtype=float) for c in ("t", *FEEDBACK_COLS)]
    est, thr = np.empty(cols[0].size), np.empty(cols[0].size)
    for j, (t, th_m, w_m, iq, th_l, i_a, fault) in enumerate(zip(*cols, strict=True)):
        fb.motor_angle, fb.motor_speed, fb.iq = float(th_m), float(w_m), float(iq)
        fb.load_angle, fb.phase_current, fb.drive_fault = float(th_l), float(i_a), bool(fault)
        scenario.setpoint(float(t), sp)
        ctl.step(x, fb, sp, cmd)
        est[j], thr[j] = cmd.tau_d_hat, cmd.threshold
    return est, thr


def floors_of_run(cfg: ControllerConfig, data: Any, scenario: Scenario,
                  observers: Sequence[str] = ()) -> dict[str, float]:
    """Detection floor per observer (N m at the link) by the module's rule from one recorded
    free motion: the ones named, or every observer the configured sensors can feed. Each is
    replayed without a collision reaction, so its allowance follows the motion's reference."""
    requested = tuple(observers)
    floors: dict[str, float] = {}
    for kind in requested or OBSERVERS:
        try:
            ctl = Controller(replace(cfg, {"observer": {"kind": kind},
                                           "collision": {"reaction": "none"}}))
        except ConfigError:
            if kind in requested:
                raise
            continue  # an observer the joint's sensors cannot feed (medob, motor encoder only)
        est, thr = replay(ctl, data, scenario)
        m = data["t"] >= SETTLE_S
        floors[kind] = residual_floor(est[m], thr[m] - ctl.threshold)  # less what it stood on
    return floors


def _motion_completed(loop: ControlLoop, reacted: bool = True) -> None:
    """A faulted or interrupted free motion sets no floor, nor one the collision reaction
    changed: its residuals are not those of the free motion."""
    if loop.faulted:
        raise ConfigError(f"detection floor: the free motion faulted ({loop.faults[0].reason})")
    if loop.stopped:
        raise ConfigError(f"detection floor: the free motion was stopped ({loop.stopped})")
    k = loop.stats.first_collision_tick
    if reacted and k >= 0:
        raise ConfigError(f"detection floor: the free motion flagged a collision at "
                          f"{k * loop.dt:.3f} s and reacted; is the link's path clear, or are "
                          f"collision.threshold and floors below this joint's noise?")


def floors_on_bus(cfg: ControllerConfig, bus_config: dict[str, Any], seconds: float,
                  out_dir: Path, lockstep: bool = False) -> dict[str, float]:
    """``floors_of_run`` of the free motion run on the drive's bus (``lockstep``: the peer is a
    lockstep HIL); the run's record stays in ``out_dir``."""
    scenario = free_motion(seconds)
    out_dir.mkdir(parents=True, exist_ok=True)
    loop, _ = run_controller_on_bus(bus_config, cfg, scenario, out_dir, lockstep=lockstep)
    _motion_completed(loop)
    data = np.genfromtxt(out_dir / "signals.csv", delimiter=",", names=True)
    return floors_of_run(cfg, data, scenario)


def calibrate_floors(cfg: ControllerConfig, plant: PlantParams,
                     observers: Sequence[str] | None = None, seconds: float = 6.0,
                     react: bool = True) -> dict[str, float]:
    """``floors_of_run`` of the free motion run on the in-process HIL. ``react=False`` runs
    it without the collision reaction, so an observer whose own floor is below its noise on
    this joint still gets the floor its free motion gives (the bench's judging, not a
    commissioning: there a flag refuses, as on a drive)."""
    scenario = free_motion(seconds)
    run_cfg = cfg if react else replace(cfg, {"collision": {"reaction": "none"}})
    res, data = run_signals(plant, run_cfg, scenario)
    _motion_completed(res.loop, reacted=react)
    return floors_of_run(cfg, data, scenario, observers or ())
