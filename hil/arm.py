"""The seed 003 two-link arm as a discrete system x[n+1] = f(x[n], u[n]) at the HIL's rate.

Each joint is a seed 003 transmission unit, exactly as one joint of ``hil.plant.Plant`` (its
current loop, motor inertia on the transmission spring, eq. 3 friction and spring rate,
cogging, sensors incl. the pressure-sensed T_r): the unit's constants, twist, motor step and
sensors are that Plant's. The links are coupled (seed 003 eq. 4, block S):

    M_r(q) q'' + C_r(q, q') q' + G_r(q) = T_r + J_c^T F

with F the force of the human contact at a point of link 2 (an ISO/TS 15066 body region, free
or clamped) plus a known push at the end effector. Semi-implicit Euler at the joints' internal
rate. Per-joint truth is kept in each joint's ``PlantState`` (``tau_d`` = -(J^T F)_j, the eq.
2.3 sign the observers estimate); the arm's own truth is ``f_ext`` and ``p_e``.
"""

from __future__ import annotations

import math
import random
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from firmware_py import arm
from firmware_py.arm import ArmGeometry, Pair
from firmware_py.iso15066 import body_region
from firmware_py.tomlconf import require
from hil.params import PlantParams
from hil.plant import Plant, PlantInput, PlantState, Sensors, trapezoid


@dataclass(frozen=True)
class ArmContact:
    """A body part meeting the arm at ``fraction`` of link 2 (1: the end effector).

    ``free``: a mass m_H behind the region's spring and damper, moving along ``direction_deg``
    at ``speed`` from ``gap`` m short of the contact point at ``start_s``; ``clamped``: the body
    part is pinned against a fixed surface there (a fixed spring and damper); ``device``: a
    collision-test device, the region's spring with a damping pad."""

    kind: Literal["none", "free", "clamped", "device"] = "none"
    region: str = "hand_fingers"
    fraction: float = 1.0
    direction_deg: float = 0.0  # direction the body part moves and pushes in, from +x
    speed: float = 0.0  # m/s, free only
    gap: float = 0.0  # m between the body surface and the contact point at start_s
    zeta: float = 0.4
    pad_damping: float = 0.0  # N s/m of a device's pad; 0: 2 zeta sqrt(K m_H)
    start_s: float = 0.0
    end_s: float = 1.0e9

    def __post_init__(self) -> None:
        body_region(self.region)
        require(0 < self.fraction <= 1, "contact.fraction must be in (0, 1] of link 2")
        require(self.speed >= 0 and self.gap >= 0, "contact.speed and contact.gap must be >= 0")
        require(self.zeta >= 0 and self.pad_damping >= 0,
                "contact.zeta and contact.pad_damping must be >= 0")
        require(self.end_s > self.start_s, "contact.end_s must be after contact.start_s")


@dataclass(frozen=True)
class ArmPush:
    """A known force (N) on the end effector: ramp up, hold, ramp down."""

    fx: float = 0.0
    fy: float = 0.0
    start_s: float = 0.0
    hold_s: float = 0.0
    ramp_s: float = 0.1

    def __post_init__(self) -> None:
        require(self.hold_s >= 0 and self.ramp_s > 0, "push.hold_s must be >= 0 and "
                "push.ramp_s > 0")


@dataclass(frozen=True)
class ArmParams:
    """Both joints' units (their ``link`` tables are unused: the geometry holds the links),
    the true arm, its start pose (deg), the contact and the push."""

    joints: tuple[PlantParams, PlantParams] = (PlantParams(), PlantParams())
    geometry: ArmGeometry = field(default_factory=ArmGeometry)
    initial_deg: tuple[float, float] = (0.0, 0.0)
    contact: ArmContact = field(default_factory=ArmContact)
    push: ArmPush = field(default_factory=ArmPush)

    def __post_init__(self) -> None:
        require(len(self.joints) == 2, "an arm has two joints")
        sims = {(p.simulation.rate_hz, p.simulation.loop_hz) for p in self.joints}
        require(len(sims) == 1, "both joints must have the same simulation.rate_hz and loop_hz")


