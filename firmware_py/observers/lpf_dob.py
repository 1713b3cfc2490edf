"""LPF disturbance observer on the rigid load-side model (seed 000 fig. 2.12a, eq. 3.6).

Q filters (``observer.q_order``):

- 1: Q(s) = 1 / (tau s + 1);
- 3: the binomial Q of seed 002 eq. 17,
  Q(s) = (3 tau s + 1) / ((tau s)^3 + 3 (tau s)^2 + 3 tau s + 1).

Time constant: this module uses tau = 1 / w_c with w_c = 2 pi ``bandwidth_hz``. Seed 002 prints
tau = 2 pi / w_c, which for the same number would put the filter 2 pi^2 (about 40x) slower
than the cutoff named; we read it as a misprint. With tau = 1/w_c the third-order Q has its
-3 dB point at about 1.64 f_c, a 1.30x resonance peak and 25 % step overshoot (its numerator
zero), and settles to 2 % in about 7.9 / w_c; the first-order Q settles in 3.9 / w_c.

The speed path Q(s)*s is discretised as one filter (bilinear transform) acting on the
drive's speed, so no encoder angle is ever differenced here.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

from firmware_py.config import ControllerConfig
from firmware_py.fxmath import sat
from firmware_py.observers import ObserverInput
from firmware_py.observers.iir import Iir

TAU_D_BOUND = 500.0  # N m at the link: no estimate is physically larger


def q_filter(order: int, bandwidth_hz: float) -> tuple[list[float], list[float]]:
    """Continuous Q(s) as (num, den), highest power first, tau = 1/(2 pi bandwidth_hz)."""
    tau = 1.0 / (2.0 * math.pi * bandwidth_hz)
    if order == 1:
        return [1.0], [tau, 1.0]
    if order == 2:
        return [1.0], [tau * tau, 2.0 * tau, 1.0]
    if order == 3:  # seed 002 eq. 17
        return [3.0 * tau, 1.0], [tau**3, 3.0 * tau**2, 3.0 * tau, 1.0]
    raise ValueError(f"no Q filter of order {order}")


def times_s(num: list[float], k: int) -> list[float]:
    """num(s) * s^k."""
    return list(num) + [0.0] * k


@dataclass(slots=True)
class LpfDobState:
    zq: array = field(default_factory=lambda: array("d"))  # Q memory (torque path)
    zd: array = field(default_factory=lambda: array("d"))  # Q*s memory (speed path)


class LpfDob:
    """tau_d hat = Q (i tau_M - i tau_f - tau_g) - Q s (J omega_L), bilinear, per tick."""

    name = "lpf_dob"
    detection_floor = 0.0  # N m, lowest collision threshold its noise allows

    def __init__(self, cfg: ControllerConfig) -> None:
        m = cfg.model
        self.ratio = m.ratio
        self.j = m.j
        num, den = q_filter(cfg.observer.q_order, cfg.observer.bandwidth_hz)
        fs = cfg.loop.rate_hz
        self.q = Iir.bilinear(num, den, fs)
        self.qs = Iir.bilinear(times_s(num, 1), den, fs)  # Q*s as one filter

    def init_state(self, inp: ObserverInput) -> LpfDobState:
        u = self.ratio * (inp.tau_m - inp.tau_f) - inp.tau_g
        w = self.j * inp.omega_m / self.ratio
        return LpfDobState(zq=self.q.memory(u), zd=self.qs.memory(w))

    def update(self, s: LpfDobState, inp: ObserverInput) -> float:
        u = self.ratio * (inp.tau_m - inp.tau_f) - inp.tau_g  # seed 000 eq. 3.6
        y = self.q.step(s.zq, u)
        v = self.qs.step(s.zd, self.j * inp.omega_m / self.ratio)
        return sat(y - v, -TAU_D_BOUND, TAU_D_BOUND)
