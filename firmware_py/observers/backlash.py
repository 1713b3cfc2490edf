"""Backlash torque add-on (seed 000 eq. 2.16): tau_bl hat = J_L s^2 (theta_M / i - theta_L).

The twist's acceleration goes through the same Q(s) s^2 as the MEDOB (one bilinear filter on
the angle difference); the result is added to an observer's tau_d hat (seed 000 [20]) to see a
contact earlier while the gearbox crosses its play. Needs the load encoder.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.fxmath import sat
from firmware_py.observers import ObserverInput
from firmware_py.observers.lpf_dob import TAU_D_BOUND
from firmware_py.observers.medob import accel_filters


@dataclass(slots=True)
class BacklashState:
    z: array = field(default_factory=lambda: array("d"))


class BacklashTorque:
    """tau_bl hat at the link (N m), per tick."""

    def __init__(self, cfg: ControllerConfig) -> None:
        if not cfg.loop.use_load_encoder:
            raise ConfigError("the backlash estimate needs the load encoder "
                              "(loop.use_load_encoder)")
        self.ratio = cfg.model.ratio
        self.j_l = cfg.model.j_l
        self.qs2 = accel_filters(cfg)[1]

    def _twist(self, inp: ObserverInput) -> float:
        th_l = inp.theta_l if inp.theta_l == inp.theta_l else inp.theta_m / self.ratio
        return self.j_l * (inp.theta_m / self.ratio - th_l)

    def init_state(self, inp: ObserverInput) -> BacklashState:
        return BacklashState(z=self.qs2.memory(self._twist(inp)))

    def update(self, s: BacklashState, inp: ObserverInput) -> float:
        # seed 000 eq. 2.16
        return sat(self.qs2.step(s.z, self._twist(inp)), -TAU_D_BOUND, TAU_D_BOUND)