@dataclass(slots=True)
class ArmState:
    """All state of the arm; only ``ArmPlant.advance`` changes it (views store inputs)."""

    joints: tuple[PlantState, PlantState]
    t: float = 0.0
    tick: int = 0
    h: float = 0.0  # body surface along the contact direction, m
    v_h: float = 0.0
    body_placed: bool = False
    f_ext: Pair = (0.0, 0.0)  # N on the arm (contact plus push), last internal step
    p_e: Pair = (0.0, 0.0)  # end effector, m
    inputs: list[PlantInput] = field(default_factory=lambda: [PlantInput(), PlantInput()])
    traces: list[array | None] = field(default_factory=lambda: [None, None])


class JointView:
    """One joint of the arm with the interface of a single-joint Plant (for one HilDrive)."""

    def __init__(self, plant: ArmPlant, state: ArmState, j: int) -> None:
        self._arm, self._state, self.j = plant, state, j
        self.params = plant.params.joints[j]

    def initial_state(self) -> PlantState:
        return self._state.joints[self.j]

    def sense(self, x: PlantState, out: Sensors) -> None:
        self._arm.units[self.j].sense(x, out)

    def advance(self, x: PlantState, u: PlantInput, trace: array | None = None) -> None:
        """Store this joint's input; ``ArmPlant.advance_stored`` integrates the arm."""
        self._state.inputs[self.j] = u
        self._state.traces[self.j] = trace


