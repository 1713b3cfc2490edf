"""Multi-encoder disturbance observer, MEDOB (seed 000 eq. 2.15, fig. 2.13).

tau_d hat = Q (i tau_M - i tau_f - tau_g) - Q s^2 (i J_M theta_M + J_L theta_L)

K_s is not needed. Both accelerations come from the encoder angles through the single filter
Q(s) s^2 (bilinear), so no angle is differenced. Q s^2 is proper only for a Q of relative
degree 2 or more: ``q_order`` 3 uses the binomial Q of seed 002 eq. 17; ``q_order`` 1 uses the
second-order binomial 1/(tau s + 1)^2 with the same tau = 1/w_c (see ``lpf_dob``).

Needs the load encoder: building it with ``loop.use_load_encoder = false`` raises ConfigError.
A tick whose load angle is missing (nan) uses theta_M / i instead (the rigid model).
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.fxmath import sat
from firmware_py.observers import ObserverInput
from firmware_py.observers.iir import Iir
from firmware_py.observers.lpf_dob import TAU_D_BOUND, q_filter, times_s


def accel_filters(cfg: ControllerConfig) -> tuple[Iir, Iir]:
    """(Q, Q s^2) by the bilinear transform, Q of relative degree >= 2."""
    order = 2 if cfg.observer.q_order == 1 else cfg.observer.q_order
    num, den = q_filter(order, cfg.observer.bandwidth_hz)
    fs = cfg.loop.rate_hz
    return Iir.bilinear(num, den, fs), Iir.bilinear(times_s(num, 2), den, fs)


@dataclass(slots=True)
class MedobState:
    zq: array = field(default_factory=lambda: array("d"))  # Q memory (torque path)
    za: array = field(default_factory=lambda: array("d"))  # Q s^2 memory (angle path)


class Medob:
    """MEDOB with the motor and load encoders."""

    name = "medob"
    detection_floor = 0.0  # N m, lowest collision threshold its noise allows

    def __init__(self, cfg: ControllerConfig) -> None:
        if not cfg.loop.use_load_encoder:
            raise ConfigError("observer 'medob' needs the load encoder (loop.use_load_encoder)")
        m = cfg.model
        self.ratio = m.ratio
        self.ij_m = m.ratio * m.j_m
        self.j_l = m.j_l
        self.q, self.qs2 = accel_filters(cfg)

    def _angles(self, inp: ObserverInput) -> float:
        th_l = inp.theta_l if inp.theta_l == inp.theta_l else inp.theta_m / self.ratio
        return self.ij_m * inp.theta_m + self.j_l * th_l

    def init_state(self, inp: ObserverInput) -> MedobState:
        u = self.ratio * (inp.tau_m - inp.tau_f) - inp.tau_g
        return MedobState(zq=self.q.memory(u), za=self.qs2.memory(self._angles(inp)))

    def update(self, s: MedobState, inp: ObserverInput) -> float:
        # seed 000 eq. 2.15, with i*tau_f (friction on the motor side) and gravity
        u = self.ratio * (inp.tau_m - inp.tau_f) - inp.tau_g
        y = self.q.step(s.zq, u)
        acc = self.qs2.step(s.za, self._angles(inp))
        return sat(y - acc, -TAU_D_BOUND, TAU_D_BOUND)
