"""The drivetrain as a discrete system x[n+1] = f(x[n], u[n]) at the HIL's internal rate.

Double inertia with gearbox twist and backlash (seed 000 eq. 2.2 to 2.4), Karnopp stick-slip
with Stribeck friction (seed 002 eq. 16), first-order current loop, gravity, and a human body
part or collision-test device behind the ISO spring (seed 000 section 3.2). Semi-implicit
(symplectic) Euler at ``simulation.rate_hz``; ``tests/test_plant.py`` shows it is stable for the
stiffest contact in the ISO table.
"""

from __future__ import annotations

import math
import random
from array import array
from dataclasses import dataclass, field

from firmware_py.iso15066 import body_region
from hil.params import PlantParams

TWO_PI = 2.0 * math.pi
SIX_STEP_A = (1.0, 1.0, 0.0, -1.0, -1.0, 0.0)  # phase A of a 120-degree six-step drive


@dataclass(slots=True)
class PlantInput:
    """What drives the plant during one loop tick."""

    iq_ref: float = 0.0  # A, from the drive's set point
    torque_on: bool = False  # the drive's power stage is enabled
    load_torque: float = 0.0  # N m at the link from the HIL's load actuator (characterisation)
    hold_output: bool = False  # the output is held fixed (backlash test)


@dataclass(slots=True)
class PlantState:
    """All state of the plant; only ``advance`` changes it."""

    t: float = 0.0
    tick: int = 0
    th_m: float = 0.0
    w_m: float = 0.0
    th_l: float = 0.0
    w_l: float = 0.0
    iq: float = 0.0
    x_h: float = 0.0  # body part surface position along the contact arc, m
    v_h: float = 0.0
    body_placed: bool = False
    counts_m: int = 0  # motor encoder counts at the last tick
    # Outputs of the last tick (truth, at the internal rate)
    tau_d: float = 0.0
    tau_d_peak: float = 0.0
    force_peak: float = 0.0
    contact: bool = False
    tau_s: float = 0.0
    rng: random.Random = field(default_factory=random.Random)


@dataclass(slots=True)
class Sensors:
    """What the drive measures at a tick."""

    motor_angle: float = 0.0  # rad, quantised
    motor_speed: float = 0.0  # rad/s, from counts over the tick
    iq: float = 0.0  # A, noisy and quantised
    load_angle: float = 0.0  # rad, quantised
    phase_current: float = 0.0  # A, phase A, noisy and quantised
    sensor_torque: float = float("nan")  # N m, series torque sensor; nan without one


