"""The controller step: x[n+1], command = f(x[n], feedback[n], setpoint[n]; config).

moteus-style split: ``Feedback`` (drive status in), ``Setpoint`` (what the user asks),
``Command`` (what goes to the drive, with the internal signals for logging) and
``ControllerState``. ``Controller`` holds only constants derived once from the configuration;
``step`` overwrites caller-owned ``state`` and ``cmd`` in place, reads no clock, does no I/O and
builds no containers, so the same step runs in the HIL, in the tests and in the real loop.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from firmware_py.config import ControllerConfig
from firmware_py.controllers import TorqueInput, make_torque_loop, refuse_opspace
from firmware_py.friction import motor_feedforward
from firmware_py.fxmath import CosTable, sat, sign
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
from firmware_py.observers.backlash import BacklashTorque
from firmware_py.observers.phase_current import PhaseCurrentTorque
from firmware_py.safety import live_speed_limit, stall_channel

INF = math.inf
TAPER_S = 0.02  # s, time constant of the approach to the speed limit
REACTIONS = ("none", "compliant", "float", "stop_hold", "retract")
RETRACT = REACTIONS.index("retract")
TURN_TICKS = 5  # ticks a retract heads into the estimate's push before it turns
STALL_MIN_SPEED = 0.1  # rad/s of reference speed below which a stall is not judged
# the longest gap in the feedback (drive ticks) the observers are advanced through (the
# loop's default feedback timeout faults at 5)
BRIDGE_TICKS = 32


@dataclass(slots=True)
class Feedback:
    """Decoded drive feedback of one tick (physical units)."""

    tick: int = 0
    motor_angle: float = 0.0  # rad
    motor_speed: float = 0.0  # rad/s
    iq: float = 0.0  # A
    load_angle: float = math.nan  # rad, nan without a load encoder
    phase_current: float = 0.0  # A
    sensor_torque: float = math.nan  # N m, series torque sensor, nan without one
    drive_fault: bool = False
    gap: int = 1  # drive ticks since the last feedback stepped (more than 1 after lost ticks)


@dataclass(slots=True)
class Setpoint:
    """What the user asks for."""

    position: float = 0.0  # rad at the link
    enable: bool = False
    run: bool = False
    clear_fault: bool = False


@dataclass(slots=True)
class Command:
    """The set point for the drive plus the step's internal signals."""

    iq_ref: float = 0.0
    mode: int = DISABLED
    tau_d_hat: float = 0.0  # N m at the link
    tau_m: float = 0.0  # N m at the motor, from current
    theta_l: float = 0.0
    omega_l: float = 0.0
    ref_pos: float = 0.0
    ref_vel: float = 0.0
    ref_acc: float = 0.0
    tau_ff_fric: float = 0.0  # N m at the motor
    tau_ff_grav: float = 0.0  # N m at the link
    tau_des: float = math.nan  # N m, a torque loop's demand (nan under impedance control)
    tau_meas: float = math.nan  # N m, the torque that loop measures
    position_error: float = 0.0
    threshold: float = 0.0  # N m at the link: this tick's collision threshold on |tau_d_hat|
    collision: bool = False
    speed_limited: bool = False
    saturated: bool = False
    reaction: int = 0
    fault: int = 0


@dataclass(slots=True)
class ControllerState:
    """All state of the controller; only ``Controller.step`` changes it."""

    mode: int = DISABLED
    ticks: int = 0
    ref_pos: float = 0.0
    ref_vel: float = 0.0
    goal: float = 0.0  # where the reference is heading
    held_setpoint: float = math.nan  # set point ignored after a release until it changes
    collision: bool = False
    reaction: int = 0
    reaction_ticks: int = 0
    against_ticks: int = 0  # consecutive ticks a retract has headed into the estimate's push
    fault: int = 0
    acc_hold: float = 0.0  # |reference acceleration|, peak-held with a 50 ms decay
    enabled_ticks: int = 0  # ticks since enable; detection waits for the observer to settle
    obs: Any = None
    obs_ready: bool = False
    last: ObserverInput = field(default_factory=ObserverInput)  # the last tick's input
    phase: Any = None  # single-phase torque estimator state, when configured
    bl: Any = None  # backlash add-on state, when configured
    tl: Any = None  # torque-loop state, when configured
    tl_out: float = 0.0  # the torque loop's i*tau_M demand, N m at the link
    tl_running: bool = False
    theta_l_prev: float = math.nan  # load encoder angle of the last tick (stall detection)


