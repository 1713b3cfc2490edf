"""Plant parameters of the HIL: motor, Wolfrom gearbox, link, human contact, sensors.

Values marked *thesis* are from seed 000; the others are assumptions chosen to be realistic
for a small BLDC on a ~222:1 Wolfrom gearbox and a light 0.5 m link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from firmware_py.iso15066 import body_region
from firmware_py.tomlconf import from_mapping, load_toml, require
from hil.faults import MAX_TIME_S, Injection


def wolfrom_ratio(z_s: int, z_ps: int, z_pa: int, z_ra: int, z_pb: int, z_rb: int) -> float:
    """Sun-in, ring-Rb-out ratio of the three-stage Wolfrom gearbox (seed 000 eq. 2.1)."""
    i0 = 1.0 + (z_ra * z_ps) / (z_pa * z_s)
    iw = 1.0 / (1.0 - (z_pb * z_ra) / (z_pa * z_rb))
    return i0 * iw


@dataclass(frozen=True)
class Motor:
    """BLDC with its current loop and sensors."""

    kt: float = 0.07  # N m/A, assumption
    current_limit: float = 10.0  # A, assumption
    current_bandwidth_hz: float = 1000.0  # first-order current loop, assumption
    j_m: float = 2.09e-4  # kg m^2, thesis fig. 2.11 (motor side incl. gear input)
    pole_pairs: int = 7
    encoder_cpr: int = 16384  # 14-bit motor encoder
    current_noise_rms: float = 0.02  # A, current-sensor noise
    current_lsb: float = 0.01  # A, 12-bit ADC over +-20 A
    cogging_amplitude: float = 0.0  # N m at the motor, off by default
    cogging_periods: int = 84  # cogging periods per motor revolution (12 slots, 14 poles)
    # N m at the motor over one cogging period (equally spaced, periodic linear interpolation),
    # added to the sinusoid; the lookup-table form of seed 003 section III-A
    cogging_table: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        require(0 < self.kt <= 10.0, "motor.kt must be in (0, 10] N m/A")
        require(0 < self.current_limit <= 1000.0, "motor.current_limit must be in (0, 1000] A")
        require(0 < self.current_bandwidth_hz <= 1e5, "motor.current_bandwidth_hz must be in "
                "(0, 100000] Hz")
        require(1e-8 <= self.j_m <= 1.0, "motor.j_m must be in 1e-8..1 kg m^2")
        require(self.pole_pairs >= 1, "motor.pole_pairs must be >= 1")
        require(4 <= self.encoder_cpr <= 2**28, "motor.encoder_cpr must be in 4..2^28")
        require(0 <= self.current_noise_rms <= self.current_limit, "motor.current_noise_rms "
                "must be in 0..motor.current_limit")
        require(0 <= self.current_lsb <= 0.1 * self.current_limit, "motor.current_lsb must be "
                "in 0..0.1 x motor.current_limit")
        peak = self.kt * self.current_limit  # a cogging torque above it holds the rotor
        require(0 <= self.cogging_amplitude < peak, "motor.cogging_amplitude must be in 0.."
                f"{peak:.4g} N m (below motor.kt x motor.current_limit)")
        require(all(abs(v) < peak for v in self.cogging_table), "motor.cogging_table entries "
                f"must be below {peak:.4g} N m (motor.kt x motor.current_limit) in magnitude")
        require(self.cogging_periods >= 1, "motor.cogging_periods must be >= 1")
        require(len(self.cogging_table) != 1, "motor.cogging_table needs 0 or >= 2 entries")


@dataclass(frozen=True)
class Friction:
    """Motor-side friction, Coulomb + viscous + Stribeck stiction (seed 002 eq. 16)."""

    coulomb: float = 0.0135  # N m at the motor (3.0 N m at the link)
    viscous: float = 4.0e-5  # N m s/rad at the motor (about 2 N m s/rad at the link)
    stiction: float = 0.018  # N m at the motor, breakaway (4.0 N m at the link)
    stribeck_speed: float = 20.0  # rad/s at the motor
    mesh_loss_forward: float = 0.0  # fraction of transmitted torque lost when driving
    mesh_loss_backward: float = 0.0  # the same when back-driven
    # seed 003 eq. 3: c_v |w| w and the spring rate c_e (theta_m - theta_0) at the motor
    quadratic: float = 0.0  # N m s^2/rad^2 (c_v)
    spring_rate: float = 0.0  # N m/rad (c_e)
    theta_0: float = 0.0  # rad at the motor

    def __post_init__(self) -> None:
        require(self.coulomb >= 0, "friction.coulomb must be >= 0")
        require(self.viscous >= 0, "friction.viscous must be >= 0")
        # seed 002's identified stiction (1.4e-3) is below its Coulomb level (2.4e-3)
        require(self.stiction >= 0, "friction.stiction must be >= 0")
        require(self.quadratic >= 0, "friction.quadratic must be >= 0")
        require(self.spring_rate >= 0, "friction.spring_rate must be >= 0")
        require(self.stribeck_speed > 0, "friction.stribeck_speed must be > 0")
        for name in ("mesh_loss_forward", "mesh_loss_backward"):
            require(0 <= getattr(self, name) < 1, f"friction.{name} must be in [0, 1)")


@dataclass(frozen=True)
class Gearbox:
    """Wolfrom gearbox: tooth counts (eq. 2.1), stiffness and backlash (eq. 2.4)."""

    z_s: int = 11
    z_ps: int = 36
    z_pa: int = 16
    z_ra: int = 63
    z_pb: int = 15
    z_rb: int = 63
    k_s: float = 1.0e4  # N m/rad, thesis fig. 2.11
    c_s: float = 1.0  # N m s/rad structural damping of the twist, assumption
    backlash: float = 2.9e-4  # rad of total play at the output (1 arcmin), assumption
    friction: Friction = field(default_factory=Friction)
    fixed_ratio: float = 0.0  # > 0: the ratio of a non-Wolfrom drive (seeds 001 to 003)

    def __post_init__(self) -> None:
        require(self.fixed_ratio == 0 or 1.0 <= self.fixed_ratio <= 10000.0,
                "gearbox.fixed_ratio must be in 1..10000 (0: from the teeth)")
        for name in ("z_s", "z_ps", "z_pa", "z_ra", "z_pb", "z_rb"):
            require(getattr(self, name) >= 6, f"gearbox.{name} must be >= 6 teeth")
        require(
            self.z_pb * self.z_ra < self.z_pa * self.z_rb,
            "gearbox tooth counts give no positive Wolfrom ratio (need z_pb*z_ra < z_pa*z_rb)",
        )
        require(0 < self.k_s <= 1e9, "gearbox.k_s must be in (0, 1e9] N m/rad")
        require(self.c_s >= 0, "gearbox.c_s must be >= 0")
        require(0 <= self.backlash <= 0.1, "gearbox.backlash must be in 0..0.1 rad")

    @property
    def ratio(self) -> float:
        """Total ratio i (eq. 2.1), or ``fixed_ratio`` when set."""
        if self.fixed_ratio > 0:
            return self.fixed_ratio
        return wolfrom_ratio(self.z_s, self.z_ps, self.z_pa, self.z_ra, self.z_pb, self.z_rb)


@dataclass(frozen=True)
class Link:
    """The 1-DOF link; angle 0 is horizontal, positive up."""

    mass: float = 1.0  # kg, assumption
    com: float = 0.25  # m, pivot to centre of mass
    length: float = 0.5  # m
    j_l: float = 0.0833  # kg m^2 about the pivot (uniform rod m L^2/3), incl. gear output
    gravity: float = 9.81
    gravity_offset: float = 0.0  # rad: gravity's torque peaks at link angle -gravity_offset
    load_encoder: bool = True
    load_encoder_cpr: int = 524288  # 19-bit absolute encoder at the output
    load_torque_limit: float = 200.0  # N m, the HIL's load-side actuator (characterisation)

    def __post_init__(self) -> None:
        require(0 <= self.mass <= 1000.0, "link.mass must be in 0..1000 kg")
        require(abs(self.gravity_offset) <= math.pi, "link.gravity_offset must be within "
                "+-pi rad")
        require(0 <= self.com <= 10.0, "link.com must be in 0..10 m")
        require(0 < self.length <= 10.0, "link.length must be in (0, 10] m")
        require(1e-6 <= self.j_l <= 1000.0, "link.j_l must be in 1e-6..1000 kg m^2")
        require(self.j_l >= self.mass * self.com**2, "link.j_l is below mass*com^2 (impossible)")
        require(0 <= self.gravity <= 20.0, "link.gravity must be in 0..20 m/s^2")
        require(self.load_encoder_cpr >= 4, "link.load_encoder_cpr must be >= 4")
        require(self.load_torque_limit >= 0, "link.load_torque_limit must be >= 0")


@dataclass(frozen=True)
class Contact:
    """A human body part (or a collision-test device) at the link (ISO/TS 15066 body model).

    ``free``: the body part is a mass m_H behind the region's spring K and damping C
    (transient contact). ``clamped``: the body part is pinned against a fixed surface
    (quasi-static contact). ``device``: a fixed collision-test device, the region's spring
    plus a damping pad with a force sensor. ``none``: no contact.
    """

    kind: Literal["none", "free", "clamped", "device"] = "none"
    region: str = "hand_fingers"
    surface_deg: float = 40.0  # link angle at which contact starts, at start_s
    lever: float = 0.5  # m, pivot to contact point
    side: Literal["above", "below"] = "above"  # body above (hit when the link rises) or below
    speed: float = 0.0  # m/s of the body part towards the link at start_s (free only)
    zeta: float = 0.4  # human damping ratio, C = 2 zeta sqrt(K m_H)
    pad_damping: float = 0.0  # N s/m of a device's damping pad; 0 means 2 zeta sqrt(K m_H)
    start_s: float = 0.0
    end_s: float = 1.0e9  # the body part is withdrawn at end_s

    def __post_init__(self) -> None:
        body_region(self.region)  # raises ConfigError on an unknown region
        require(0 < self.lever <= 10.0, "contact.lever must be in (0, 10] m")
        require(0 <= self.speed <= 10.0, "contact.speed must be in 0..10 m/s")
        require(abs(self.surface_deg) <= 360.0, "contact.surface_deg must be within +-360 deg")
        require(0 <= self.start_s <= MAX_TIME_S, f"contact.start_s must be in 0..{MAX_TIME_S:g} s")
        require(self.zeta >= 0, "contact.zeta must be >= 0")
        require(self.pad_damping >= 0, "contact.pad_damping must be >= 0")
        require(self.end_s > self.start_s, "contact.end_s must be after contact.start_s")


@dataclass(frozen=True)
class Push:
    """A person pushing the link with a torque profile (trapezoid) at the output."""

    torque: float = 0.0  # N m, positive opposes positive motion (tau_d of eq. 2.3)
    start_s: float = 0.0
    hold_s: float = 0.0
    ramp_s: float = 0.1

    def __post_init__(self) -> None:
        require(abs(self.torque) <= 1000.0, "push.torque must be within +-1000 N m")
        require(0 <= self.start_s <= MAX_TIME_S, f"push.start_s must be in 0..{MAX_TIME_S:g} s")
        require(0 <= self.hold_s <= MAX_TIME_S, f"push.hold_s must be in 0..{MAX_TIME_S:g} s")
        require(0 < self.ramp_s <= MAX_TIME_S, f"push.ramp_s must be in (0, {MAX_TIME_S:g}] s")


@dataclass(frozen=True)
class TorqueSensor:
    """A torque sensor in series between gearbox and link (seed 001 section 2): it reads the
    twist torque (the gearbox spring k_s is then the sensor's stiffness), sent as SensorTorque."""

    present: bool = False
    noise_rms: float = 0.0  # N m
    lsb: float = 0.005  # N m, the SensorTorque frame's resolution

    def __post_init__(self) -> None:
        require(self.noise_rms >= 0, "torque_sensor.noise_rms must be >= 0")
        require(self.lsb >= 0, "torque_sensor.lsb must be >= 0")


@dataclass(frozen=True)
class Subject:
    """A human subject at the output (seed 002): inertia j_s moving the output along a sine
    through its own joint stiffness and damping (the subject's motion is exogenous)."""

    j_s: float = 0.0  # kg m^2 added to the link inertia
    amplitude_deg: float = 0.0  # of the subject's intended motion about the start angle
    frequency_hz: float = 0.5
    stiffness: float = 1.0  # N m/rad of the subject's joint
    damping: float = 0.05  # N m s/rad
    start_s: float = 0.0

    def __post_init__(self) -> None:
        require(self.j_s >= 0, "subject.j_s must be >= 0")
        require(0 <= self.amplitude_deg <= 180.0, "subject.amplitude_deg must be in 0..180")
        require(0 < self.frequency_hz <= 100.0, "subject.frequency_hz must be in (0, 100] Hz")
        require(0 <= self.start_s <= MAX_TIME_S, f"subject.start_s must be in 0..{MAX_TIME_S:g} s")
        require(self.stiffness >= 0, "subject.stiffness must be >= 0")
        require(self.damping >= 0, "subject.damping must be >= 0")

    @property
    def moving(self) -> bool:
        return self.amplitude_deg > 0 and (self.stiffness > 0 or self.damping > 0)


@dataclass(frozen=True)
class Simulation:
    """Integrator and bus timing."""

    rate_hz: float = 10000.0
    loop_hz: float = 1000.0
    seed: int = 1
    initial_deg: float = 0.0
    watchdog_ms: float = 20.0
    lockstep_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        require(self.loop_hz > 0, "simulation.loop_hz must be > 0")
        require(self.rate_hz >= 10000.0, "simulation.rate_hz must be >= 10000")
        require(self.rate_hz <= 1000.0 * self.loop_hz, "simulation.rate_hz must be at most "
                "1000 internal steps per loop tick (1000 * simulation.loop_hz)")
        ratio = self.rate_hz / self.loop_hz
        require(abs(ratio - round(ratio)) < 1e-9,
                "simulation.rate_hz must be a multiple of simulation.loop_hz")
        require(0 < self.watchdog_ms <= 255, "simulation.watchdog_ms must be in (0, 255]")
        require(self.watchdog_ms * self.loop_hz >= 2000.0, "simulation.watchdog_ms must be at "
                "least 2 ticks (a set point acts in the tick after it comes)")
        require(-180.0 <= self.initial_deg <= 180.0, "simulation.initial_deg must be within "
                "+-180 deg")
        require(self.loop_hz <= 10000.0, "simulation.loop_hz must be <= 10000")
        require(self.lockstep_timeout_s > 0, "simulation.lockstep_timeout_s must be > 0")

    @property
    def substeps(self) -> int:
        return round(self.rate_hz / self.loop_hz)


@dataclass(frozen=True)
class DriveEmulation:
    """Which drive the HIL is on the bus (``hil/drives/``), and that drive's configuration."""

    profile: Literal["jointsense", "odrive", "mit"] = "jointsense"
    firmware: Literal["0.5", "0.6"] = "0.6"  # odrive: CAN Simple variant
    heartbeat_ms: int = 100  # odrive cyclic rates in ms; 0 is off (ODrive's own convention)
    encoder_ms: int = 1  # ODrive's default is 10: the controller needs 1
    iq_ms: int = 1  # ODrive's default is off: the controller needs 1
    torques_ms: int = 0  # 0.6 Get_Torques
    error_ms: int = 0
    bus_voltage_ms: int = 0
    watchdog: bool = True  # odrive: axis.config.enable_watchdog (ODrive's default is off)
    actuator: str = "hil"  # mit: a model of drive/profiles/actuators.toml
    gear: float = 1.0  # mit: internal ratio between the plant's motor and the actuator output
    host_id: int = 0  # mit: the ID replies are sent on
    bus_voltage: float = 24.0

    def __post_init__(self) -> None:
        for name in ("heartbeat_ms", "encoder_ms", "iq_ms", "torques_ms", "error_ms",
                     "bus_voltage_ms"):
            require(0 <= getattr(self, name) <= 10000, f"drive.{name} must be in 0..10000")
        require(math.isfinite(self.gear) and self.gear > 0, "drive.gear must be > 0")
        require(0 <= self.host_id <= 0x7FF, "drive.host_id must be an 11-bit CAN ID")
        require(0 < self.bus_voltage <= 1000.0, "drive.bus_voltage must be in (0, 1000] V")


@dataclass(frozen=True)
class PlantParams:
    """Everything the HIL simulates; loaded from TOML with ``--plant FILE``."""

    motor: Motor = field(default_factory=Motor)
    gearbox: Gearbox = field(default_factory=Gearbox)
    link: Link = field(default_factory=Link)
    contact: Contact = field(default_factory=Contact)
    push: Push = field(default_factory=Push)
    torque_sensor: TorqueSensor = field(default_factory=TorqueSensor)
    subject: Subject = field(default_factory=Subject)
    simulation: Simulation = field(default_factory=Simulation)
    drive: DriveEmulation = field(default_factory=DriveEmulation)
    faults: tuple[Injection, ...] = ()  # [[faults]] tables: injected faults (hil/faults.py)

    def __post_init__(self) -> None:
        # the twist mode (seed 000 eq. 2.2 to 2.4) under the integrator's semi-implicit Euler
        # step h: stable below h w = 2 and h c / J = 2; half of that keeps it accurate
        h = 1.0 / self.simulation.rate_hz
        g = self.gearbox
        inv_j = 1.0 / (self.link.j_l + self.subject.j_s) + 1.0 / (g.ratio**2 * self.motor.j_m)
        w = math.sqrt(g.k_s * inv_j)
        require(h * w <= 1.0, f"the gearbox twist mode ({w / (2 * math.pi):.4g} Hz from "
                "gearbox.k_s, motor.j_m and link.j_l) is too fast for simulation.rate_hz "
                f"{self.simulation.rate_hz:g}: raise rate_hz to at least "
                f"{math.ceil(w / self.simulation.loop_hz) * self.simulation.loop_hz:g}")
        peak = self.motor.kt * self.motor.current_limit
        for name in ("coulomb", "stiction"):
            require(getattr(g.friction, name) < peak, f"gearbox.friction.{name} "
                    f"{getattr(g.friction, name):g} N m is not below the motor's {peak:.4g} N m "
                    "(motor.kt x motor.current_limit): the joint could never move")
        require(h * g.c_s * inv_j <= 1.0, "gearbox.c_s damps the twist faster than one step "
                f"of simulation.rate_hz {self.simulation.rate_hz:g} can follow")

    @property
    def reflected_inertia(self) -> float:
        """J = i^2 J_M + J_L at the load side (seed 000, after eq. 2.4)."""
        return self.gearbox.ratio**2 * self.motor.j_m + self.link.j_l + self.subject.j_s

    def gravity_torque(self, theta_l: float) -> float:
        """tau_g of eq. 2.3 for a link angle measured from the encoder's zero."""
        return self.link.mass * self.link.gravity * self.link.com * math.cos(
            theta_l + self.link.gravity_offset)


def load_plant(path: str | Path | None = None) -> PlantParams:
    """The defaults, or the defaults overridden by a plant TOML file."""
    if path is None:
        return PlantParams()
    return from_mapping(PlantParams, load_toml(path), "")
