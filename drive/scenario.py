"""Scenarios: a set-point schedule for the controller and the contact set-up of the HIL.

``Scenario`` drives one joint; ``ArmScenario`` the seed 003 arm in Cartesian space."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from drive.errors import UsageError
from firmware_py.arm import fk
from firmware_py.controllers.opspace import CartesianSetpoint
from firmware_py.step import Setpoint
from firmware_py.tomlconf import replace
from hil.params import PlantParams

MAX_PHASES = 64  # contact phases over one loop tick that a sweep (--phases) may ask for


def check_phases(phases: int, flag: str = "--phases", least: int = 1) -> None:
    """A UsageError unless ``phases`` is a count of contact phases a sweep takes."""
    if not least <= phases <= MAX_PHASES:
        raise UsageError(f"{flag} must be in {least}..{MAX_PHASES}")


@dataclass(frozen=True)
class Scenario:
    """Enable at ``enable_s``, then move through ``moves`` (time s, link angle deg)."""

    name: str
    duration_s: float
    moves: tuple[tuple[float, float], ...] = ()
    enable_s: float = 0.0
    plant: dict[str, Any] = field(default_factory=dict)  # overrides of the HIL plant

    def setpoint(self, t: float, sp: Setpoint) -> None:
        """Write the set point for time ``t`` into ``sp``."""
        sp.enable = t >= self.enable_s
        sp.run = bool(self.moves) and t >= self.moves[0][0]
        for t_move, deg in self.moves:
            if t >= t_move:
                sp.position = math.radians(deg)

    def plant_params(self, base: PlantParams) -> PlantParams:
        """``base`` with this scenario's overrides."""
        return replace(base, self.plant) if self.plant else base

    @property
    def target_deg(self) -> float:
        return self.moves[-1][1] if self.moves else 0.0


def demo() -> Scenario:
    """Move 0 -> 30 deg and hold; an ISO hand strikes the link at 2.0 s at 0.25 m/s; release."""
    lever, speed, t_hit, target = 0.5, 0.25, 2.0, 30.0
    lead = 0.1  # the hand appears 0.1 s before it reaches the link
    surface = target + math.degrees(speed * lead / lever)
    return Scenario(
        name="demo", duration_s=5.0, moves=((0.1, target),), enable_s=0.0,
        plant={"contact": {"kind": "free", "region": "hand_fingers", "surface_deg": surface,
                           "lever": lever, "side": "above", "speed": speed,
                           "start_s": t_hit - lead, "end_s": 3.0}},
    )


def hold(duration_s: float, position_deg: float) -> Scenario:
    """Move to ``position_deg`` and hold, no contact (``jointsense run`` default)."""
    return Scenario(name="hold", duration_s=duration_s, moves=((0.1, position_deg),))


@dataclass(frozen=True)
class ArmScenario:
    """Enable at ``enable_s`` and go to the circle's start (``centre`` + (radius, 0)); from
    ``circle_s`` trace the circle counter-clockwise once per ``period_s``. ``plant``: overrides
    of the arm plant (``contact``, ``push`` tables of ``hil.arm``)."""

    name: str
    duration_s: float
    centre: tuple[float, float]  # m
    radius: float = 0.0  # m; 0 holds the centre
    period_s: float = 4.0
    circle_s: float = 0.5
    enable_s: float = 0.0
    plant: dict[str, Any] = field(default_factory=dict)

    def setpoint(self, t: float, sp: CartesianSetpoint) -> None:
        """Write the Cartesian set point (position and velocity) for time ``t`` into ``sp``."""
        sp.enable = sp.run = t >= self.enable_s
        w = 2.0 * math.pi / self.period_s
        ph = w * (t - self.circle_s) if t >= self.circle_s and self.radius > 0 else 0.0
        moving = ph > 0.0
        sp.x = self.centre[0] + self.radius * math.cos(ph)
        sp.y = self.centre[1] + self.radius * math.sin(ph)
        sp.vx = -self.radius * w * math.sin(ph) if moving else 0.0
        sp.vy = self.radius * w * math.cos(ph) if moving else 0.0


def arm_demo() -> ArmScenario:
    """rdht2: a 5 cm circle in 4 s from the start pose; at 3.0 s a hand pushes the end effector
    with 6 N (down and back) for 1.5 s and the arm yields by K_e^-1 F; release; the circle goes
    on."""
    from hil.presets import arm_preset

    pr = arm_preset("rdht2")
    x0, y0 = fk(pr.geometry, (math.radians(pr.initial_deg[0]), math.radians(pr.initial_deg[1])))
    r = 0.05
    return ArmScenario(
        name="arm_demo", duration_s=8.0, centre=(x0 - r, y0), radius=r, period_s=4.0,
        circle_s=0.5,
        plant={"push": {"fx": -3.0, "fy": -5.2, "start_s": 3.0, "ramp_s": 0.2, "hold_s": 1.5}})


SCENARIOS = {"demo": demo}