class Controller:
    """Constants of one configuration, and the step."""

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        m = cfg.model
        self.dt = cfg.dt
        self.ratio = m.ratio
        self.j = m.j
        self.kt = m.kt
        self.mgl, self.gravity_offset = m.gravity_gain, m.gravity_offset
        self.cos = CosTable()
        self.feedforward = motor_feedforward(cfg)
        self.friction = self.feedforward.friction
        self.observer = make_observer(cfg)
        self.phase = PhaseCurrentTorque(cfg) if cfg.observer.phase_current_n > 0 else None
        self.backlash = BacklashTorque(cfg) if cfg.observer.backlash_addon else None
        floor = cfg.collision.floors.get(resolved_kind(cfg), self.observer.detection_floor)
        self.threshold = max(cfg.collision.threshold, floor)
        self.acc_decay = math.exp(-self.dt / 0.05)
        self.dead_zone = cfg.friction.dead_zone
        self.inv_dead_zone = 1.0 / cfg.friction.dead_zone if cfg.friction.dead_zone > 0 else 0.0
        self.stiction_link = self.ratio * self.friction.stiction if cfg.friction.enabled else 0.0
        self.gains = cfg.impedance.gains(self.j)
        imp = cfg.impedance
        soft = type(imp)(type=1, a_d=cfg.collision.compliant_a_d, r_d=imp.r_d, zeta_d=imp.zeta_d)
        self.soft_gains = soft.gains(self.j)
        self.speed_limit = live_speed_limit(cfg)  # rad/s at the link, ISO/TS 15066
        # shape just under the limit; the supervisor, a backstop, allows a little more
        self.v_max = min(cfg.trajectory.max_speed, 0.995 * self.speed_limit)
        self.supervisor_speed = 1.02 * self.speed_limit
        self.a_max = cfg.trajectory.max_accel
        self.shaper_w = 2.0 * self.a_max / self.v_max  # rad/s, linear region of the shaper
        self.pos_min = math.radians(cfg.limits.position_min_deg)
        self.pos_max = math.radians(cfg.limits.position_max_deg)
        self.overtravel = math.radians(5.0)
        self.warmup_ticks = round(0.1 * cfg.loop.rate_hz)
        self.release_ticks = round(cfg.collision.release_s * cfg.loop.rate_hz)
        self.retract = math.radians(cfg.collision.retract_deg)
        self.reaction_code = REACTIONS.index(cfg.collision.reaction)
        self.use_load_encoder = cfg.loop.use_load_encoder
        # where a body part can be pinned, a link stalled against its moving reference is a
        # collision too (load encoder only): it shows a clamp within a tick of contact
        self.stall_fraction = cfg.collision.stall_fraction if stall_channel(cfg) else 0.0
        self._inp = ObserverInput()  # scratch, fully overwritten every tick before use
        self._mid = ObserverInput()  # scratch: a lost tick's input, interpolated
        # the law is chosen once here: None is the sensorless impedance law below
        self.torque_loop = make_torque_loop(cfg)
        ctl = cfg.controller
        self.zero_torque = ctl.zero_torque
        self.spring_source = ctl.torque_source == "spring"
        self.k_s = m.k_s
        self.j_l = m.j_l
        self._tin = TorqueInput()  # scratch, fully overwritten every tick before use

    def initial_state(self) -> ControllerState:
        x = ControllerState()
        if self.torque_loop is not None:
            x.tl = self.torque_loop.init_state()
        return x

    def step(self, x: ControllerState, fb: Feedback, sp: Setpoint, cmd: Command) -> None:
        """One tick: overwrite ``x`` with the next state and ``cmd`` with the command."""
        ratio = self.ratio
        theta_m = fb.motor_angle
        if self.use_load_encoder and fb.load_angle == fb.load_angle:
            theta_l = fb.load_angle
        else:
            theta_l = theta_m / ratio
        omega_m = fb.motor_speed
        omega_l = omega_m / ratio
        if self.phase is None:
            tau_m = self.kt * fb.iq  # applied torque from measured current
        else:  # from one phase current, seed 000 eq. 2.25, 2.26
            if x.phase is None:
                x.phase = self.phase.init_state(self.kt * fb.iq)
            tau_m = self.phase.update(x.phase, fb.phase_current, fb.iq)
        # friction, the seed 003 eq. 3 spring rate and the cogging T_c, fed forward
        tau_f = self.feedforward.torque(theta_m, omega_m)
        tau_g = self.mgl * self.cos(theta_l + self.gravity_offset)  # seed 000 eq. 2.3

        inp = self._inp
        inp.tau_m, inp.theta_m, inp.omega_m = tau_m, theta_m, omega_m
        inp.theta_l = fb.load_angle if self.use_load_encoder else math.nan
        inp.tau_f, inp.tau_g = tau_f, tau_g
        gap = fb.gap if fb.gap > 1 else 1
        if gap > BRIDGE_TICKS:  # restarted at this measurement, detection waiting as at enable
            x.obs_ready = False
            x.enabled_ticks = 0
        if not x.obs_ready:
            x.obs = self.observer.init_state(inp)
            x.bl = self.backlash.init_state(inp) if self.backlash is not None else None
            x.obs_ready = True
        elif gap > 1:
            self._bridge(x, inp, gap)
        tau_d_hat = self.observer.update(x.obs, inp)
        if self.backlash is not None:  # seed 000 eq. 2.16 add-on
            tau_d_hat += self.backlash.update(x.bl, inp)
        x.last.copy_from(inp)

        # state machine (firmware_py.modes): disabled -> enabled -> running; faults latch
        faults = FAULT_DRIVE if fb.drive_fault else 0
        if theta_l < self.pos_min - self.overtravel or theta_l > self.pos_max + self.overtravel:
            faults |= FAULT_OVERTRAVEL
        if abs(omega_l) > 1.5 * self.speed_limit:
            faults |= FAULT_OVERSPEED
        if advance_mode(x, sp, fb.drive_fault, faults):
            x.ref_pos, x.ref_vel, x.goal = theta_l, 0.0, theta_l

        # collision detection: threshold with hysteresis, raised with speed, with the recent
        # reference acceleration (inertia error) and, while moving, with the friction that the
        # feedforward's dead zone leaves out (up to the breakaway torque at the link)
        col = self.cfg.collision
        thr = self.threshold + col.speed_gain * abs(omega_l) + col.accel_gain * x.acc_hold
        if omega_m != 0.0 or x.ref_vel != 0.0:
            covered = sat((abs(omega_m) - self.dead_zone) * self.inv_dead_zone, 0.0, 1.0)
            thr += self.stiction_link * (1.0 - covered)
        stalled = False
        if self.stall_fraction > 0.0:
            v = x.ref_vel  # the link moves at less than (1 - fraction) of its reference speed
            w_load = (theta_l - x.theta_l_prev) / (gap * self.dt)  # nan on the first tick
            stalled = abs(v) > STALL_MIN_SPEED and \
                (v - w_load) * sign(v) > self.stall_fraction * abs(v)
        x.theta_l_prev = theta_l
        was = x.collision
        x.enabled_ticks = x.enabled_ticks + 1 if x.mode == ENABLED or x.mode == RUNNING else 0
        if x.enabled_ticks <= self.warmup_ticks:
            x.collision = False
        elif abs(tau_d_hat) > thr or stalled:
            x.collision = True
        elif abs(tau_d_hat) < self.threshold - col.hysteresis:
            x.collision = False
        # the side the disturbance pushes from: a stall opposes the reference's motion
        # (tau_d > 0 opposes positive motion, eq. 2.3); the estimate may not show it yet
        push = sign(x.ref_vel) if stalled and abs(tau_d_hat) <= thr else sign(tau_d_hat)
        if x.mode >= ENABLED and x.mode != FAULT:
            # a retract heading into the side the estimate, over the threshold, pushes from
            # for TURN_TICKS (a false trigger's retract meeting the body; the estimate's
            # ringing after the retract's own kick is shorter) starts again, away from it; a
            # stall alone does not turn it (a clamp holds the link whichever way it retracts)
            heading = sign(x.goal - theta_l) if x.reaction == RETRACT else 0.0
            against = abs(tau_d_hat) > thr and sign(tau_d_hat) == heading != 0.0
            x.against_ticks = x.against_ticks + 1 if against else 0
            if x.collision and self.reaction_code and (
                    (not was and x.reaction == 0) or x.against_ticks >= TURN_TICKS):
                x.against_ticks = 0
                x.reaction = self.reaction_code
                x.reaction_ticks = 0
                x.ref_vel = 0.0
                x.ref_pos = theta_l
                x.goal = theta_l - push * self.retract if x.reaction == RETRACT else theta_l
            elif x.reaction:
                x.reaction_ticks += 1
                if not x.collision and x.reaction_ticks >= self.release_ticks:
                    x.reaction = 0
                    x.ref_pos, x.ref_vel = theta_l, 0.0
                    x.goal = theta_l
                    x.held_setpoint = math.nan if self.cfg.collision.resume else sp.position

        # reference shaping (speed- and acceleration-limited), then the ISO speed supervisor
        if x.mode == RUNNING and x.reaction == 0 and sp.position != x.held_setpoint:
            x.goal = sat(sp.position, self.pos_min, self.pos_max)  # a new set point resumes
            x.held_setpoint = math.nan
        speed_limited = False
        if x.mode >= ENABLED and x.mode != FAULT:
            hold_only = x.reaction in (1, 2, 3)
            if hold_only:
                ref_acc = -x.ref_vel / self.dt
                x.ref_vel = 0.0
            else:
                # critically damped tracker with acceleration and speed saturation (a design
                # choice, no seed's equation), its speed under the seed 000 eq. 3.1 limit
                w = self.shaper_w
                acc = w * w * (x.goal - x.ref_pos) - 2.0 * w * x.ref_vel
                acc = sat(acc, -self.a_max, self.a_max)
                # taper the acceleration into the speed limit, so that the two ticks of
                # actuation delay leave no overshoot above it
                if acc * x.ref_vel > 0.0:
                    room = (self.v_max - abs(x.ref_vel)) / TAPER_S
                    acc = sat(acc, -room, room)
                vel = sat(x.ref_vel + acc * self.dt, -self.v_max, self.v_max)
                ref_acc = (vel - x.ref_vel) / self.dt
                x.ref_vel = vel
                x.ref_pos += vel * self.dt
            x.acc_hold = max(abs(ref_acc), x.acc_hold * self.acc_decay)
            if abs(omega_l) > self.supervisor_speed:  # backstop: pull the reference back
                speed_limited = True
                x.ref_pos = theta_l
                x.ref_vel = sign(omega_l) * self.v_max * self.speed_limit / abs(omega_l)
                ref_acc = 0.0
        else:
            ref_acc = 0.0

        tau_des = tau_meas = math.nan
        if self.torque_loop is not None:
            self._torque_law(x, fb, theta_m, theta_l, omega_l, omega_m, tau_m, tau_f, tau_g,
                             ref_acc)
            tau_des, tau_meas = self._tin.tau_des, self._tin.tau_meas
        # impedance law, seed 000 eq. 3.7 (type 1) and 3.8 (type 2)
        iq_ref = 0.0
        tau_load = 0.0
        if self.torque_loop is not None:
            running = x.mode == ENABLED or x.mode == RUNNING
            iq_ref = x.tl_out / (ratio * self.kt) if running else 0.0
        elif x.mode == ENABLED or x.mode == RUNNING:
            j_d, c_d, k_d = self.soft_gains if x.reaction == 1 else self.gains
            e = x.ref_pos - theta_l
            de = x.ref_vel - omega_l
            shaped = self.j / j_d
            if x.reaction == 2:  # zero-torque float: back-drive assist, seed 000 eq. 2.17
                tau_load = tau_g - tau_d_hat + ratio * tau_f
            elif self.cfg.impedance.type == 1 or x.reaction == 1:
                tau_load = shaped * (j_d * ref_acc + c_d * de + k_d * e - tau_d_hat) + \
                    ratio * tau_f + tau_g + tau_d_hat
            else:
                tau_load = shaped * (j_d * ref_acc + c_d * de + k_d * e) + ratio * tau_f + tau_g
            iq_ref = tau_load / (ratio * self.kt)
        lim = self.cfg.limits.current
        iq_sat = sat(iq_ref, -lim, lim)

        x.ticks += 1
        cmd.iq_ref = iq_sat
        cmd.mode = x.mode
        cmd.tau_d_hat = tau_d_hat
        cmd.tau_m = tau_m
        cmd.theta_l, cmd.omega_l = theta_l, omega_l
        cmd.ref_pos, cmd.ref_vel, cmd.ref_acc = x.ref_pos, x.ref_vel, ref_acc
        cmd.tau_ff_fric, cmd.tau_ff_grav = tau_f, tau_g
        cmd.tau_des, cmd.tau_meas = tau_des, tau_meas
        cmd.position_error = x.ref_pos - theta_l
        cmd.threshold = thr
        cmd.collision = x.collision
        cmd.speed_limited = speed_limited
        cmd.saturated = iq_sat != iq_ref
        cmd.reaction = x.reaction
        cmd.fault = x.fault

    def _bridge(self, x: ControllerState, inp: ObserverInput, gap: int) -> None:
        """Lost ticks: the observers advance through the ``gap - 1`` ticks whose feedback
        never came, on inputs interpolated between the last tick's and this one's, so that
        ``gap`` ticks of motion are not read as one tick's acceleration (a false collision)."""
        mid = self._mid
        for j in range(1, gap):
            mid.set_between(x.last, inp, j / gap, gap * self.dt, self.ratio)
            self.observer.update(x.obs, mid)
            if self.backlash is not None:
                self.backlash.update(x.bl, mid)

    def _torque_law(self, x: ControllerState, fb: Feedback, theta_m: float, theta_l: float,
                    omega_l: float, omega_m: float, tau_m: float, tau_f: float, tau_g: float,
                    ref_acc: float) -> None:
        """A torque loop under the position impedance: the demand is the impedance's torque at
        the link (0 in zero-torque mode, gravity alone while floating); a non-finite measured
        torque is a safe stop."""
        tin = self._tin
        if self.spring_source:  # series spring from both encoders, seed 002 eq. 6
            tau_meas = self.k_s * (theta_m / self.ratio - fb.load_angle)
        else:
            tau_meas = fb.sensor_torque
        if not -INF < tau_meas < INF:
            x.fault |= FAULT_TORQUE
            x.mode = FAULT
            tau_meas = 0.0
        if self.zero_torque:
            tau_des = 0.0
        elif x.reaction == 2:
            tau_des = tau_g
        else:
            _, c_d, k_d = self.soft_gains if x.reaction == 1 else self.gains
            # seed 000 eq. 3.8 (type 2) as the link-torque demand of the seeds' torque loops
            tau_des = (k_d * (x.ref_pos - theta_l) + c_d * (x.ref_vel - omega_l)
                       + self.j_l * ref_acc + tau_g)
        tin.tau_des, tin.tau_meas, tin.tau_m = tau_des, tau_meas, tau_m
        tin.omega_m, tin.tau_f = omega_m, tau_f
        if x.mode == ENABLED or x.mode == RUNNING:
            if not x.tl_running:  # the loop starts at rest at the present measurement
                self.torque_loop.reset(x.tl, tin)
                x.tl_running = True
            x.tl_out = self.torque_loop.update(x.tl, tin)
        else:
            x.tl_running = False
            x.tl_out = 0.0

def make_controller(cfg: ControllerConfig) -> Any:
    """The step ``cfg.loop.arithmetic`` names: ``Controller``, or its fixed-point twin."""
    refuse_opspace(cfg)
    if cfg.loop.arithmetic == "fixed":
        from firmware_py.fixed import FixedController

        return FixedController(cfg)
    return Controller(cfg)


class JointGroup:
    """N independent joints: one single-joint step per axis, stepped in order."""

    def __init__(self, cfgs: Sequence[ControllerConfig]) -> None:
        self.controllers = [make_controller(c) for c in cfgs]

    def initial_state(self) -> list[Any]:
        return [c.initial_state() for c in self.controllers]

    def step(self, x: list[Any], fbs: Sequence[Feedback], sps: Sequence[Setpoint],
             cmds: Sequence[Command]) -> None:
        """One tick of every joint: ``x[j]`` and ``cmds[j]`` overwritten in place."""
        for c, xj, fb, sp, cmd in zip(self.controllers, x, fbs, sps, cmds):  # noqa: B905 - one per axis
            c.step(xj, fb, sp, cmd)
