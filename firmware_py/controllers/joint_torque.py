"""Joint torque feedback from a series torque sensor (seed 001).

PD (lead) law, eq. 11:      i tau_M = T_des - K_p (T_s - T_des) - K_v T_s'
I (lag) law, eq. 19:        i tau_M = T_des - K_I integral(T_s - T_des) dt

T_s' comes from a first-order-filtered derivative, s / (tau_f s + 1) with
tau_f = 1 / (2 pi ``derivative_filter_hz``), by the bilinear transform. The closed-loop
frequency f_c is w0 sqrt(1 + k0 K_p) / 2 pi for the PD law (eq. 15, link free and fixed; the
larger is checked) and K_I / 2 pi for the I law (its disturbance-rejection band, section 2.8).
At configuration the section 2.6 limits are checked and a violation refuses, with the numbers:
sampling >= 5 f_c, loop dead time < 1 / (3 f_c), first unmodelled resonance >= 3 f_c; and the
discrete closed loop (zero-order hold, one tick of delay) must be stable, link free and fixed.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

from firmware_py.config import ControllerConfig
from firmware_py.controllers import (
    TorqueInput,
    check_stable,
    discrete_stable,
    loop_dead_time,
    rest_memory,
    series_spring_tf,
    two_mass,
)
from firmware_py.errors import ConfigError
from firmware_py.observers.iir import Iir


def section_2_6(cfg: ControllerConfig, f_c: float) -> list[tuple[str, float, float, bool]]:
    """The seed 001 section 2.6 rules as (name, value, limit, passed)."""
    c = cfg.controller
    dead = loop_dead_time(cfg)
    return [
        ("sampling_hz >= 5 f_c", cfg.loop.rate_hz, 5.0 * f_c, cfg.loop.rate_hz >= 5.0 * f_c),
        ("dead_time_s < 1/(3 f_c)", dead, 1.0 / (3.0 * f_c), dead < 1.0 / (3.0 * f_c)),
        ("first_resonance_hz >= 3 f_c", c.first_resonance_hz, 3.0 * f_c,
         c.first_resonance_hz >= 3.0 * f_c),
    ]


def _refuse_failed_rules(cfg: ControllerConfig, f_c: float) -> None:
    for name, value, limit, ok in section_2_6(cfg, f_c):
        if not ok:
            raise ConfigError(f"controller.kind = '{cfg.controller.kind}' fails seed 001 "
                              f"section 2.6 at f_c = {f_c:.4g} Hz: {name} "
                              f"(value {value:.4g}, limit {limit:.4g})")


def _check_free_and_fixed(name: str, cfg: ControllerConfig,
                          ctrl: tuple[list[float], list[float]]) -> None:
    for fixed in (False, True):
        r = discrete_stable(series_spring_tf(cfg, fixed), ctrl, cfg.loop.rate_hz)
        check_stable(name, r, "with the link " + ("fixed" if fixed else "free"))


@dataclass(slots=True)
class PdState:
    zd: array = field(default_factory=lambda: array("d"))  # derivative filter memory


class JointTorquePd:
    """Lead law, seed 001 eq. 11."""

    name = "joint_torque_pd"

    def __init__(self, cfg: ControllerConfig) -> None:
        c = cfg.controller
        self.kp, self.kv = c.kp, c.kv
        self.tau_f = 1.0 / (2.0 * math.pi * c.derivative_filter_hz)
        self.deriv = Iir.bilinear([1.0, 0.0], [self.tau_f, 1.0], cfg.loop.rate_hz)
        self._d_unit = self.deriv.memory(1.0)
        tm = two_mass(cfg)
        w_free = 2 * math.pi * tm["f0_free_hz"] * math.sqrt(1.0 + tm["k0_free"] * c.kp)
        w_fixed = 2 * math.pi * tm["f0_fixed_hz"] * math.sqrt(1.0 + c.kp)
        self.f_c = max(w_free, w_fixed) / (2 * math.pi)  # eq. 15
        _refuse_failed_rules(cfg, self.f_c)
        _check_free_and_fixed(self.name, cfg, self.feedback_tf())

    def feedback_tf(self) -> tuple[list[float], list[float]]:
        """C(s) on the measured torque: K_p + K_v s / (tau_f s + 1)."""
        return [self.kp * self.tau_f + self.kv, self.kp], [self.tau_f, 1.0]

    def forward_tf(self) -> tuple[list[float], list[float]]:
        """Gain on the demand: 1 + K_p."""
        return [1.0 + self.kp], [1.0]

    def init_state(self) -> PdState:
        return PdState(zd=self.deriv.memory())

    def reset(self, s: PdState, inp: TorqueInput) -> None:
        rest_memory(s.zd, self._d_unit, inp.tau_meas)

    def update(self, s: PdState, inp: TorqueInput) -> float:
        d = self.deriv.step(s.zd, inp.tau_meas)
        return inp.tau_des - self.kp * (inp.tau_meas - inp.tau_des) - self.kv * d  # eq. 11


@dataclass(slots=True)
class IState:
    integral: float = 0.0  # N m s


class JointTorqueI:
    """Lag law, seed 001 eq. 19."""

    name = "joint_torque_i"

    def __init__(self, cfg: ControllerConfig) -> None:
        c = cfg.controller
        self.ki, self.dt = c.ki, cfg.dt
        self.f_c = c.ki / (2.0 * math.pi)  # disturbance rejected below K_I / 2 pi
        _refuse_failed_rules(cfg, self.f_c)
        _check_free_and_fixed(self.name, cfg, self.feedback_tf())

    def feedback_tf(self) -> tuple[list[float], list[float]]:
        """C(s) on the measured torque: K_I / s."""
        return [self.ki], [1.0, 0.0]

    def forward_tf(self) -> tuple[list[float], list[float]]:
        """On the demand: 1 + K_I / s."""
        return [1.0, self.ki], [1.0, 0.0]

    def init_state(self) -> IState:
        return IState()

    def reset(self, s: IState, inp: TorqueInput) -> None:
        s.integral = 0.0

    def update(self, s: IState, inp: TorqueInput) -> float:
        s.integral += (inp.tau_meas - inp.tau_des) * self.dt
        return inp.tau_des - self.ki * s.integral  # eq. 19
