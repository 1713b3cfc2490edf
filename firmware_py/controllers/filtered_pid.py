"""Filtered PID torque loop of a hydrostatic transmission unit (seed 003 eq. 13, 14).

The unit is the second-order P(s) = w^2 / (s^2 + 2 xi w s + w^2) of eq. 9 from T_a = i tau_M to
the transmitted (pressure-sensed) torque T_r. C(s) = k_p + k_i / s + k_d s / (tau_d s + 1) on
T_s - T_r, placed so that its numerator cancels P's poles and the closed loop is
w_t^2 / (s^2 + 2 xi_t w_t s + w_t^2) (eq. 13):

    kbar_p = xi w_t / (xi_t w),  kbar_i = w_t / (2 xi_t),  kbar_d = w_t / (2 xi_t w^2),
    tau_d = 1 / (2 xi_t w_t),    k_i = kbar_i,  k_p = kbar_p - k_i tau_d,  k_d = kbar_d - k_p tau_d

C(s) = (kbar_d s^2 + kbar_p s + kbar_i) / (s (tau_d s + 1)) runs as one filter (bilinear). The
friction and spring-rate precompensation of eq. 3 (the step's friction model, ``friction.model
= "quadratic"``) is added to its output. At configuration the discrete closed loop (zero-order
hold, one tick of delay) must be stable.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

from firmware_py.config import ControllerConfig
from firmware_py.controllers import TorqueInput, check_stable, discrete_stable, rest_memory
from firmware_py.observers.iir import Iir


def pole_placement(xi: float, w: float, xi_t: float, w_t: float) -> dict[str, float]:
    """Seed 003 eq. 14 (w, w_t in rad/s): the barred gains, tau_d and k_p, k_i, k_d."""
    kbp = xi * w_t / (xi_t * w)
    kbi = w_t / (2.0 * xi_t)
    kbd = w_t / (2.0 * xi_t * w * w)
    tau_d = 1.0 / (2.0 * xi_t * w_t)
    k_i = kbi
    k_p = kbp - k_i * tau_d
    k_d = kbd - k_p * tau_d
    return {"kbar_p": kbp, "kbar_i": kbi, "kbar_d": kbd, "tau_d": tau_d,
            "k_p": k_p, "k_i": k_i, "k_d": k_d}


@dataclass(slots=True)
class PidState:
    z: array = field(default_factory=lambda: array("d"))


class FilteredPid:
    """Seed 003's low-level torque controller."""

    name = "filtered_pid"

    def __init__(self, cfg: ControllerConfig) -> None:
        c = cfg.controller
        self.ratio = cfg.model.ratio
        self.w, self.xi = 2.0 * math.pi * c.omega_hz, c.xi
        self.gains = pole_placement(c.xi, self.w, c.xi_t, 2.0 * math.pi * c.omega_t_hz)
        num, den = self.feedback_tf()
        self.c = Iir.bilinear(num, den, cfg.loop.rate_hz)
        self._unit = self.c.memory(1.0)
        r = discrete_stable(self.unit_tf(), (num, den), cfg.loop.rate_hz)
        check_stable(self.name, r, "on the eq. 9 unit")

    def unit_tf(self) -> tuple[list[float], list[float]]:
        """Eq. 9's P(s) from T_a to T_r."""
        w = self.w
        return [w * w], [1.0, 2.0 * self.xi * w, w * w]

    def feedback_tf(self) -> tuple[list[float], list[float]]:
        g = self.gains
        return [g["kbar_d"], g["kbar_p"], g["kbar_i"]], [g["tau_d"], 1.0, 0.0]

    def forward_tf(self) -> tuple[list[float], list[float]]:
        return self.feedback_tf()

    def init_state(self) -> PidState:
        return PidState(z=self.c.memory())

    def reset(self, s: PidState, inp: TorqueInput) -> None:
        rest_memory(s.z, self._unit, 0.0)  # C has an integrator: start from zero error

    def start_at(self, s: PidState, t_a: float) -> None:
        """Rest at zero error with the output t_a (its integrator carries it): a start that
        keeps the torque the unit transmits now."""
        self.c.hold_output(s.z, t_a)

    def update(self, s: PidState, inp: TorqueInput) -> float:
        t_a = self.c.step(s.z, inp.tau_des - inp.tau_meas)  # eq. 13
        return t_a + self.ratio * inp.tau_f  # eq. 3 precompensation