class ArmPlant:
    """Constants of an ArmParams, the step and the sensors."""

    def __init__(self, params: ArmParams) -> None:
        self.params = params
        self.units = (Plant(params.joints[0]), Plant(params.joints[1]))
        u0 = self.units[0]
        self.dt, self.substeps, self.tick_dt = u0.dt, u0.substeps, u0.tick_dt
        c = params.contact
        region = body_region(c.region)
        self.k_h, self.m_h = region.k, region.m_h
        pad = c.pad_damping if (c.kind == "device" and c.pad_damping > 0) else 0.0
        self.c_h = pad or region.damping(c.zeta)
        self.s = c.fraction * params.geometry.l2
        a = math.radians(c.direction_deg)
        self.d = (math.cos(a), math.sin(a))

    def initial_state(self) -> ArmState:
        """At rest at ``initial_deg``, gravity carried by the transmission springs."""
        p = self.params
        q = (math.radians(p.initial_deg[0]), math.radians(p.initial_deg[1]))
        g = arm.gravity(p.geometry, q)
        joints = []
        for j, unit in enumerate(self.units):
            jp = unit.params
            x = PlantState(rng=random.Random(jp.simulation.seed))
            x.th_l = q[j]
            x.th_m = (q[j] + g[j] / jp.gearbox.k_s) * unit.ratio
            x.counts_m = math.floor(x.th_m * jp.motor.encoder_cpr / (2.0 * math.pi))
            x.tau_s = unit.twist_torque(x.th_m, 0.0, q[j], 0.0)
            joints.append(x)
        return ArmState(joints=(joints[0], joints[1]), p_e=arm.fk(p.geometry, q))

    def views(self, state: ArmState) -> tuple[JointView, JointView]:
        return (JointView(self, state, 0), JointView(self, state, 1))

    def sense(self, state: ArmState, j: int, out: Sensors) -> None:
        self.units[j].sense(state.joints[j], out)

    def advance_stored(self, state: ArmState) -> None:
        """Advance with the inputs the joint views stored."""
        self.advance(state, state.inputs, state.traces)

    def advance(self, state: ArmState, us: Sequence[PlantInput],
                trace: Sequence[array | None] | None = None) -> None:
        """Integrate one loop tick in place; ``trace[j]``, when given, receives joint j's true
        tau_d at every internal step."""
        p = self.params
        geo, co, pu = p.geometry, p.contact, p.push
        dt, s, (dx, dy) = self.dt, self.s, self.d
        u0, u1 = self.units
        x0, x1 = state.joints
        lims = (u0.params.motor.current_limit, u1.params.motor.current_limit)
        iq_ref = tuple(max(-lim, min(lim, u.iq_ref)) if u.torque_on else 0.0
                       for u, lim in zip(us, lims, strict=True))
        kt0, kt1 = u0.params.motor.kt, u1.params.motor.kt
        contact = co.kind != "none"
        push = pu.fx != 0.0 or pu.fy != 0.0
        q0, q1, w0, w1 = x0.th_l, x1.th_l, x0.w_l, x1.w_l
        h, v_h, t = state.h, state.v_h, state.t
        peak0 = peak1 = fpeak = 0.0
        touched = False
        fx = fy = tau_d0 = tau_d1 = tau_s0 = tau_s1 = 0.0
        tr0, tr1 = trace if trace is not None else (None, None)
        accel = geo.dynamics.acceleration
        twist0, twist1, step0, step1 = (u0.twist_torque, u1.twist_torque, u0.motor_step,
                                        u1.motor_step)
        alpha0, alpha1 = u0.iq_alpha, u1.iq_alpha
        for _ in range(self.substeps):
            x0.iq += (iq_ref[0] - x0.iq) * alpha0
            x1.iq += (iq_ref[1] - x1.iq) * alpha1
            tau_s0 = twist0(x0.th_m, x0.w_m, q0, w0)
            tau_s1 = twist1(x1.th_m, x1.w_m, q1, w1)
            # the body part through the ISO spring and damper, seed 000 section 3.2
            f = 0.0
            e0 = e1 = 0.0
            if contact and co.start_s <= t < co.end_s:
                pc = arm.point(geo, (q0, q1), s)
                jc = arm.jacobian(geo, (q0, q1), s)
                if not state.body_placed:
                    state.body_placed = True
                    h = dx * pc[0] + dy * pc[1] - co.gap
                    v_h = co.speed if co.kind == "free" else 0.0
                vc = (jc[0][0] * w0 + jc[0][1] * w1) * dx + (jc[1][0] * w0 + jc[1][1] * w1) * dy
                pen = h - (dx * pc[0] + dy * pc[1])
                if pen > 0.0:
                    f = max(self.k_h * pen + self.c_h * (v_h - vc), 0.0)
                if co.kind == "free":
                    v_h -= dt * f / self.m_h
                    h += dt * v_h
                e0, e1 = arm.transpose_times(jc, (f * dx, f * dy))
            fx, fy = f * dx, f * dy
            if push:
                k = trapezoid(t - pu.start_s, pu.ramp_s, pu.hold_s)
                if k:
                    je = arm.jacobian(geo, (q0, q1))
                    b0, b1 = arm.transpose_times(je, (k * pu.fx, k * pu.fy))
                    e0, e1 = e0 + b0, e1 + b1
                    fx, fy = fx + k * pu.fx, fy + k * pu.fy
            tau_d0, tau_d1 = -e0, -e1  # eq. 2.3 sign: opposes positive motion
            if f > fpeak:
                fpeak = f
            if f > 0.0:
                touched = True
            if abs(tau_d0) > abs(peak0):
                peak0 = tau_d0
            if abs(tau_d1) > abs(peak1):
                peak1 = tau_d1
            if tr0 is not None:
                tr0.append(tau_d0)
            if tr1 is not None:
                tr1.append(tau_d1)
            # the units' motor sides (seed 003 eq. 3, 4: M_m, D_m, K_m)
            x0.w_m = step0(x0.th_m, x0.w_m, kt0 * x0.iq, tau_s0)
            x1.w_m = step1(x1.th_m, x1.w_m, kt1 * x1.iq, tau_s1)
            x0.th_m += dt * x0.w_m
            x1.th_m += dt * x1.w_m
            # the links, seed 003 eq. 4: M_r q'' = T_r + J^T F - C_r q' - G_r
            a0, a1 = accel(q0, q1, w0, w1, tau_s0 + e0, tau_s1 + e1)
            w0 += dt * a0
            w1 += dt * a1
            q0 += dt * w0
            q1 += dt * w1
            t += dt
        x0.th_l, x1.th_l, x0.w_l, x1.w_l = q0, q1, w0, w1
        state.h, state.v_h = h, v_h
        state.tick += 1
        state.t = state.tick * self.tick_dt
        for x, tau_d, peak, tau_s in ((x0, tau_d0, peak0, tau_s0), (x1, tau_d1, peak1, tau_s1)):
            x.tick, x.t = state.tick, state.t
            x.tau_d, x.tau_d_peak, x.force_peak, x.contact = tau_d, peak, fpeak, touched
            x.tau_s = tau_s
        state.f_ext = (fx, fy)
        state.p_e = arm.fk(geo, (q0, q1))
