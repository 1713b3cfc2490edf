"""DOB-based torque-mode control of a series elastic actuator (seed 002).

Motor side (eq. 9) with the spring torque tau measured: J_M theta_m'' + beta_M theta_m' =
u - tau / N + d. The disturbance observer (binomial Q of eq. 17, bilinear at the loop rate)

    d_hat = Q(s) (J_M s + beta_M) omega_m - Q(s) (u - tau / N)

rejects d (motor and cable friction) below the Q cutoff, so the motor behaves like the nominal
G_n of eq. 11; an outer PID on the torque error (the paper's gains, u in N m at the motor per
N m of error; D on the error with a first-order roll-off) closes the loop:
u = PID(tau_des - tau) - d_hat. Zero-torque mode (section IV-C) is tau_des = 0.

Q's time constant: tau = 1 / w_c (the usual definition, see ``lpf_dob.q_filter``; the seed
prints 2 pi / w_c). Robust stability of the DOB loop (eq. 14, 15) is checked at configuration:
||Delta Q||_inf < 1 with Delta = G / G_n - 1 for every beta_M in ``dob_beta_range`` (the
paper's only stated uncertainty: beta_M at low and high speed) and J_M within
``dob_inertia_uncertainty``; G is the motor on the spring with the subject held (eq. 11).
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from firmware_py.config import ControllerConfig
from firmware_py.controllers import TorqueInput, check_stable, discrete_stable, rest_memory
from firmware_py.errors import ConfigError
from firmware_py.observers.iir import Iir
from firmware_py.observers.lpf_dob import q_filter


def _motor_on_spring(n: float, k: float, j: float, beta: float) -> tuple[list[float], ...]:
    """G from i*tau_M to the spring torque with the output held: k / (N^2 J s^2 + N^2 b s + k)."""
    return [k], [n * n * j, n * n * beta, k]


def dob_robustness(cfg: ControllerConfig) -> tuple[float, float]:
    """(||Delta Q||_inf, frequency in Hz where it peaks) over the stated uncertainty."""
    from scipy import signal  # a design-time import: the step never needs it

    c, m = cfg.controller, cfg.model
    fs = cfg.loop.rate_hz
    num, den = q_filter(3, c.q_cutoff_hz)
    qb, qa = signal.bilinear(num, den, fs=fs)
    f = np.logspace(-3, math.log10(0.499 * fs), 4000)
    _, q = signal.freqz(qb, qa, worN=2 * np.pi * f / fs)
    s = 2j * np.pi * f
    gn_num, gn_den = _motor_on_spring(m.ratio, m.k_s, c.dob_j_m, c.dob_beta)
    gn = np.polyval(gn_num, s) / np.polyval(gn_den, s)
    u = c.dob_inertia_uncertainty
    worst, at = 0.0, 0.0
    for j in {c.dob_j_m * (1 - u), c.dob_j_m, c.dob_j_m * (1 + u)}:
        for beta in np.linspace(c.dob_beta_range[0], c.dob_beta_range[1], 9):
            g_num, g_den = _motor_on_spring(m.ratio, m.k_s, j, float(beta))
            g = np.polyval(g_num, s) / np.polyval(g_den, s)
            mag = np.abs((g / gn - 1.0) * q)  # eq. 14, 15
            k = int(np.argmax(mag))
            if mag[k] > worst:
                worst, at = float(mag[k]), float(f[k])
    return worst, at


@dataclass(slots=True)
class DobState:
    zq: array = field(default_factory=lambda: array("d"))  # Q on u - tau/N
    zv: array = field(default_factory=lambda: array("d"))  # Q (J s + beta) on omega_m
    zd: array = field(default_factory=lambda: array("d"))  # D term on the error
    integral: float = 0.0


class DobTorque:
    """Seed 002's torque-mode controller."""

    name = "dob_torque"

    def __init__(self, cfg: ControllerConfig) -> None:
        c, m = cfg.controller, cfg.model
        fs = cfg.loop.rate_hz
        self.ratio, self.inv_ratio, self.dt = m.ratio, 1.0 / m.ratio, cfg.dt
        self.kp, self.ki, self.kd = c.pid_kp, c.pid_ki, c.pid_kd
        self.tau_f = 1.0 / (2.0 * math.pi * c.derivative_filter_hz)
        num, den = q_filter(3, c.q_cutoff_hz)  # eq. 17
        self.q = Iir.bilinear(num, den, fs)
        self.qv = Iir.bilinear(np.polymul(num, [c.dob_j_m, c.dob_beta]).tolist(), den, fs)
        self.deriv = Iir.bilinear([1.0, 0.0], [self.tau_f, 1.0], fs)
        self._q_unit, self._qv_unit = self.q.memory(1.0), self.qv.memory(1.0)
        self._d_unit = self.deriv.memory(1.0)
        self.hinf, self.hinf_hz = dob_robustness(cfg)
        if not self.hinf < 1.0:
            raise ConfigError(f"controller.kind = 'dob_torque': ||Delta Q||_inf = "
                              f"{self.hinf:.3g} >= 1 at {self.hinf_hz:.3g} Hz for beta_M in "
                              f"{list(c.dob_beta_range)} (seed 002 eq. 15): the DOB loop is not "
                              "robustly stable; lower controller.q_cutoff_hz or move dob_beta")
        g_n = _motor_on_spring(m.ratio, m.k_s, c.dob_j_m, c.dob_beta)
        check_stable(self.name, discrete_stable(g_n, self.feedback_tf(), fs),
                     "of the outer PID on the nominal G_n")

    def feedback_tf(self) -> tuple[list[float], list[float]]:
        """The outer PID from torque error to i*tau_M (N times the paper's u)."""
        n, t = self.ratio, self.tau_f
        return ([n * (self.kp * t + self.kd), n * (self.kp + self.ki * t), n * self.ki],
                [t, 1.0, 0.0])

    def forward_tf(self) -> tuple[list[float], list[float]]:
        return self.feedback_tf()

    def init_state(self) -> DobState:
        return DobState(zq=self.q.memory(), zv=self.qv.memory(), zd=self.deriv.memory())

    def reset(self, s: DobState, inp: TorqueInput) -> None:
        rest_memory(s.zq, self._q_unit, inp.tau_m - inp.tau_meas * self.inv_ratio)
        rest_memory(s.zv, self._qv_unit, inp.omega_m)
        rest_memory(s.zd, self._d_unit, inp.tau_des - inp.tau_meas)
        s.integral = 0.0

    def update(self, s: DobState, inp: TorqueInput) -> float:
        d_hat = (self.qv.step(s.zv, inp.omega_m)
                 - self.q.step(s.zq, inp.tau_m - inp.tau_meas * self.inv_ratio))  # eq. 9, 17
        e = inp.tau_des - inp.tau_meas
        s.integral += e * self.dt
        u = (self.kp * e + self.ki * s.integral + self.kd * self.deriv.step(s.zd, e)
             - d_hat)
        return self.ratio * u