class Plant:
    """Precomputed constants of a PlantParams, with the step and the sensor model."""

    def __init__(self, params: PlantParams) -> None:
        self.params = params
        m, g, c, sim = params.motor, params.gearbox, params.contact, params.simulation
        self.ratio = g.ratio
        self.dt = 1.0 / sim.rate_hz
        self.substeps = sim.substeps
        self.tick_dt = 1.0 / sim.loop_hz
        self.iq_alpha = 1.0 - math.exp(-TWO_PI * m.current_bandwidth_hz * self.dt)
        region = body_region(c.region)
        self.k_h = region.k
        self.m_h = region.m_h
        pad = c.pad_damping if (c.kind == "device" and c.pad_damping > 0) else 0.0
        self.c_h = pad or region.damping(c.zeta)
        self.side = 1.0 if c.side == "above" else -1.0
        tab = m.cogging_table
        self.cog_table = (*tab, tab[0]) if tab else ()  # closed for interpolation
        self.cog_scale = len(tab) * m.cogging_periods / TWO_PI  # table index per motor rad
        self.th_start = math.radians(sim.initial_deg)
        self._cog_sine = (m.cogging_amplitude, m.cogging_periods)
        self.cogging_on = bool(m.cogging_amplitude or self.cog_table)
        # the inner loop's constants, unpacked once (the steps below run 10x per tick)
        fr = g.friction
        self._twist = (g.ratio, 0.5 * g.backlash, g.k_s, g.c_s)
        self._motor = (1.0 / g.ratio, fr.mesh_loss_forward, fr.mesh_loss_backward, fr.coulomb,
                       fr.stiction, fr.viscous, 1.0 / fr.stribeck_speed, fr.quadratic,
                       fr.spring_rate, fr.theta_0, self.dt / m.j_m)

    def cogging(self, th_m: float) -> float:
        """Cogging torque at the motor: the sinusoid plus the table (seed 003 section III-A)."""
        amp, periods = self._cog_sine
        tau = amp * math.sin(periods * th_m) if amp else 0.0
        if self.cog_table:
            u = (th_m * self.cog_scale) % (len(self.cog_table) - 1)
            k = int(u)
            tau += self.cog_table[k] + (u - k) * (self.cog_table[k + 1] - self.cog_table[k])
        return tau

    def subject_torque(self, t: float, th_l: float, w_l: float) -> float:
        """The subject's torque moving the output along its intended sine (seed 002)."""
        sb = self.params.subject
        if not sb.moving or t < sb.start_s:
            return 0.0
        ph = TWO_PI * sb.frequency_hz * (t - sb.start_s)
        a = math.radians(sb.amplitude_deg)
        ref = self.th_start + a * math.sin(ph)
        return sb.stiffness * (ref - th_l) + sb.damping * (a * TWO_PI * sb.frequency_hz
                                                           * math.cos(ph) - w_l)

    def initial_state(self) -> PlantState:
        """The plant at rest at ``simulation.initial_deg``, with gravity taken by the twist."""
        p = self.params
        x = PlantState(rng=random.Random(p.simulation.seed))
        th = math.radians(p.simulation.initial_deg)
        x.th_l = th
        # the twist already carries gravity (eq. 2.4 at rest), the motor is held by stiction
        twist = p.gravity_torque(th) / p.gearbox.k_s
        twist += math.copysign(0.5 * p.gearbox.backlash, twist) if twist else 0.0
        x.th_m = (th + twist) * self.ratio
        x.counts_m = math.floor(x.th_m * p.motor.encoder_cpr / TWO_PI)
        return x

    def push_torque(self, t: float) -> float:
        """The person's trapezoidal push profile at time t."""
        pu = self.params.push
        if pu.torque == 0.0:
            return 0.0
        return pu.torque * trapezoid(t - pu.start_s, pu.ramp_s, pu.hold_s)

    def twist_torque(self, th_m: float, w_m: float, th_l: float, w_l: float) -> float:
        """Transmitted torque of the gearbox twist with its backlash dead zone (seed 000
        eq. 2.4; seed 003's transmission spring k_m with no backlash)."""
        ratio, half_bl, ks, cs = self._twist
        tw = th_m / ratio - th_l
        if tw > half_bl:
            return ks * (tw - half_bl) + cs * (w_m / ratio - w_l)
        if tw < -half_bl:
            return ks * (tw + half_bl) + cs * (w_m / ratio - w_l)
        return 0.0

    def motor_step(self, th_m: float, w_m: float, tau_m: float, tau_s: float) -> float:
        """One internal step of the motor side: the new motor speed, with
        Karnopp stick-slip (seed 000 eq. 2.2, seed 002 eq. 16), cogging and the seed 003 eq. 3
        quadratic viscosity and spring rate; ``tau_s`` is the transmitted (twist) torque."""
        inv_ratio, l_fwd, l_bwd, coul, stic, visc, inv_ws, quad, spring, th_0, dt_jm = \
            self._motor
        tau_trans = tau_s * inv_ratio
        loss = l_fwd if tau_s * w_m > 0.0 else l_bwd
        if loss:
            a = loss * abs(tau_trans)
            coul, stic = coul + a, stic + a
        tau_net = tau_m - tau_trans
        if self.cogging_on:
            tau_net -= self.cogging(th_m)
        if spring:  # the transmission's spring rate, seed 003 eq. 3
            tau_net -= spring * (th_m - th_0)
        if w_m == 0.0:
            tau_fr = tau_net if abs(tau_net) <= stic else math.copysign(stic, tau_net)
            return dt_jm * (tau_net - tau_fr)
        r = w_m * inv_ws
        level = coul + (stic - coul) * math.exp(-r * r)
        tau_fr = visc * w_m + (level if w_m > 0.0 else -level)
        if quad:  # c_v |w| w, seed 003 eq. 3
            tau_fr += quad * abs(w_m) * w_m
        w_new = w_m + dt_jm * (tau_net - tau_fr)
        if w_new * w_m < 0.0:  # friction cannot reverse the motion: stick this step
            return 0.0
        return w_new

    def advance(self, x: PlantState, u: PlantInput, trace: array | None = None) -> None:
        """Integrate one loop tick (``substeps`` internal steps) in place.

        ``trace``, when given, receives the true tau_d at every internal step."""
        p = self.params
        mo, lk, co = p.motor, p.link, p.contact
        dt = self.dt
        jl = lk.j_l + p.subject.j_s
        subject = p.subject.moving
        mgl, g_off = lk.mass * lk.gravity * lk.com, lk.gravity_offset
        iq_ref = max(-mo.current_limit, min(mo.current_limit, u.iq_ref)) if u.torque_on else 0.0
        lever, side = co.lever, self.side
        contact_kind = co.kind
        th_m, w_m, th_l, w_l, iq = x.th_m, x.w_m, x.th_l, x.w_l, x.iq
        x_h, v_h, t = x.x_h, x.v_h, x.t
        peak = 0.0
        fpeak = 0.0
        touched = False
        tau_d = tau_s = 0.0
        twist, motor_step, iq_alpha = self.twist_torque, self.motor_step, self.iq_alpha
        for _ in range(self.substeps):
            iq += (iq_ref - iq) * iq_alpha
            tau_m = mo.kt * iq
            tau_s = twist(th_m, w_m, th_l, w_l)
            # human contact through the ISO spring and damper, seed 000 section 3.2
            f = 0.0
            if contact_kind != "none" and co.start_s <= t < co.end_s:
                if not x.body_placed:
                    x.body_placed = True
                    x_h = lever * math.radians(co.surface_deg)
                    v_h = -side * co.speed
                pen = side * (lever * th_l - x_h)
                if pen > 0.0:
                    f = self.k_h * pen + self.c_h * side * (lever * w_l - v_h)
                    f = max(f, 0.0)
                if contact_kind == "free":
                    v_h += dt * side * f / self.m_h
                    x_h += dt * v_h
            tau_d = side * f * lever + self.push_torque(t) - u.load_torque
            if subject:
                tau_d -= self.subject_torque(t, th_l, w_l)
            if f > fpeak:
                fpeak = f
            if f > 0.0:
                touched = True
            if abs(tau_d) > abs(peak):
                peak = tau_d
            if trace is not None:
                trace.append(tau_d)
            w_m = motor_step(th_m, w_m, tau_m, tau_s)
            th_m += dt * w_m
            # link side, seed 000 eq. 2.3
            if u.hold_output:
                w_l = 0.0
            else:
                w_l += dt * (tau_s - tau_d - mgl * math.cos(th_l + g_off)) / jl
                th_l += dt * w_l
            t += dt
        x.th_m, x.w_m, x.th_l, x.w_l, x.iq = th_m, w_m, th_l, w_l, iq
        x.x_h, x.v_h = x_h, v_h
        x.tick += 1
        x.t = x.tick * self.tick_dt
        x.tau_d, x.tau_d_peak, x.force_peak, x.contact = tau_d, peak, fpeak, touched
        x.tau_s = tau_s

    def sense(self, x: PlantState, out: Sensors) -> None:
        """Sample the drive's sensors at the current tick into ``out`` (advances x.counts_m)."""
        mo, lk = self.params.motor, self.params.link
        counts = math.floor(x.th_m * mo.encoder_cpr / TWO_PI)
        out.motor_angle = counts * TWO_PI / mo.encoder_cpr
        out.motor_speed = (counts - x.counts_m) * TWO_PI / mo.encoder_cpr / self.tick_dt
        x.counts_m = counts
        noise = x.rng.gauss(0.0, mo.current_noise_rms) if mo.current_noise_rms else 0.0
        out.iq = _quantise(x.iq + noise, mo.current_lsb)
        lcounts = math.floor(x.th_l * lk.load_encoder_cpr / TWO_PI)
        out.load_angle = lcounts * TWO_PI / lk.load_encoder_cpr
        theta_e = (mo.pole_pairs * x.th_m) % TWO_PI
        sector = min(5, int(theta_e / (math.pi / 3.0)))
        noise = x.rng.gauss(0.0, mo.current_noise_rms) if mo.current_noise_rms else 0.0
        out.phase_current = _quantise(SIX_STEP_A[sector] * x.iq + noise, mo.current_lsb)
        ts = self.params.torque_sensor
        if ts.present:  # series sensor reads the twist torque, seed 001 section 2
            noise = x.rng.gauss(0.0, ts.noise_rms) if ts.noise_rms else 0.0
            out.sensor_torque = _quantise(x.tau_s + noise, ts.lsb)


def trapezoid(s: float, ramp: float, hold: float) -> float:
    """A unit trapezoid at time s from its start: ramp up, hold, ramp down, then 0."""
    if s <= 0.0 or s >= 2.0 * ramp + hold:
        return 0.0
    if s < ramp:
        return s / ramp
    if s < ramp + hold:
        return 1.0
    return (2.0 * ramp + hold - s) / ramp


def _quantise(value: float, lsb: float) -> float:
    return round(value / lsb) * lsb if lsb > 0.0 else value
