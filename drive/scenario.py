"""Scenarios: a set-point schedule for the controller and the contact set-up of the HIL."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from firmware_py.step import Setpoint
from firmware_py.tomlconf import replace
from hil.params import PlantParams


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


SCENARIOS = {"demo": demo}
