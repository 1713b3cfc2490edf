"""The fixed-point twin of ``firmware_py.step.Controller`` (``[loop] arithmetic = "fixed"``).

``FixedController.step(x, fb, sp, cmd)`` takes the same Feedback, Setpoint and Command as the
float step; the floats become words only at that boundary (``FixedController``), and
``FixedCore.step`` runs on words alone: every constant is a word or a ``Gain``, every state a
word (formats in ``firmware_py.fixed.q``). Same logic line by line as the float step: state
machine, collision detection, reference shaping, ISO speed supervisor, impedance types 1 and 2
(seed 000 eq. 3.7, 3.8), friction feedforward and gravity compensation. Observers: none,
lpf_dob, flex_kf. A non-finite measurement at the boundary is a drive fault (a safe stop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.fixed.lut import CosLut
from firmware_py.fixed.observers import FixedFlexKf, FixedFriction, FixedInput, FixedLpfDob
from firmware_py.fixed.q import (
    ACC_L,
    ANG_L,
    ANG_M,
    CUR,
    SPD_L,
    SPD_M,
    TQ_L,
    TQ_M,
    UNIT,
    Alu,
    Gain,
    gain,
    to_float,
    to_word,
    word,
)
from firmware_py.fxmath import sat
from firmware_py.modes import (
    DISABLED,
    ENABLED,
    FAULT,
    FAULT_DRIVE,
    FAULT_OVERSPEED,
    FAULT_OVERTRAVEL,
    RUNNING,
    advance_mode,
)
from firmware_py.observers import resolved_kind
from firmware_py.step import (
    BRIDGE_TICKS,
    RETRACT,
    STALL_MIN_SPEED,
    TAPER_S,
    TURN_TICKS,
    Command,
    Controller,
    Feedback,
    Setpoint,
)

ONE = 1 << UNIT.frac
OBSERVERS = ("none", "lpf_dob", "flex_kf")


@dataclass(slots=True)
class FixedFeedback:
    theta_m: int = 0  # ANG_M
    omega_m: int = 0  # SPD_M
    iq: int = 0  # CUR
    theta_l: int = 0  # ANG_L, valid when has_l
    has_l: bool = False
    drive_fault: bool = False
    gap: int = 1  # drive ticks since the last feedback stepped


@dataclass(slots=True)
class FixedSetpoint:
    position: int = 0  # ANG_L
    enable: bool = False
    run: bool = False
    clear_fault: bool = False


@dataclass(slots=True)
class FixedCommand:
    iq_ref: int = 0  # CUR
    mode: int = DISABLED
    tau_d_hat: int = 0  # TQ_L
    tau_m: int = 0  # TQ_M
    theta_l: int = 0  # ANG_L
    omega_l: int = 0  # SPD_L
    ref_pos: int = 0  # ANG_L
    ref_vel: int = 0  # SPD_L
    ref_acc: int = 0  # ACC_L
    tau_ff_fric: int = 0  # TQ_M
    tau_ff_grav: int = 0  # TQ_L
    position_error: int = 0  # ANG_L
    threshold: int = 0  # TQ_L
    collision: bool = False
    speed_limited: bool = False
    saturated: bool = False
    reaction: int = 0
    fault: int = 0


@dataclass(slots=True)
class FixedState:
    """All state of the fixed-point controller (words; formats as the float state's)."""

    mode: int = DISABLED
    ticks: int = 0
    ref_pos: int = 0  # ANG_L
    ref_vel: int = 0  # SPD_L
    goal: int = 0  # ANG_L
    held: int = 0  # ANG_L, set point ignored after a release until it changes
    held_valid: bool = False
    collision: bool = False
    reaction: int = 0
    reaction_ticks: int = 0
    against_ticks: int = 0
    fault: int = 0
    acc_hold: int = 0  # ACC_L
    enabled_ticks: int = 0
    theta_l_prev: int = 0  # ANG_L, the last tick's (stall detection)
    theta_l_prev_valid: bool = False
    obs: Any = None
    obs_ready: bool = False
    last: FixedInput = field(default_factory=FixedInput)  # the last tick's observer input


class _NoObserver:
    name = "none"

    def init_state(self, alu: Alu, inp: FixedInput) -> None:
        return None

    def update(self, alu: Alu, s: None, inp: FixedInput) -> int:
        return 0


@dataclass(frozen=True, slots=True)
class _Impedance:
    acc: Gain  # shaped J_d: ACC_L -> TQ_L
    vel: Gain  # shaped C_d: SPD_L -> TQ_L
    pos: Gain  # shaped K_d: ANG_L -> TQ_L
    shaped: Gain  # J / J_d: TQ_L -> TQ_L


def _impedance(j: float, gains: tuple[float, float, float]) -> _Impedance:
    j_d, c_d, k_d = gains
    shaped = j / j_d
    return _Impedance(gain(shaped * j_d, ACC_L.frac, TQ_L.frac),
                      gain(shaped * c_d, SPD_L.frac, TQ_L.frac),
                      gain(shaped * k_d, ANG_L.frac, TQ_L.frac),
                      gain(shaped, TQ_L.frac, TQ_L.frac))


class FixedCore:
    """The integer step: constants are words and Gains, derived once from a float Controller."""

    def __init__(self, cfg: ControllerConfig) -> None:
        kind = resolved_kind(cfg)
        if kind not in OBSERVERS:
            raise ConfigError(f"fixed point: observer '{kind}' is not available (one of: "
                              f"{', '.join(OBSERVERS)})")
        if cfg.cogging.active:
            raise ConfigError("fixed point: the [cogging] feedforward is not available")
        if cfg.observer.phase_current_n > 0 or cfg.observer.backlash_addon:
            raise ConfigError("fixed point: observer.phase_current_n and "
                              "observer.backlash_addon are not available")
        c = Controller(cfg)
        self.alu = Alu()
        self.observer: Any = {"none": _NoObserver, "lpf_dob": FixedLpfDob,
                              "flex_kf": FixedFlexKf}[kind](cfg) if kind != "none" \
            else _NoObserver()
        self.friction = FixedFriction(c.friction)
        self.cos = CosLut(ANG_L.frac)
        self.use_load_encoder = c.use_load_encoder
        self.inv_ratio_ang = gain(1.0 / c.ratio, ANG_M.frac, ANG_L.frac)
        self.inv_ratio_spd = gain(1.0 / c.ratio, SPD_M.frac, SPD_L.frac)
        self.ratio_tq = gain(c.ratio, TQ_M.frac, TQ_L.frac)
        self.kt = gain(c.kt, CUR.frac, TQ_M.frac)
        self.mgl, self.gravity_offset = word(c.mgl, TQ_L), word(c.gravity_offset, ANG_L)
        col = cfg.collision
        self.threshold = word(c.threshold, TQ_L)
        self.release_level = word(c.threshold - col.hysteresis, TQ_L)
        self.speed_gain = gain(col.speed_gain, SPD_L.frac, TQ_L.frac)
        self.accel_gain = gain(col.accel_gain, ACC_L.frac, TQ_L.frac)
        self.dead_zone = word(c.dead_zone, SPD_M)
        self.inv_dead_zone = gain(c.inv_dead_zone, SPD_M.frac, UNIT.frac)
        self.stiction_link = word(c.stiction_link, TQ_L)
        self.stall_fraction = word(c.stall_fraction, UNIT)  # 0: no stall channel
        self.stall_min = word(STALL_MIN_SPEED, SPD_L)
        self.acc_decay = word(c.acc_decay, UNIT)
        self.fault_speed = word(1.5 * c.speed_limit, SPD_L)
        self.supervisor_speed = word(c.supervisor_speed, SPD_L)
        self.v_max = word(c.v_max, SPD_L)
        # v_max * speed_limit / |omega_L| in SPD_L: a 64-bit numerator over a 32-bit word
        self.v_limit_num = round(c.v_max * c.speed_limit * (1 << (2 * SPD_L.frac)))
        self.a_max = word(c.a_max, ACC_L)
        w = c.shaper_w
        self.w2 = gain(w * w, ANG_L.frac, ACC_L.frac)
        self.w2x = gain(2.0 * w, SPD_L.frac, ACC_L.frac)
        self.inv_taper = gain(1.0 / TAPER_S, SPD_L.frac, ACC_L.frac)
        self.dt_vel = gain(c.dt, ACC_L.frac, SPD_L.frac)
        self.dt_pos = gain(c.dt, SPD_L.frac, ANG_L.frac)
        self.rate = gain(1.0 / c.dt, SPD_L.frac, ACC_L.frac)
        self.pos_min, self.pos_max = word(c.pos_min, ANG_L), word(c.pos_max, ANG_L)
        self.travel_min = word(c.pos_min - c.overtravel, ANG_L)
        self.travel_max = word(c.pos_max + c.overtravel, ANG_L)
        self.warmup_ticks, self.release_ticks = c.warmup_ticks, c.release_ticks
        self.retract = word(c.retract, ANG_L)
        self.reaction_code = c.reaction_code
        self.resume = cfg.collision.resume
        self.type1 = cfg.impedance.type == 1
        self.gains = _impedance(c.j, c.gains)
        self.soft_gains = _impedance(c.j, c.soft_gains)
        self.iq_gain = gain(1.0 / (c.ratio * c.kt), TQ_L.frac, CUR.frac)
        self.current_limit = word(cfg.limits.current, CUR)
        self._inp = FixedInput()
        self._mid = FixedInput()
        self.tick_m = gain(c.dt, SPD_M.frac, ANG_M.frac)  # a tick's travel at a speed
        self.tick_l = gain(c.dt / c.ratio, SPD_M.frac, ANG_L.frac)

    def step(self, x: FixedState, fb: FixedFeedback, sp: FixedSetpoint, cmd: FixedCommand
             ) -> None:
        """One tick on words; the structure and comments follow ``Controller.step``."""
        alu = self.alu
        theta_m = fb.theta_m
        if self.use_load_encoder and fb.has_l:
            theta_l = fb.theta_l
        else:
            theta_l = alu.mulg(self.inv_ratio_ang, theta_m)
        omega_m = fb.omega_m
        omega_l = alu.mulg(self.inv_ratio_spd, omega_m)
        tau_m = alu.mulg(self.kt, fb.iq)
        tau_f = self.friction.torque(alu, omega_m, theta_m)
        tau_g = alu.mul(self.mgl, self.cos(alu, alu.add(theta_l, self.gravity_offset)),
                        UNIT.frac)

        inp = self._inp
        inp.tau_m, inp.theta_m, inp.omega_m = tau_m, theta_m, omega_m
        inp.theta_l, inp.has_l = fb.theta_l, self.use_load_encoder and fb.has_l
        inp.tau_f, inp.tau_g = tau_f, tau_g
        gap = fb.gap if fb.gap > 1 else 1
        if gap > BRIDGE_TICKS:  # as the float step
            x.obs_ready = False
            x.enabled_ticks = 0
        if not x.obs_ready:
            x.obs = self.observer.init_state(alu, inp)
            x.obs_ready = True
        elif gap > 1:  # lost ticks, as the float step's ``_bridge``
            mid = self._mid
            for j in range(1, gap):
                mid.set_between(alu, x.last, inp, j, gap, self.tick_m, self.tick_l)
                self.observer.update(alu, x.obs, mid)
        tau_d_hat = self.observer.update(alu, x.obs, inp)
        x.last.copy_from(inp)

        faults = FAULT_DRIVE if fb.drive_fault else 0
        if theta_l < self.travel_min or theta_l > self.travel_max:
            faults |= FAULT_OVERTRAVEL
        abs_omega_l = -omega_l if omega_l < 0 else omega_l
        if abs_omega_l > self.fault_speed:
            faults |= FAULT_OVERSPEED
        if advance_mode(x, sp, fb.drive_fault, faults):
            x.ref_pos, x.ref_vel, x.goal = theta_l, 0, theta_l

        # collision threshold: speed, recent reference acceleration, uncovered friction
        abs_omega_m = -omega_m if omega_m < 0 else omega_m
        thr = alu.add(alu.add(self.threshold, alu.mulg(self.speed_gain, abs_omega_l)),
                      alu.mulg(self.accel_gain, x.acc_hold))
        if omega_m != 0 or x.ref_vel != 0:
            over = abs_omega_m - self.dead_zone  # covered: (|w| - d) / d within [0, 1]
            covered = 0 if over <= 0 else ONE if over >= self.dead_zone else \
                alu.mulg(self.inv_dead_zone, over)
            thr = alu.add(thr, alu.mul(self.stiction_link, ONE - covered, UNIT.frac))
        stalled = False
        v = x.ref_vel  # the link moves at less than (1 - fraction) of its reference speed:
        if self.stall_fraction and x.theta_l_prev_valid and (v > self.stall_min or
                                                              v < -self.stall_min):
            d = alu.mulg(self.dt_pos, v) * gap  # (v - w_L) sign(v) > f |v|, times the gap
            lag = alu.sub(d, alu.sub(theta_l, x.theta_l_prev))
            stalled = (lag if v > 0 else -lag) > alu.mul(self.stall_fraction,
                                                         d if d > 0 else -d, UNIT.frac)
        x.theta_l_prev, x.theta_l_prev_valid = theta_l, True
        was = x.collision
        x.enabled_ticks = x.enabled_ticks + 1 if x.mode == ENABLED or x.mode == RUNNING else 0
        abs_tau = -tau_d_hat if tau_d_hat < 0 else tau_d_hat
        over = abs_tau > thr
        if x.enabled_ticks <= self.warmup_ticks:
            x.collision = False
        elif over or stalled:
            x.collision = True
        elif abs_tau < self.release_level:
            x.collision = False
        sgn_tau = 1 if tau_d_hat > 0 else -1 if tau_d_hat < 0 else 0
        # a stall opposes the reference's motion; the estimate may not show it yet
        push = (1 if v > 0 else -1 if v < 0 else 0) if stalled and not over else sgn_tau
        if x.mode >= ENABLED and x.mode != FAULT:
            heading = (1 if x.goal > theta_l else -1 if x.goal < theta_l else 0) \
                if x.reaction == RETRACT else 0
            against = over and sgn_tau == heading != 0
            x.against_ticks = x.against_ticks + 1 if against else 0
            if x.collision and self.reaction_code and (  # as the float step
                    (not was and x.reaction == 0) or x.against_ticks >= TURN_TICKS):
                x.against_ticks = 0
                x.reaction = self.reaction_code
                x.reaction_ticks = 0
                x.ref_vel = 0
                x.ref_pos = theta_l
                if x.reaction == RETRACT:
                    away = self.retract if push > 0 else -self.retract if push else 0
                    x.goal = alu.sub(theta_l, away)
                else:
                    x.goal = theta_l
            elif x.reaction:
                x.reaction_ticks += 1
                if not x.collision and x.reaction_ticks >= self.release_ticks:
                    x.reaction = 0
                    x.ref_pos, x.ref_vel = theta_l, 0
                    x.goal = theta_l
                    x.held_valid = not self.resume
                    x.held = sp.position

        # reference shaping, then the ISO speed supervisor
        if x.mode == RUNNING and x.reaction == 0 and not (x.held_valid and
                                                          sp.position == x.held):
            x.goal = sat(sp.position, self.pos_min, self.pos_max)
            x.held_valid = False
        speed_limited = False
        if x.mode >= ENABLED and x.mode != FAULT:
            if x.reaction in (1, 2, 3):
                ref_acc = -alu.mulg(self.rate, x.ref_vel)
                x.ref_vel = 0
            else:
                acc = alu.sub(alu.mulg(self.w2, alu.sub(x.goal, x.ref_pos)),
                              alu.mulg(self.w2x, x.ref_vel))
                acc = sat(acc, -self.a_max, self.a_max)
                if (acc > 0 and x.ref_vel > 0) or (acc < 0 and x.ref_vel < 0):
                    abs_vel = -x.ref_vel if x.ref_vel < 0 else x.ref_vel
                    room = alu.mulg(self.inv_taper, self.v_max - abs_vel)
                    acc = sat(acc, -room, room)
                vel = sat(alu.add(x.ref_vel, alu.mulg(self.dt_vel, acc)), -self.v_max,
                            self.v_max)
                ref_acc = alu.mulg(self.rate, vel - x.ref_vel)
                x.ref_vel = vel
                x.ref_pos = alu.add(x.ref_pos, alu.mulg(self.dt_pos, vel))
            abs_acc = -ref_acc if ref_acc < 0 else ref_acc
            decayed = alu.mul(x.acc_hold, self.acc_decay, UNIT.frac)
            x.acc_hold = abs_acc if abs_acc > decayed else decayed
            if abs_omega_l > self.supervisor_speed:  # backstop: pull the reference back
                speed_limited = True
                x.ref_pos = theta_l
                v = alu.sat32(self.v_limit_num // abs_omega_l)
                x.ref_vel = v if omega_l > 0 else -v
                ref_acc = 0
        else:
            ref_acc = 0

        # impedance law, seed 000 eq. 3.7 (type 1) and 3.8 (type 2)
        iq_ref = 0
        if x.mode == ENABLED or x.mode == RUNNING:
            g = self.soft_gains if x.reaction == 1 else self.gains
            e = alu.sub(x.ref_pos, theta_l)
            de = alu.sub(x.ref_vel, omega_l)
            fric = alu.mulg(self.ratio_tq, tau_f)
            if x.reaction == 2:  # zero-torque float, seed 000 eq. 2.17
                tau_load = alu.add(alu.sub(tau_g, tau_d_hat), fric)
            else:
                tau_load = alu.sat32(alu.mulg(g.acc, ref_acc) + alu.mulg(g.vel, de)
                                     + alu.mulg(g.pos, e) + fric + tau_g)
                if self.type1 or x.reaction == 1:
                    tau_load = alu.sat32(tau_load - alu.mulg(g.shaped, tau_d_hat) + tau_d_hat)
            iq_ref = alu.mulg(self.iq_gain, tau_load)
        lim = self.current_limit
        iq_sat = sat(iq_ref, -lim, lim)

        x.ticks += 1
        cmd.iq_ref = iq_sat
        cmd.mode = x.mode
        cmd.tau_d_hat = tau_d_hat
        cmd.tau_m = tau_m
        cmd.theta_l, cmd.omega_l = theta_l, omega_l
        cmd.ref_pos, cmd.ref_vel, cmd.ref_acc = x.ref_pos, x.ref_vel, ref_acc
        cmd.tau_ff_fric, cmd.tau_ff_grav = tau_f, tau_g
        cmd.position_error = alu.sub(x.ref_pos, theta_l)
        cmd.threshold = thr
        cmd.collision = x.collision
        cmd.speed_limited = speed_limited
        cmd.saturated = iq_sat != iq_ref
        cmd.reaction = x.reaction
        cmd.fault = x.fault


class FixedController:
    """The float interface of ``Controller`` around a ``FixedCore``: floats become words on
    the way in and words floats on the way out, nowhere else."""

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.core = FixedCore(cfg)
        self.alu = self.core.alu
        self.observer = self.core.observer
        self._fb = FixedFeedback()
        self._sp = FixedSetpoint()
        self._cmd = FixedCommand()

    def initial_state(self) -> FixedState:
        return FixedState()

    def step(self, x: FixedState, fb: Feedback, sp: Setpoint, cmd: Command) -> None:
        """One tick: the same contract as ``Controller.step``."""
        alu, f = self.alu, self._fb
        s, c = self._sp, self._cmd
        isfinite = math.isfinite
        ok = (isfinite(fb.motor_angle) and isfinite(fb.motor_speed) and isfinite(fb.iq)
              and isfinite(sp.position))
        f.theta_m = to_word(fb.motor_angle, ANG_M.frac, alu) if ok else 0
        f.omega_m = to_word(fb.motor_speed, SPD_M.frac, alu) if ok else 0
        f.iq = to_word(fb.iq, CUR.frac, alu) if ok else 0
        f.has_l = math.isfinite(fb.load_angle)
        f.theta_l = to_word(fb.load_angle, ANG_L.frac, alu) if f.has_l else 0
        f.drive_fault = fb.drive_fault or not ok  # a non-finite measurement: safe stop
        f.gap = fb.gap
        s.position = to_word(sp.position, ANG_L.frac, alu) if ok else 0
        s.enable, s.run, s.clear_fault = sp.enable, sp.run, sp.clear_fault
        self.core.step(x, f, s, c)
        cmd.iq_ref = to_float(c.iq_ref, CUR.frac)
        cmd.mode = c.mode
        cmd.tau_d_hat = to_float(c.tau_d_hat, TQ_L.frac)
        cmd.tau_m = to_float(c.tau_m, TQ_M.frac)
        cmd.theta_l = to_float(c.theta_l, ANG_L.frac)
        cmd.omega_l = to_float(c.omega_l, SPD_L.frac)
        cmd.ref_pos = to_float(c.ref_pos, ANG_L.frac)
        cmd.ref_vel = to_float(c.ref_vel, SPD_L.frac)
        cmd.ref_acc = to_float(c.ref_acc, ACC_L.frac)
        cmd.tau_ff_fric = to_float(c.tau_ff_fric, TQ_M.frac)
        cmd.tau_ff_grav = to_float(c.tau_ff_grav, TQ_L.frac)
        cmd.position_error = to_float(c.position_error, ANG_L.frac)
        cmd.threshold = to_float(c.threshold, TQ_L.frac)
        cmd.collision, cmd.speed_limited, cmd.saturated = c.collision, c.speed_limited, \
            c.saturated
        cmd.reaction, cmd.fault = c.reaction, c.fault
