"""Joint-torque loops under the step's position impedance (seeds 001 to 003).

A torque loop is built once from the configuration (gain design and every stability check
happen there; a failed check is a ConfigError with the numbers) and then updated in place every
tick with the torque demand and the measured torque. It returns the motor torque demand
reflected to the link, i*tau_M (N m). ``[controller] kind = "impedance"`` (the default) builds
no loop: the step runs its sensorless impedance law unchanged.

Every loop also exposes its linear law for ``jointsense analyze``, continuous (num, den):
``feedback_tf()`` on the measured torque and ``forward_tf()`` on the demand, so that
i*tau_M = F(s) T_des - C(s) T_meas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError


@dataclass(slots=True)
class TorqueInput:
    """What a torque loop sees at a tick (physical units, link side unless stated)."""

    tau_des: float = 0.0  # N m, torque demand
    tau_meas: float = 0.0  # N m, sensed (sensor) or computed (spring) torque
    tau_m: float = 0.0  # N m at the motor, applied (K_t * measured i_q)
    omega_m: float = 0.0  # rad/s at the motor
    tau_f: float = 0.0  # N m at the motor, friction and spring-rate model (seed 003 eq. 3)


class TorqueLoop(Protocol):
    """The interface every torque loop implements."""

    name: str

    def init_state(self) -> Any:
        """A fresh state (loop at rest)."""
        ...

    def reset(self, s: Any, inp: TorqueInput) -> None:
        """Bring ``s`` to rest at the present measurement, in place (when the loop starts)."""
        ...

    def update(self, s: Any, inp: TorqueInput) -> float:
        """Advance ``s`` in place by one tick; returns i*tau_M demand (N m at the link)."""
        ...


def rest_memory(z: Any, unit: Any, x0: float) -> None:
    """Overwrite filter memory ``z`` with its steady state under a constant input x0, from the
    unit-input memory ``unit`` (``Iir.memory(1.0)``), without allocating."""
    for k in range(len(z)):
        z[k] = unit[k] * x0


def loop_dead_time(cfg: ControllerConfig) -> float:
    """Dead time of the loop, s: the set point acts one tick after its feedback, plus half a
    tick of zero-order hold, plus the configured measurement delay."""
    return 1.5 * cfg.dt + cfg.controller.sensor_delay_s


def two_mass(cfg: ControllerConfig) -> dict[str, float]:
    """Open loop from i*tau_M to the series-spring torque, damping neglected (seed 001 eq. 6
    to 9): the gain k0 and frequency f0 with the link free and fixed."""
    m = cfg.model
    jm_r = m.ratio**2 * m.j_m  # motor inertia reflected to the link
    w_free = math.sqrt(m.k_s * (1.0 / m.j_l + 1.0 / jm_r))
    w_fixed = math.sqrt(m.k_s / jm_r)
    return {"k0_free": 1.0 / (1.0 + jm_r / m.j_l), "k0_fixed": 1.0,
            "f0_free_hz": w_free / (2 * math.pi), "f0_fixed_hz": w_fixed / (2 * math.pi)}


def discrete_stable(plant: tuple[list[float], list[float]],
                    ctrl: tuple[list[float], list[float]], fs: float, delay: int = 1) -> float:
    """Largest closed-loop pole radius of ctrl(z) * z^-delay * P_zoh(z) in unity feedback
    (stable when < 1): the plant by zero-order hold, the controller by the bilinear transform."""
    from scipy import signal  # a design-time import: the step never needs it

    pb, pa, _ = signal.cont2discrete((plant[0], plant[1]), 1.0 / fs, method="zoh")
    cb, ca = signal.bilinear(ctrl[0], ctrl[1], fs=fs)
    pb = np.trim_zeros(np.atleast_1d(np.squeeze(pb)), "f")
    num = np.polymul(cb, pb)
    den = np.polymul(np.polymul(ca, pa), np.r_[1.0, np.zeros(delay)])
    n = max(len(num), len(den))
    char = np.pad(den, (n - len(den), 0)) + np.pad(num, (n - len(num), 0))
    return float(max(abs(np.roots(char)))) if len(char) > 1 else 0.0


def check_stable(name: str, radius: float, what: str) -> None:
    """Refuse a loop whose discrete closed loop is not stable."""
    if not radius < 1.0:
        raise ConfigError(f"controller.kind = '{name}': the closed loop {what} is unstable at "
                          f"the loop rate (pole radius {radius:.3f} >= 1): lower the gains")


SENSORLESS = ("impedance", "opspace")  # laws that close no loop on a measured joint torque


def refuse_opspace(cfg: ControllerConfig) -> None:
    """A single joint's step cannot run the arm's operational-space law."""
    if cfg.controller.kind == "opspace":
        raise ConfigError("controller.kind = 'opspace' is the arm's controller (2 or more "
                          "[[axis]] tables); one joint's step cannot run it")


def make_torque_loop(cfg: ControllerConfig) -> TorqueLoop | None:
    """The loop named by ``cfg.controller.kind``, or None for the impedance controller."""
    kind = cfg.controller.kind
    if kind == "impedance":
        return None
    refuse_opspace(cfg)
    from firmware_py.controllers import dob_torque, filtered_pid, joint_torque

    kinds: dict[str, Any] = {"joint_torque_pd": joint_torque.JointTorquePd,
                             "joint_torque_i": joint_torque.JointTorqueI,
                             "dob_torque": dob_torque.DobTorque,
                             "filtered_pid": filtered_pid.FilteredPid}
    return kinds[kind](cfg)


def sensors_missing(cfg: ControllerConfig, torque_sensor: bool, load_encoder: bool) -> str:
    """Why the configured controller cannot run on a drive with these sensors ('' if it can)."""
    c = cfg.controller
    if c.kind in SENSORLESS:
        return ""
    if c.torque_source == "sensor" and not torque_sensor:
        return (f"controller.kind = '{c.kind}' needs a torque sensor (SensorTorque frames) "
                "and this plant has none")
    if c.torque_source == "spring" and not load_encoder:
        return (f"controller.kind = '{c.kind}' with torque_source = 'spring' needs the load "
                "encoder and this plant has none")
    return ""


def series_spring_tf(cfg: ControllerConfig, fixed: bool) -> tuple[list[float], list[float]]:
    """Plant from i*tau_M to the series-spring torque (seed 001 eq. 6 to 9, with the twist
    damping c_s kept): link fixed, or link free of any load."""
    m = cfg.model
    jm_r = m.ratio**2 * m.j_m
    num = [m.c_s / jm_r, m.k_s / jm_r]
    inv = 1.0 / jm_r if fixed else 1.0 / jm_r + 1.0 / m.j_l
    return num, [1.0, m.c_s * inv, m.k_s * inv]
