"""The arm's generalized-momentum observer: each joint's external torque from the coupled
links' model (De Luca and Mattone 2005; De Luca et al. 2006, eq. 1 to 4).

With p = M_r(q) q' the links' momentum, p' = T_r + C_r^T q' - G_r + tau_ext (seed 003 eq. 4),
so in the eq. 2.3 sign (tau_d = -tau_ext), through the Q filter of ``lpf_dob``::

    tau_d hat = Q (T_r + C_r^T q' - G_r) - Q s p

(with a first-order Q this is De Luca's r = K_O (p - integral(tau + C^T q' - G + r) dt)). A
joint whose unit senses its transmitted torque T_r (``sensor_torque``) is observed on the link
side, so the motor's friction and inertia stay out; its link speed is theta_m' / N less the
twist rate z' = T_r' / k_s (seed 003 eq. 5), and M_r z' = (M_r z)' - M_r' z, whose first part
of Q s p is Q s^2 k_f / (s + k_f) applied to M_r z. A joint without the sensor takes
T_r = N (tau_m - tau_f) and adds its motor's momentum N J_M theta_m' to p (a rigid
transmission). Unlike one ``lpf_dob`` per joint, which takes the diagonal of M_r as a constant
J, the links' coupling is in the model.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from firmware_py import arm
from firmware_py.arm import ArmGeometry, Pair
from firmware_py.config import ControllerConfig
from firmware_py.fxmath import sat
from firmware_py.observers.iir import Iir
from firmware_py.observers.lpf_dob import TAU_D_BOUND, q_filter, times_s


@dataclass(slots=True)
class ArmMomentumInput:
    """What the observer sees at a tick, per joint (N m and rad/s at the motor, T_r at the
    link; ``sensor_torque`` is ignored on a joint built without the sensor)."""

    q: Pair = (0.0, 0.0)  # joint angles, rad
    omega_m: Pair = (0.0, 0.0)  # motor speeds, rad/s
    tau_m: Pair = (0.0, 0.0)  # applied motor torques
    tau_f: Pair = (0.0, 0.0)  # friction estimates at the motor
    sensor_torque: Pair = (0.0, 0.0)  # transmitted torques T_r, N m


@dataclass(slots=True)
class ArmMomentumState:
    zq: list[array] = field(default_factory=list)  # Q memories, per joint
    zp: list[array] = field(default_factory=list)  # Q s memories
    zt: list[array] = field(default_factory=list)  # Q s^2 k_f / (s + k_f) memories


class ArmMomentumObserver:
    """Constants (the nominal arm, each axis's unit, Q from the first axis's ``[observer]``)
    and the per-tick update."""

    def __init__(self, geo: ArmGeometry, axes: Sequence[ControllerConfig],
                 sensed: tuple[bool, bool], twist_filter: float) -> None:
        self.geo = geo
        self.sensed = sensed
        self.ratio = tuple(a.model.ratio for a in axes)
        self.inv_ks = tuple(1.0 / a.model.k_s for a in axes)
        # N J_M on a joint without the sensor (its motor's momentum is in p), else 0
        self.motor_j = tuple(0.0 if sn else a.model.ratio * a.model.j_m
                             for a, sn in zip(axes, sensed, strict=True))
        ob, fs = axes[0].observer, axes[0].loop.rate_hz
        num, den = q_filter(ob.q_order, ob.bandwidth_hz)
        self.q = Iir.bilinear(num, den, fs)
        self.qs = Iir.bilinear(times_s(num, 1), den, fs)
        self.qt = Iir.bilinear(list(np.polymul(times_s(num, 2), [twist_filter])),
                               list(np.polymul(den, [1.0, twist_filter])), fs)

    def _signals(self, inp: ArmMomentumInput) -> tuple[Pair, Pair, Pair]:
        """(T_r + C^T q' - G_r, p less its twist part, M_r T_r / k_s) per joint."""
        geo, n, sensed = self.geo, self.ratio, self.sensed
        w = (inp.omega_m[0] / n[0], inp.omega_m[1] / n[1])
        m = arm.mass_matrix(geo, inp.q)
        ct = arm.coriolis_transpose(geo, inp.q, w)
        g = arm.gravity(geo, inp.q)
        t0 = inp.sensor_torque[0] if sensed[0] else n[0] * (inp.tau_m[0] - inp.tau_f[0])
        t1 = inp.sensor_torque[1] if sensed[1] else n[1] * (inp.tau_m[1] - inp.tau_f[1])
        p0 = m[0][0] * w[0] + m[0][1] * w[1] + self.motor_j[0] * inp.omega_m[0]
        p1 = m[1][0] * w[0] + m[1][1] * w[1] + self.motor_j[1] * inp.omega_m[1]
        z0 = inp.sensor_torque[0] * self.inv_ks[0] if sensed[0] else 0.0
        z1 = inp.sensor_torque[1] * self.inv_ks[1] if sensed[1] else 0.0
        # p = M_r (w - z') = M_r w + M_r' z - (M_r z)': the last part goes through Q s^2
        md = arm.mass_matrix_rate(geo, inp.q, w)
        p0 += md[0][0] * z0 + md[0][1] * z1
        p1 += md[1][0] * z0 + md[1][1] * z1
        tw = (m[0][0] * z0 + m[0][1] * z1, m[1][0] * z0 + m[1][1] * z1)
        return (t0 + ct[0] - g[0], t1 + ct[1] - g[1]), (p0, p1), tw

    def init_state(self, inp: ArmMomentumInput) -> ArmMomentumState:
        """At rest at this measurement."""
        u, p, tw = self._signals(inp)
        return ArmMomentumState(zq=[self.q.memory(u[0]), self.q.memory(u[1])],
                                zp=[self.qs.memory(p[0]), self.qs.memory(p[1])],
                                zt=[self.qt.memory(tw[0]), self.qt.memory(tw[1])])

    def update(self, s: ArmMomentumState, inp: ArmMomentumInput) -> Pair:
        """Advance ``s`` by one tick; tau_d hat of both joints (N m, eq. 2.3 sign)."""
        u, p, tw = self._signals(inp)
        q, qs, qt = self.q, self.qs, self.qt
        h0 = q.step(s.zq[0], u[0]) - qs.step(s.zp[0], p[0]) + qt.step(s.zt[0], tw[0])
        h1 = q.step(s.zq[1], u[1]) - qs.step(s.zp[1], p[1]) + qt.step(s.zt[1], tw[1])
        return (sat(h0, -TAU_D_BOUND, TAU_D_BOUND), sat(h1, -TAU_D_BOUND, TAU_D_BOUND))
