"""Operational-space compliance of the two-link arm with gravity compensation (seed 003 eq. 19).

    T_s = G_r(theta) - J^T(theta) F_s,   F_s = K_e (P_e - P_0) + D_e J theta'

K_e, D_e symmetric positive definite (eq. 20; refused otherwise), P_0 the Cartesian reference
shaped from the set point (a speed profile to the goal under ``max_accel``, topping out at
``speed_fraction`` of the ISO/TS 15066 limit of the configured body regions,
``firmware_py.safety``); an arm measured over 1.02 x that limit gets P_0 = P_e + K_e^-1 D_e
v_ref, so F_s = D_e (J theta' - v_ref) brakes it, and over 1.5 x faults. theta' from the joint
angle (or, ``speed_source = "motor"``, the motor angle) through the high-pass of eq. 21. Each
joint's T_s goes through that axis's torque loop when its ``[controller]`` names one (seed
003's filtered PID, eq. 13, 14), else it is commanded as current with the axis's friction
feedforward (eq. 3). Each axis's observer estimates its joint's external torque for collision
detection; the Cartesian force F_hat = J^-T tau_hat, with tau_hat from the links'
generalized-momentum observer (``firmware_py.observers.arm_momentum``), is solved by damped
least squares near the stretched-arm singularity. A collision on any joint stops the reference
for every axis; a fault on any axis, or a non-finite value anywhere, is a safe stop of every
axis (FAULT, i_q = 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from firmware_py import arm
from firmware_py.arm import ArmGeometry, Pair
from firmware_py.config import ControllerConfig
from firmware_py.controllers import TorqueInput, make_torque_loop
from firmware_py.controllers.filtered_pid import FilteredPid
from firmware_py.friction import motor_feedforward
from firmware_py.fxmath import sat
from firmware_py.modes import (
    DISABLED,
    ENABLED,
    FAULT,
    FAULT_DRIVE,
    FAULT_OVERSPEED,
    FAULT_OVERTRAVEL,
    FAULT_TORQUE,
    RUNNING,
    advance_mode,
)
from firmware_py.observers import ObserverInput, make_observer, resolved_kind
from firmware_py.observers.arm_momentum import ArmMomentumInput, ArmMomentumObserver
from firmware_py.observers.iir import Iir
from firmware_py.safety import live_speed_limit
from firmware_py.step import REACTIONS, TAPER_S, Command, Feedback
from firmware_py.tomlconf import from_mapping, require

INF = math.inf
FLOAT = REACTIONS.index("float")
STOP = REACTIONS.index("stop_hold")
REACH_MARGIN = 0.01  # m: the reference stays this far inside the reachable annulus
LINEAR_ZONE = 1e-3  # m: the reference's speed to the goal is proportional within this of it
LINK_KF = 50.0  # rad/s: eq. 21 on the joint encoders for the links' speed (the seed's k_f)


def _spd(name: str, m: tuple[tuple[float, ...], ...], unit: str) -> tuple[Pair, Pair]:
    """A 2x2 symmetric positive definite matrix, or a ConfigError naming the eigenvalue."""
    require(len(m) == 2 and all(len(r) == 2 for r in m), f"opspace.{name} must be a 2x2 matrix")
    a, b, c, d = m[0][0], m[0][1], m[1][0], m[1][1]
    require(abs(b - c) <= 1e-9 * max(abs(a), abs(d), 1.0),
            f"opspace.{name} must be symmetric (got {b:g} and {c:g} off the diagonal)")
    r = math.hypot(0.5 * (a - d), b)
    low = 0.5 * (a + d) - r
    require(low > 0, f"opspace.{name} must be positive definite: it has the eigenvalue "
            f"{low:g} {unit} (eq. 20)")
    return (a, b), (b, d)


@dataclass(frozen=True)
class OpSpaceConfig:
    """The ``[opspace]`` table: gains of eq. 19, the DLS damping, the nominal arm."""

    k_e: tuple[tuple[float, ...], ...] = ((300.0, 0.0), (0.0, 300.0))  # N/m
    d_e: tuple[tuple[float, ...], ...] = ((15.0, 0.0), (0.0, 15.0))  # N s/m
    dls_damping: float = 0.01  # m, lambda of J^-T by damped least squares
    speed_filter: float = 50.0  # rad/s, k_f of eq. 21 (the seed's setting)
    # theta' of eq. 19 from the joint angle (the seed) or the motor angle, collocated with the
    # units' torque (their transmission mode then cannot draw energy from D_e)
    speed_source: Literal["joint", "motor"] = "joint"
    max_accel: float = 1.0  # m/s^2 of the Cartesian reference
    speed_fraction: float = 0.995  # of the ISO speed limit, the reference's top speed
    geometry: ArmGeometry = field(default_factory=ArmGeometry)

    def __post_init__(self) -> None:
        object.__setattr__(self, "k_e", _spd("k_e", self.k_e, "N/m"))
        object.__setattr__(self, "d_e", _spd("d_e", self.d_e, "N s/m"))
        require(0 < self.dls_damping <= 0.1, "opspace.dls_damping must be in (0, 0.1] m")
        require(0 < self.speed_filter <= 2000, "opspace.speed_filter must be in (0, 2000] rad/s")
        require(0 < self.max_accel <= 50, "opspace.max_accel must be in (0, 50] m/s^2")
        require(0 < self.speed_fraction <= 1, "opspace.speed_fraction must be in (0, 1] of the "
                "ISO speed limit")

    @classmethod
    def from_table(cls, table: dict[str, Any]) -> OpSpaceConfig:
        """Parse the raw ``[opspace]`` table (unknown keys and bad types are ConfigErrors)."""
        return from_mapping(cls, table, "opspace")


def reach(geo: ArmGeometry) -> Pair:
    """(r_min, r_max): the distances from the base that the reference may take, REACH_MARGIN
    inside the annulus the two links reach."""
    return abs(geo.l1 - geo.l2) + REACH_MARGIN, geo.l1 + geo.l2 - REACH_MARGIN


def dls_force(jac: arm.Mat2, tau: Pair, lam: float, sm: float) -> Pair:
    """F = J^-T tau by damped least squares, (J J^T + l^2 I) F = J tau, with the damping
    l^2 = lam^2 - sigma_min^2 only inside sigma_min < lam (the exact inverse outside), so the
    gain |F| / |tau| never exceeds 1 / lam (Nakamura and Hanafusa 1986; Chiaverini 1997)."""
    l2 = lam * lam - sm * sm if sm < lam else 0.0
    a = jac[0][0] ** 2 + jac[0][1] ** 2 + l2
    b = jac[0][0] * jac[1][0] + jac[0][1] * jac[1][1]
    d = jac[1][0] ** 2 + jac[1][1] ** 2 + l2
    if a * d - b * b <= 0.0:  # J = 0: no force is observable
        return (0.0, 0.0)
    return arm.solve2(((a, b), (b, d)), arm.times(jac, tau))


class ArmSystem(Protocol):
    """What ArmController needs of ``firmware_py.config.SystemConfig``."""

    axes: tuple[ControllerConfig, ...]
    opspace: dict[str, Any]


@dataclass(slots=True)
class CartesianSetpoint:
    """What the user asks of the arm: an end-effector position (m) and its velocity (m/s)."""

    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    enable: bool = False
    run: bool = False
    clear_fault: bool = False


@dataclass(slots=True)
class ArmControllerState:
    """All state of the arm controller; only ``ArmController.step`` changes it."""

    mode: int = DISABLED
    ticks: int = 0
    fault: int = 0  # the union of every axis's fault bits
    collision: bool = False
    reaction: int = 0
    reaction_ticks: int = 0
    enabled_ticks: int = 0
    ready: bool = False  # observers and filters initialised at a finite measurement
    p: Pair = (math.nan, math.nan)  # end-effector position, m
    p_ref: Pair = (math.nan, math.nan)  # P_0 of eq. 19
    v_ref: Pair = (0.0, 0.0)
    f_hat: Pair = (0.0, 0.0)  # external force on the end effector, N
    tau_hat: Pair = (0.0, 0.0)  # the momentum observer's tau_d hat per joint, N m
    sigma_min: float = math.nan  # smallest singular value of J, m
    dls_active: bool = False
    speed: float = 0.0  # end-effector speed |J theta'|, m/s
    obs: list[Any] = field(default_factory=list)
    momentum: Any = None  # ArmMomentumState
    tl: list[Any] = field(default_factory=list)
    tl_running: bool = False
    vf: list[Any] = field(default_factory=list)  # eq. 21 filter memories


class ArmController:
    """Constants of an arm configuration (every axis's config and ``[opspace]``), and the step."""

    def __init__(self, system: ArmSystem) -> None:
        axes = tuple(system.axes)
        require(len(axes) == 2, f"controller.kind = 'opspace' drives a two-link arm: "
                f"{len(axes)} axes configured")
        self.axes = axes
        self.cfg = OpSpaceConfig.from_table(dict(system.opspace))
        self.geo = self.cfg.geometry
        rates = {a.loop.rate_hz for a in axes}
        require(len(rates) == 1, "every axis of the arm must run at the same loop.rate_hz")
        self.dt = axes[0].dt
        self.ke, self.de = self.cfg.k_e, self.cfg.d_e
        c0 = arm.solve2(self.ke, (self.de[0][0], self.de[1][0]))
        c1 = arm.solve2(self.ke, (self.de[0][1], self.de[1][1]))
        self.lead = ((c0[0], c1[0]), (c0[1], c1[1]))  # K_e^-1 D_e: the lag at a steady speed
        self.observers = tuple(make_observer(a) for a in axes)
        self.feedforward = tuple(motor_feedforward(a) for a in axes)
        self.loops = tuple(None if a.controller.kind == "opspace" else make_torque_loop(a)
                           for a in axes)
        self.thresholds = tuple(
            max(a.collision.threshold, a.collision.floors.get(resolved_kind(a), o.detection_floor))
            for a, o in zip(axes, self.observers, strict=True))
        kf = self.cfg.speed_filter
        fs = axes[0].loop.rate_hz
        self.vfilter = Iir.bilinear([kf, 0.0], [1.0, kf], fs)  # eq. 21
        self.lfilter = Iir.bilinear([LINK_KF, 0.0], [1.0, LINK_KF], fs)
        self.motor_speed = self.cfg.speed_source == "motor"
        # ISO/TS 15066 speed of the contact point (m/s): each axis's live link limit at its
        # contact radius; the lowest binds
        self.v_lim = min(live_speed_limit(a) * a.safety.contact_radius for a in axes)
        self.v_max = self.cfg.speed_fraction * self.v_lim  # the governor acts at 1.02 x
        self.supervisor_speed = 1.02 * self.v_lim
        self.a_max = self.cfg.max_accel
        self.track_w = math.sqrt(self.a_max / LINEAR_ZONE)  # where k d meets sqrt(a_max d)
        self.r_min, self.r_max = reach(self.geo)
        self.pos_lim = tuple((math.radians(a.limits.position_min_deg) - math.radians(5.0),
                              math.radians(a.limits.position_max_deg) + math.radians(5.0))
                             for a in axes)
        self.warmup_ticks = round(0.1 * axes[0].loop.rate_hz)
        self.release_ticks = round(axes[0].collision.release_s * axes[0].loop.rate_hz)
        self.reaction_code = REACTIONS.index(axes[0].collision.reaction)
        self.momentum = ArmMomentumObserver(self.geo, axes, (self.loops[0] is not None,
                                                             self.loops[1] is not None), kf)
        self._inp = ObserverInput()  # scratch, fully overwritten before use
        self._minp = ArmMomentumInput()
        self._tin = TorqueInput()

    def initial_state(self) -> ArmControllerState:
        x = ArmControllerState()
        x.tl = [lp.init_state() if lp is not None else None for lp in self.loops]
        return x

    def _safe_stop(self, x: ArmControllerState, bits: int, cmds: Sequence[Command]) -> None:
        """Every axis FAULT with i_q = 0; filters restart at the next finite measurement."""
        x.fault |= bits
        x.mode = FAULT
        x.ready = False
        x.tl_running = False
        x.ticks += 1
        for c in cmds:
            c.iq_ref, c.mode, c.fault, c.saturated = 0.0, FAULT, x.fault, False
            c.collision = x.collision

    def step(self, x: ArmControllerState, fbs: Sequence[Feedback], sp: CartesianSetpoint,
             cmds: Sequence[Command]) -> None:
        """One tick over both axes: overwrite ``x`` and every ``cmds[j]`` in place."""
        f0, f1 = fbs[0], fbs[1]
        a0, a1 = self.axes
        # a non-finite measurement anywhere is a safe stop (and never enters a filter)
        finite = True
        for fb, a, lp in ((f0, a0, self.loops[0]), (f1, a1, self.loops[1])):
            if not (-INF < fb.motor_angle < INF and -INF < fb.motor_speed < INF
                    and -INF < fb.iq < INF):
                finite = False
            if a.loop.use_load_encoder and not -INF < fb.load_angle < INF:
                finite = False
            if lp is not None and not -INF < fb.sensor_torque < INF:
                finite = False
        if not finite or not (-INF < sp.x < INF and -INF < sp.y < INF
                              and -INF < sp.vx < INF and -INF < sp.vy < INF):
            self._safe_stop(x, FAULT_DRIVE if not finite else FAULT_TORQUE, cmds)
            return
        q0 = self._joint_angle(f0, a0, self.loops[0] is not None)
        q1 = self._joint_angle(f1, a1, self.loops[1] is not None)
        q = (q0, q1)
        m0, m1 = f0.motor_angle / a0.model.ratio, f1.motor_angle / a1.model.ratio
        s0, s1 = (m0, m1) if self.motor_speed else q
        # the links' angles for their speed: eq. 5 on a unit that senses T_r (its motor encoder
        # resolves what a 4096-count joint encoder quantises into a false overspeed)
        e0 = m0 - f0.sensor_torque / a0.model.k_s if self.loops[0] is not None else q0
        e1 = m1 - f1.sensor_torque / a1.model.k_s if self.loops[1] is not None else q1
        lf, vf = self.lfilter, self.vfilter
        if not x.ready:
            x.vf = [lf.memory(e0), lf.memory(e1), vf.memory(s0), vf.memory(s1)]
        # eq. 21: the links' speed (ISO supervision, collision), and theta' of the law
        dq = (lf.step(x.vf[0], e0), lf.step(x.vf[1], e1))
        dl = (vf.step(x.vf[2], s0), vf.step(x.vf[3], s1))
        geo = self.geo
        p = arm.fk(geo, q)
        jac = arm.jacobian(geo, q)
        v_link = arm.times(jac, dq)
        speed = math.hypot(v_link[0], v_link[1])
        v = arm.times(jac, dl)
        g = arm.gravity(geo, q)

        # per-joint observers: tau_d hat in the eq. 2.3 sign (opposing positive motion)
        inp = self._inp
        taus_m = (a0.model.kt * f0.iq, a1.model.kt * f1.iq)
        taus_f = (self.feedforward[0].torque(f0.motor_angle, f0.motor_speed),
                  self.feedforward[1].torque(f1.motor_angle, f1.motor_speed))
        if not x.ready:
            x.obs = []
        hats = [0.0, 0.0]
        for j, fb, a in ((0, f0, a0), (1, f1, a1)):
            inp.tau_m, inp.theta_m, inp.omega_m = taus_m[j], fb.motor_angle, fb.motor_speed
            inp.theta_l = fb.load_angle if a.loop.use_load_encoder else math.nan
            inp.tau_f, inp.tau_g = taus_f[j], g[j]
            if not x.ready:
                x.obs.append(self.observers[j].init_state(inp))
            hats[j] = self.observers[j].update(x.obs[j], inp)
        # the links' coupling in the model: the generalized-momentum observer, for F_hat
        mi = self._minp
        mi.q, mi.omega_m, mi.tau_m, mi.tau_f = q, (f0.motor_speed, f1.motor_speed), taus_m, taus_f
        mi.sensor_torque = (f0.sensor_torque, f1.sensor_torque)
        if not x.ready:
            x.momentum = self.momentum.init_state(mi)
        tau_hat = self.momentum.update(x.momentum, mi)
        x.ready = True

        # state machine over the arm: a fault on one axis is a fault of every axis
        faults = 0
        for j, fb in ((0, f0), (1, f1)):
            if fb.drive_fault:
                faults |= FAULT_DRIVE
            lo, hi = self.pos_lim[j]
            if not lo <= q[j] <= hi:
                faults |= FAULT_OVERTRAVEL
        if speed > 1.5 * self.v_lim:
            faults |= FAULT_OVERSPEED
        if advance_mode(x, sp, f0.drive_fault or f1.drive_fault, faults):
            x.p_ref, x.v_ref = p, (0.0, 0.0)
        active = x.mode == ENABLED or x.mode == RUNNING

        # collision on any joint: the observer's threshold, raised with the joint speed
        x.enabled_ticks = x.enabled_ticks + 1 if active else 0
        over = under = False
        for j, a in ((0, a0), (1, a1)):
            thr = self.thresholds[j] + a.collision.speed_gain * abs(dq[j])
            over = over or abs(hats[j]) > thr
            under = under or abs(hats[j]) >= self.thresholds[j] - a.collision.hysteresis
        was = x.collision
        if x.enabled_ticks <= self.warmup_ticks:
            x.collision = False
        elif over:
            x.collision = True
        elif not under:
            x.collision = False
        if active:
            if x.collision and not was and x.reaction == 0 and self.reaction_code:
                # float: K_e off; every other reaction stops the reference where it is
                x.reaction = FLOAT if self.reaction_code == FLOAT else STOP
                x.reaction_ticks, x.v_ref = 0, (0.0, 0.0)
            elif x.reaction:
                x.reaction_ticks += 1
                if not x.collision and x.reaction_ticks >= self.release_ticks:
                    x.reaction = 0
                    if self.reaction_code == FLOAT:
                        x.p_ref, x.v_ref = p, (0.0, 0.0)

        # Cartesian reference: a speed profile to the goal under the speed and acceleration
        # limits
        speed_limited = False
        if active:
            if x.reaction == 0:
                gx, gy, ux, uy = (sp.x, sp.y, sp.vx, sp.vy) if x.mode == RUNNING else \
                    (x.p_ref[0], x.p_ref[1], 0.0, 0.0)
                r = math.hypot(gx, gy)
                if r > self.r_max or r < self.r_min:  # keep the goal reachable
                    k = sat(r, self.r_min, self.r_max) / r if r > 0 else 0.0
                    gx, gy = (gx * k, gy * k) if r > 0 else (self.r_min, 0.0)
                # toward the goal at the speed from which half of a_max stops there (linear
                # within LINEAR_ZONE of it), plus the set point's own velocity
                rx, ry = gx - x.p_ref[0], gy - x.p_ref[1]
                d = math.hypot(rx, ry)
                k = min(self.v_max, math.sqrt(self.a_max * d), self.track_w * d) / d \
                    if d > 0.0 else 0.0
                kv = 4.0 * self.track_w  # the speed loop: critically damped with k
                ax = kv * (ux + k * rx - x.v_ref[0])
                ay = kv * (uy + k * ry - x.v_ref[1])
                an = math.hypot(ax, ay)
                if an > self.a_max:
                    ax, ay = ax * self.a_max / an, ay * self.a_max / an
                vx, vy = x.v_ref
                vn = math.hypot(vx, vy)
                if ax * vx + ay * vy > 0.0:  # taper into the speed limit (two ticks of delay)
                    room = max(self.v_max - vn, 0.0) / TAPER_S
                    an = math.hypot(ax, ay)
                    if an > room:
                        ax, ay = ax * room / an, ay * room / an
                vx, vy = vx + ax * self.dt, vy + ay * self.dt
                vn = math.hypot(vx, vy)
                if vn > self.v_max:
                    vx, vy = vx * self.v_max / vn, vy * self.v_max / vn
                x.v_ref = (vx, vy)
                x.p_ref = (x.p_ref[0] + vx * self.dt, x.p_ref[1] + vy * self.dt)
            if speed > self.supervisor_speed:
                # governor: P_0 = P_e + K_e^-1 D_e v_ref, so F_s = D_e (J theta' - v_ref) brakes
                # the excess while the arm keeps the shaped speed (P_0 = P_e stopped the arm, the
                # lag rebuilt and the arm surged again: a 4 Hz limit cycle)
                speed_limited = True
                (l00, l01), (l10, l11) = self.lead
                vx, vy = x.v_ref
                x.p_ref = (p[0] + l00 * vx + l01 * vy, p[1] + l10 * vx + l11 * vy)

        # eq. 19: T_s = G_r - J^T (K_e (P_e - P_0) + D_e J theta')
        ke, de = self.ke, self.de
        ex, ey = (p[0] - x.p_ref[0], p[1] - x.p_ref[1]) if x.reaction != FLOAT else (0.0, 0.0)
        fs = (ke[0][0] * ex + ke[0][1] * ey + de[0][0] * v[0] + de[0][1] * v[1],
              ke[1][0] * ex + ke[1][1] * ey + de[1][0] * v[0] + de[1][1] * v[1])
        jt = arm.transpose_times(jac, fs)
        t_s = (g[0] - jt[0], g[1] - jt[1])

        sm = arm.sigma_min(jac)
        f_hat = dls_force(jac, (-tau_hat[0], -tau_hat[1]), self.cfg.dls_damping, sm)

        if not all(-INF < val < INF for val in (*t_s, *f_hat, *p, *x.p_ref)):
            self._safe_stop(x, FAULT_TORQUE, cmds)
            return

        # each joint: its torque loop on T_s, or T_s as current with the friction feedforward
        tin = self._tin
        starting = active and not x.tl_running
        for j, fb, a, cmd in ((0, f0, a0, cmds[0]), (1, f1, a1, cmds[1])):
            lp = self.loops[j]
            m = a.model
            tau_des = tau_meas = math.nan
            iq = 0.0
            if lp is not None:
                tau_des, tau_meas = t_s[j], fb.sensor_torque
                tin.tau_des, tin.tau_meas, tin.tau_m = tau_des, tau_meas, taus_m[j]
                tin.omega_m, tin.tau_f = fb.motor_speed, taus_f[j]
                if active:
                    if starting:  # the loop starts holding the torque transmitted now
                        lp.reset(x.tl[j], tin)
                        if isinstance(lp, FilteredPid):
                            lp.start_at(x.tl[j], tau_meas - m.ratio * taus_f[j])
                    iq = lp.update(x.tl[j], tin) / (m.ratio * m.kt)
            elif active:
                iq = (t_s[j] + m.ratio * taus_f[j]) / (m.ratio * m.kt)
            lim = a.limits.current
            iq_sat = sat(iq, -lim, lim)
            if not -INF < iq_sat < INF:
                self._safe_stop(x, FAULT_TORQUE, cmds)
                return
            cmd.iq_ref = iq_sat
            cmd.mode = x.mode
            cmd.tau_d_hat = hats[j]
            cmd.tau_m = taus_m[j]
            cmd.theta_l, cmd.omega_l = q[j], dq[j]
            cmd.ref_pos = cmd.ref_vel = cmd.ref_acc = cmd.position_error = math.nan
            cmd.tau_ff_fric, cmd.tau_ff_grav = taus_f[j], g[j]
            cmd.tau_des, cmd.tau_meas = tau_des, tau_meas
            cmd.collision = x.collision
            cmd.speed_limited = speed_limited
            cmd.saturated = iq_sat != iq
            cmd.reaction = x.reaction
            cmd.fault = x.fault
        x.tl_running = active
        x.ticks += 1
        x.p, x.f_hat, x.tau_hat, x.sigma_min, x.speed = p, f_hat, tau_hat, sm, speed
        x.dls_active = sm < self.cfg.dls_damping

    @staticmethod
    def _joint_angle(fb: Feedback, a: ControllerConfig, sensed: bool) -> float:
        """The joint angle theta_r: the joint encoder, else the motor angle less the twist of
        the sensed transmitted torque, theta_m - T_r / k_m (seed 003 eq. 5)."""
        if a.loop.use_load_encoder:
            return fb.load_angle
        theta = fb.motor_angle / a.model.ratio
        return theta - fb.sensor_torque / a.model.k_s if sensed else theta

