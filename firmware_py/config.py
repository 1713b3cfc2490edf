"""Controller configuration (moteus-style Config): the nominal model, gains, limits, safety.

The nominal model is what the controller believes; the HIL plant may differ from it.
Defaults match the default plant of ``hil/params.py`` (a test checks this).
"""

from __future__ import annotations

import bisect
import itertools
import math
import typing
from dataclasses import dataclass, field, replace
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any, Literal

from firmware_py.errors import ConfigError
from firmware_py.iso15066 import body_region
from firmware_py.tomlconf import from_mapping, load_toml, require
from firmware_py.tomlconf import replace as override

ObserverKind = Literal["auto", "none", "lpf_dob", "medob", "hosm", "flex_kf"]
OBSERVER_KINDS: tuple[str, ...] = tuple(k for k in typing.get_args(ObserverKind) if k != "auto")
ControllerKind = Literal["impedance", "joint_torque_pd", "joint_torque_i", "dob_torque",
                         "filtered_pid", "opspace"]
Reaction = Literal["none", "compliant", "float", "stop_hold", "retract"]
ProfileName = Literal["jointsense", "odrive", "mit"]
Arithmetic = Literal["float", "fixed"]
# rad: a larger angle between the load encoder's zero and horizontal is a mis-zeroed encoder
MAX_GRAVITY_OFFSET = math.radians(10.0)


@dataclass(frozen=True)
class Model:
    """Nominal drivetrain model (seed 000 eq. 2.2 to 2.4)."""

    kt: float = 0.07  # N m/A
    j_m: float = 2.09e-4  # kg m^2, motor side
    ratio: float = 222.1818181818182  # i, eq. 2.1 for the default tooth counts
    k_s: float = 1.0e4  # N m/rad
    c_s: float = 1.0  # N m s/rad across the twist (the torque loops' checks and analyze)
    backlash: float = 2.9e-4  # rad of total play at the output (characterise backlash)
    j_l: float = 0.0833  # kg m^2, link about the pivot
    link_mass: float = 1.0  # kg
    link_com: float = 0.25  # m
    link_length: float = 0.5  # m
    gravity: float = 9.81
    # rad: the link angle at which gravity's torque peaks is -gravity_offset (a load encoder
    # zeroed off horizontal; characterise gravity)
    gravity_offset: float = 0.0
    motor_cpr: int = 16384
    load_cpr: int = 524288

    def __post_init__(self) -> None:
        for name in ("kt", "j_m", "ratio", "k_s", "j_l", "link_length"):
            require(getattr(self, name) > 0, f"model.{name} must be > 0")
        for name in ("link_mass", "link_com", "gravity", "backlash", "c_s"):
            require(getattr(self, name) >= 0, f"model.{name} must be >= 0")
        # physical ranges: outside them the loop's gains and limits lose their meaning
        require(1.0 <= self.ratio <= 10000.0, "model.ratio must be in 1..10000")
        require(self.kt <= 10.0, "model.kt must be <= 10 N m/A")
        require(1e-8 <= self.j_m <= 1.0 and 1e-6 <= self.j_l <= 1000.0, "model.j_m must be "
                "in 1e-8..1 kg m^2 and model.j_l in 1e-6..1000 kg m^2")
        require(self.k_s <= 1e9, "model.k_s must be <= 1e9 N m/rad")
        require(self.backlash <= 0.1, "model.backlash must be <= 0.1 rad")
        require(self.gravity <= 20.0, "model.gravity must be <= 20 m/s^2")
        require(abs(self.gravity_offset) <= MAX_GRAVITY_OFFSET,
                f"model.gravity_offset must be within +-{MAX_GRAVITY_OFFSET:g} rad")
        require(self.link_mass <= 1000.0 and self.link_com <= 10.0 and self.link_length <= 10.0,
                "model.link_mass must be <= 1000 kg and link_com, link_length <= 10 m")
        require(4 <= self.motor_cpr <= 2**28 and 4 <= self.load_cpr <= 2**28,
                "model.motor_cpr and load_cpr must be in 4..2^28 counts per revolution")

    @property
    def j(self) -> float:
        """Load-side reflected inertia J = i^2 J_M + J_L."""
        return self.ratio**2 * self.j_m + self.j_l

    @property
    def gravity_gain(self) -> float:
        """m g l_c: tau_g = gravity_gain * cos(theta_L + gravity_offset)."""
        return self.link_mass * self.gravity * self.link_com


@dataclass(frozen=True)
class Limits:
    """Hard limits the step enforces (torque, speed, position)."""

    current: float = 10.0  # A, |i_q| command limit
    load_speed: float = 3.0  # rad/s at the link; the step faults above 1.5x its speed limit
    position_min_deg: float = -100.0
    position_max_deg: float = 100.0

    def __post_init__(self) -> None:
        require(0 < self.current <= 1000.0, "limits.current must be in (0, 1000] A")
        require(0 < self.load_speed <= 100.0, "limits.load_speed must be in (0, 100] rad/s")
        require(-360.0 <= self.position_min_deg < self.position_max_deg <= 360.0,
                "limits.position_min_deg must be below limits.position_max_deg, both within "
                "+-360 deg")


@dataclass(frozen=True)
class Trajectory:
    """Reference shaping: the set point is reached through a speed- and acceleration-limited
    profile, so the reference speed never exceeds the safety speed limit."""

    max_speed: float = 1.0  # rad/s at the link
    max_accel: float = 4.0  # rad/s^2 at the link

    def __post_init__(self) -> None:
        require(1e-3 <= self.max_speed <= 100.0, "trajectory.max_speed must be in "
                "0.001..100 rad/s")
        require(1e-3 <= self.max_accel <= 1e4, "trajectory.max_accel must be in "
                "0.001..10000 rad/s^2")


@dataclass(frozen=True)
class Impedance:
    """Impedance law, intuitive parameters (seed 000 eq. 3.7, 3.8, 3.11 to 3.15)."""

    type: int = 2  # 1 uses the observer's tau_d hat, 2 does not
    a_d: float = 1.0e-4  # rad of give per N m (K_d = 1/A_d)
    r_d: float = 1.0  # J / J_d
    zeta_d: float = 0.99

    def __post_init__(self) -> None:
        require(self.type in (1, 2), "impedance.type must be 1 or 2")
        require(1e-8 <= self.a_d <= 10.0, "impedance.a_d must be in 1e-8..10 rad/N m")
        require(0.01 <= self.r_d <= 100.0, "impedance.r_d must be in 0.01..100")
        require(0 < self.zeta_d <= 10.0, "impedance.zeta_d must be in (0, 10]")

    def gains(self, j: float) -> tuple[float, float, float]:
        """(J_d, C_d, K_d) from (A_d, r_d, zeta_d) for reflected inertia J (eq. 3.13 to 3.15)."""
        j_d = j / self.r_d
        c_d = 2.0 * self.zeta_d * math.sqrt(j / (self.r_d * self.a_d))
        return j_d, c_d, 1.0 / self.a_d


@dataclass(frozen=True)
class Observer:
    """Which disturbance observer runs in the step, and its physical tuning."""

    kind: ObserverKind = "auto"  # flex_kf with the load encoder, lpf_dob without (resolved_kind)
    bandwidth_hz: float = 20.0
    q_order: int = 3  # 1: first-order Q; 3: binomial Q of seed 002 eq. 17
    hosm_m: float = 600.0  # bound M on |e'''| in rad/s^3, about max d(tau_d)/dt / J
    hosm_variant: Literal["euler", "implicit"] = "implicit"
    phase_current_n: int = 0  # >0: torque from one phase current (eq. 2.25, 2.26), mean of N
    backlash_addon: bool = False  # add the backlash torque estimate (eq. 2.16, load encoder)

    def __post_init__(self) -> None:
        require(self.bandwidth_hz >= 0.01, "observer.bandwidth_hz must be >= 0.01 Hz")
        require(self.q_order in (1, 3), "observer.q_order must be 1 or 3")
        require(self.hosm_m > 0, "observer.hosm_m must be > 0")
        require(0 <= self.phase_current_n <= 1000, "observer.phase_current_n must be in "
                "0..1000")


@dataclass(frozen=True)
class FrictionModel:
    """Friction feedforward at the motor side (seed 000 section 2.4.3, seed 002 eq. 16).

    ``file`` names a results file of ``jointsense characterise friction``; its values then
    replace the ones here."""

    file: str = ""
    model: Literal["stribeck", "quadratic"] = "stribeck"  # quadratic: seed 003 eq. 3
    coulomb: float = 0.0135  # N m at the motor
    viscous: float = 4.0e-5  # N m s/rad at the motor
    stiction: float = 0.018  # N m at the motor
    stribeck_speed: float = 20.0  # rad/s at the motor
    dead_zone: float = 2.0  # rad/s at the motor: no friction torque below this speed
    enabled: bool = True
    quadratic: float = 0.0  # N m s^2/rad^2 (c_v of seed 003 eq. 3), model "quadratic" only
    spring_rate: float = 0.0  # N m/rad (c_e), model "quadratic" only
    theta_0: float = 0.0  # rad at the motor

    def __post_init__(self) -> None:
        for name in ("coulomb", "viscous", "stiction", "dead_zone", "quadratic", "spring_rate"):
            require(getattr(self, name) >= 0, f"friction.{name} must be >= 0")
        require(self.stribeck_speed > 0, "friction.stribeck_speed must be > 0")


@dataclass(frozen=True)
class Cogging:
    """Cogging torque the motor must supply to hold its angle theta_M (N m at the motor).

    amplitude * sin(periods * theta_M + phase), or, when ``table`` is given, that table of
    values evenly spaced over one of the ``periods`` cogging periods per motor revolution
    (entry k at theta_M = 2 pi k / (len periods), repeated) instead. ``file``: the table from
    ``jointsense characterise cogging`` (its ``cogging_table.csv``, relative to the config
    file), read at load. Seed 003: a table over the motor angle.
    """

    amplitude: float = 0.0  # N m at the motor
    periods: int = 1  # per motor revolution
    phase: float = 0.0  # rad
    table: tuple[float, ...] = ()  # N m at the motor over one period
    file: str = ""  # a characterise cogging_table.csv

    def __post_init__(self) -> None:
        require(0 <= self.amplitude < 1.0, "cogging.amplitude must be in [0, 1) N m")
        require(self.periods >= 1, "cogging.periods must be >= 1")
        require(len(self.table) == 0 or len(self.table) >= 4,
                "cogging.table needs at least 4 entries (or none)")
        require(all(math.isfinite(v) and abs(v) < 1.0 for v in self.table),
                "cogging.table entries must be finite and below 1 N m in magnitude")
        require(not (self.file and self.table), "cogging: give table or file, not both")

    @property
    def active(self) -> bool:
        return self.amplitude > 0 or any(self.table)


@dataclass(frozen=True)
class Collision:
    """Collision detection on tau_d hat (threshold with hysteresis) and the reaction."""

    threshold: float = 4.0  # N m at the link
    hysteresis: float = 1.0  # N m; released below threshold - hysteresis
    speed_gain: float = 2.0  # N m per rad/s of link speed added to the threshold
    # N m per rad/s^2 of reference acceleration, while moving: covers J x (inertia error +
    # K_t error) over a +-10 % model mismatch each (0.2 x 10.4 kg m^2), with some room
    accel_gain: float = 2.5
    reaction: Reaction = "compliant"
    compliant_a_d: float = 0.05  # rad/N m of the compliant impedance
    release_s: float = 0.3  # hold the reaction at least this long
    resume: bool = True  # after a release, head for the set point again (else hold there)
    retract_deg: float = 5.0
    # with safety.clamping and the load encoder: a collision also when the link moves at less
    # than (1 - stall_fraction) of its reference speed; 0: off
    stall_fraction: float = 0.5
    # N m per observer kind, replacing the observer's own detection floor (a calibration,
    # drive/tools/commission/floors.py); empty: the observers' floors
    floors: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        require(0 <= self.stall_fraction < 1, "collision.stall_fraction must be in [0, 1)")
        require(self.threshold > 0, "collision.threshold must be > 0")
        for kind, floor in self.floors.items():
            require(kind in OBSERVER_KINDS, f"collision.floors: unknown observer '{kind}' "
                    f"(one of {', '.join(OBSERVER_KINDS)})")
            require(math.isfinite(floor) and floor >= 0,  # 0: the threshold alone
                    f"collision.floors.{kind} must be finite and >= 0")
        require(0 <= self.hysteresis < self.threshold, "collision.hysteresis must be in "
                "[0, threshold)")
        require(self.speed_gain >= 0, "collision.speed_gain must be >= 0")
        require(self.accel_gain >= 0, "collision.accel_gain must be >= 0")
        require(self.compliant_a_d > 0, "collision.compliant_a_d must be > 0")
        require(0 <= self.release_s <= 60.0, "collision.release_s must be in 0..60 s")
        require(0 < self.retract_deg <= 90.0, "collision.retract_deg must be in (0, 90] deg: "
                "the retraction is always away from the contact")


@dataclass(frozen=True)
class Safety:
    """ISO/TS 15066 live limits: regions that may be hit, and the contact geometry."""

    regions: tuple[str, ...] = ("hand_fingers",)
    contact_radius: float = 0.5  # m, pivot to the contact point
    contact_area_cm2: float = 1.0
    payload: float = 0.0  # kg
    speed_limit: bool = True
    speed_margin: float = 0.85  # the live limit is this fraction of the closed-form limit
    # the same where a body part can be pinned and the stall channel is off (no load encoder,
    # or collision.stall_fraction = 0): a clamp is detected later
    speed_margin_without_stall: float = 0.75
    clamping: bool = False  # the regions can be pinned against a fixed surface (mu = m_R)
    human_zeta: float = 0.4  # damping ratio of the human body model (seed 000 section 3.2)

    def __post_init__(self) -> None:
        for r in self.regions:
            body_region(r)
        require(0.01 <= self.contact_radius <= 10.0, "safety.contact_radius must be in "
                "0.01..10 m")
        require(0.01 <= self.contact_area_cm2 <= 1e4, "safety.contact_area_cm2 must be in "
                "0.01..10000 cm^2")
        require(0 <= self.payload <= 1000.0, "safety.payload must be in 0..1000 kg")
        require(0 < self.speed_margin <= 1, "safety.speed_margin must be in (0, 1]")
        require(0 < self.speed_margin_without_stall <= 1,
                "safety.speed_margin_without_stall must be in (0, 1]")
        require(0 <= self.human_zeta < 5, "safety.human_zeta must be in [0, 5)")


@dataclass(frozen=True)
class TorqueController:
    """Which law drives the motor (``[controller]``): the sensorless impedance controller, or a
    joint-torque loop under a position impedance (seeds 001 to 003).

    ``torque_source``: ``sensor`` reads the SensorTorque frame (a series torque sensor);
    ``spring`` computes k_s (theta_m / i - theta_l) from both encoders (a series spring)."""

    kind: ControllerKind = "impedance"
    torque_source: Literal["sensor", "spring"] = "sensor"
    zero_torque: bool = False  # the torque demand is 0: transparency (seed 002 section IV-C)
    first_resonance_hz: float = 0.0  # first unmodelled resonance (seed 001 section 2.6)
    sensor_delay_s: float = 0.0  # measurement dead time on top of the loop's own delay
    # joint_torque_pd (seed 001 eq. 11) and joint_torque_i (eq. 19)
    kp: float = 0.0
    kv: float = 0.0  # s
    ki: float = 0.0  # 1/s
    # dob_torque (seed 002): nominal geared motor, Q filter, outer PID, stated uncertainty
    q_cutoff_hz: float = 15.0
    pid_kp: float = 0.716  # N m at the motor per N m of torque error
    pid_ki: float = 2.073
    pid_kd: float = 0.0085
    derivative_filter_hz: float = 100.0  # first-order roll-off of the D term
    dob_j_m: float = 1.85e-6  # kg m^2, J_M of table I
    dob_beta: float = 1.37e-6  # N m s/rad, the compromise beta_M of section IV-B.2
    dob_beta_range: tuple[float, ...] = (8.022e-7, 5.5e-6)  # the actual beta_M lies in here
    dob_inertia_uncertainty: float = 0.0  # the actual J_M lies within J_M (1 +- this)
    # filtered_pid (seed 003 eq. 13, 14): open-loop unit (xi, omega), target (xi_t, omega_t)
    xi: float = 0.11
    omega_hz: float = 25.2
    xi_t: float = 0.7071067811865476
    omega_t_hz: float = 14.0

    def __post_init__(self) -> None:
        for name in ("first_resonance_hz", "sensor_delay_s", "kp", "kv", "ki",
                     "dob_inertia_uncertainty"):
            require(getattr(self, name) >= 0, f"controller.{name} must be >= 0")
        for name in ("q_cutoff_hz", "derivative_filter_hz", "dob_j_m", "dob_beta", "xi",
                     "omega_hz", "xi_t", "omega_t_hz"):
            require(getattr(self, name) > 0, f"controller.{name} must be > 0")
        for name in ("pid_kp", "pid_ki", "pid_kd"):
            require(getattr(self, name) >= 0, f"controller.{name} must be >= 0")
        lo_hi = self.dob_beta_range
        require(len(lo_hi) == 2 and 0 < lo_hi[0] <= lo_hi[1],
                "controller.dob_beta_range must be [min, max] with 0 < min <= max")
        require(self.dob_inertia_uncertainty < 1, "controller.dob_inertia_uncertainty must be < 1")
        if self.kind == "joint_torque_pd":
            require(self.kp > 0, "controller.kp must be > 0 for joint_torque_pd")
        if self.kind == "joint_torque_i":
            require(self.ki > 0, "controller.ki must be > 0 for joint_torque_i")
        if self.kind in ("joint_torque_pd", "joint_torque_i"):
            require(self.first_resonance_hz > 0, f"controller.first_resonance_hz must be > 0 "
                    f"for {self.kind} (the section 2.6 check needs it)")


@dataclass(frozen=True)
class Loop:
    """Bus addressing and loop timing."""

    rate_hz: float = 1000.0
    node_id: int = 1
    telemetry_every: int = 10
    use_load_encoder: bool = True
    watchdog_ms: int = 20
    feedback_timeout_ms: float = 5.0  # no complete feedback for this long is a fault
    e2e_max_rejected: int = 3  # refused frames in a row (CRC, duplicate, replay) that fault
    arithmetic: Arithmetic = "float"  # "fixed": the integer twin of the step (firmware_py.fixed)

    def __post_init__(self) -> None:
        require(self.rate_hz > 0, "loop.rate_hz must be > 0")
        require(0 <= self.node_id <= 127, "loop.node_id must be in 0..127 (the drive profile "
                "narrows it)")
        require(self.telemetry_every >= 1, "loop.telemetry_every must be >= 1")
        require(1 <= self.watchdog_ms <= 255, "loop.watchdog_ms must be in 1..255")
        require(100 <= self.rate_hz <= 10000, "loop.rate_hz must be in 100..10000 Hz")
        require(self.watchdog_ms * self.rate_hz >= 2000.0, "loop.watchdog_ms must be at "
                "least 2 ticks (a set point acts in the tick after it is sent)")
        require(2000.0 / self.rate_hz <= self.feedback_timeout_ms <= 1000.0,
                "loop.feedback_timeout_ms must be 2 ticks to 1000 ms")
        require(1 <= self.e2e_max_rejected <= 100, "loop.e2e_max_rejected must be in 1..100")
        require(self.arithmetic in ("float", "fixed"), "loop.arithmetic must be 'float' or "
                "'fixed'")


@dataclass(frozen=True)
class Drive:
    """Which drive protocol the host speaks (``drive/profiles/``); the step never sees it."""

    profile: ProfileName = "jointsense"
    firmware: Literal["auto", "0.5", "0.6"] = "auto"  # odrive: CAN Simple variant
    actuator: str = "hil"  # mit: a model of the shipped table (drive/profiles/actuators.toml)
    actuators_file: str = ""  # mit: a TOML table of more models, same keys as the shipped one
    gear: float = 1.0  # mit: the actuator's internal ratio (its frames refer to its output)
    host_id: int = 0  # mit: the CAN ID the actuator replies on
    watchdog_confirmed: bool = False  # odrive: its watchdog is set on the drive (see README)

    def __post_init__(self) -> None:
        require(math.isfinite(self.gear) and self.gear > 0, "drive.gear must be > 0")
        require(0 <= self.host_id <= 0x7FF, "drive.host_id must be an 11-bit CAN ID")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the step needs; loaded from TOML with ``--config FILE``."""

    model: Model = field(default_factory=Model)
    limits: Limits = field(default_factory=Limits)
    trajectory: Trajectory = field(default_factory=Trajectory)
    impedance: Impedance = field(default_factory=Impedance)
    observer: Observer = field(default_factory=Observer)
    friction: FrictionModel = field(default_factory=FrictionModel)
    collision: Collision = field(default_factory=Collision)
    cogging: Cogging = field(default_factory=Cogging)
    safety: Safety = field(default_factory=Safety)
    loop: Loop = field(default_factory=Loop)
    drive: Drive = field(default_factory=Drive)
    controller: TorqueController = field(default_factory=TorqueController)

    def __post_init__(self) -> None:
        nyquist = self.loop.rate_hz / 2.0
        require(self.observer.bandwidth_hz < nyquist, f"observer.bandwidth_hz "
                f"{self.observer.bandwidth_hz:g} must be below the loop's Nyquist frequency "
                f"{nyquist:g} Hz")
        # the most the motor gives at the link, and at the motor: a threshold above it could
        # never see a clamp, a friction level above it is no joint that moves
        peak_m = self.model.kt * self.limits.current
        peak = peak_m * self.model.ratio
        require(self.collision.threshold < peak, f"collision.threshold "
                f"{self.collision.threshold:g} N m is not below the most the joint exerts, "
                f"{peak:.4g} N m (model.kt x limits.current x model.ratio): no clamp would "
                "be detected")
        fr = self.friction
        for name in ("coulomb", "stiction"):
            require(getattr(fr, name) < peak_m, f"friction.{name} {getattr(fr, name):g} N m "
                    f"is not below the motor's {peak_m:.4g} N m (model.kt x limits.current)")
        c = self.controller
        if c.kind != "impedance" and c.torque_source == "spring":
            require(self.loop.use_load_encoder, f"controller.kind = '{c.kind}' with "
                    "torque_source = 'spring' needs the load encoder (loop.use_load_encoder)")

    @property
    def dt(self) -> float:
        return 1.0 / self.loop.rate_hz


def load_config(path: str | Path | None = None) -> ControllerConfig:
    """The defaults, or the defaults overridden by a controller TOML file (one axis)."""
    if path is None:
        return ControllerConfig()
    data = load_toml(path)
    if "axis" in data or "opspace" in data:
        raise ConfigError(f"{path}: [[axis]] and [opspace] tables configure several axes; "
                          "this command runs one")
    return _files(from_mapping(ControllerConfig, data, ""), Path(path).parent)


def _files(cfg: ControllerConfig, folder: Path | None) -> ControllerConfig:
    """A relative ``friction.file`` is next to the config file (in ``folder``); a
    ``cogging.file`` there is read into the cogging table."""
    file = cfg.friction.file
    if folder is not None and file and not Path(file).is_absolute():
        cfg = replace(cfg, friction=replace(cfg.friction, file=str(folder / file)))
    if cfg.cogging.file:
        cog = cfg.cogging
        path = Path(cog.file) if folder is None else folder / cog.file
        cfg = replace(cfg, cogging=replace(cog, file="", table=cogging_table(path, cog.periods)))
    return cfg


SECTIONS = tuple(f.name for f in dataclass_fields(ControllerConfig))
AXIS_KEYS = ("name", "node", "profile")


@dataclass(frozen=True)
class SystemConfig:
    """N >= 1 axes on one bus: the top-level tables (``base``) are every axis's defaults, each
    ``[[axis]]`` table overrides them for its axis; ``opspace`` is the raw ``[opspace]``."""

    base: ControllerConfig = field(default_factory=ControllerConfig)
    axes: tuple[ControllerConfig, ...] = ()
    names: tuple[str, ...] = ()
    opspace: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.axes:  # one axis: the base itself
            object.__setattr__(self, "axes", (self.base,))
        if not self.names:
            object.__setattr__(self, "names", ("joint",) if len(self.axes) == 1 else tuple(
                f"node{c.loop.node_id}" for c in self.axes))
        require(len(self.names) == len(self.axes), "one name per axis")
        seen: dict[int, str] = {}
        for name, c in zip(self.names, self.axes, strict=True):
            node = c.loop.node_id
            require(node not in seen, f"axes '{seen.get(node)}' and '{name}' both have node "
                    f"{node}: node IDs must be distinct on one bus")
            seen[node] = name
        require(len(set(self.names)) == len(self.names), "axis names must be distinct")
        rates = {c.loop.rate_hz for c in self.axes}
        require(len(rates) == 1, "every axis runs at the same loop.rate_hz (one tick, one bus)")
        kinds = {c.controller.kind == "opspace" for c in self.axes}
        require(len(kinds) == 1, "controller.kind = 'opspace' is set for the whole arm in "
                "[controller], not per axis")
        if self.opspace_kind:
            require(len(self.axes) >= 2, "controller.kind = 'opspace' needs at least 2 "
                    "[[axis]] tables")
        else:
            require(not self.opspace, "[opspace] is only for controller.kind = 'opspace'")

    @property
    def opspace_kind(self) -> bool:
        """True when one arm controller (operational space) drives every axis."""
        return self.base.controller.kind == "opspace"

    @property
    def n(self) -> int:
        return len(self.axes)

    @property
    def rate_hz(self) -> float:
        return self.base.loop.rate_hz


def system_from_mapping(data: dict[str, Any], folder: Path | None = None) -> SystemConfig:
    """A SystemConfig from a parsed TOML mapping (``folder``: where relative files are)."""
    data = dict(data)
    tables = data.pop("axis", None)
    opspace = data.pop("opspace", {})
    if not isinstance(opspace, dict):
        raise ConfigError("'opspace' must be a table")
    base = _files(from_mapping(ControllerConfig, data, ""), folder)
    if tables is None:
        return SystemConfig(base=base, opspace=opspace)
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict)
                                                            for t in tables):
        raise ConfigError("'axis' must be an array of tables ([[axis]])")
    axes, names = [], []
    for i, table in enumerate(tables):
        name = table.get("name", f"axis{i + 1}")
        if not isinstance(name, str) or not name.isidentifier():
            raise ConfigError(f"axis {i + 1}: name must be a word (letters, digits, _), got "
                              f"{name!r}")
        where = f"axis '{name}'"
        for key in table:
            if key not in AXIS_KEYS and key not in SECTIONS:
                raise ConfigError(f"{where}: unknown parameter '{key}' (one of "
                                  f"{', '.join(AXIS_KEYS + SECTIONS)})")
        if "model" not in table:
            raise ConfigError(f"{where} has no [axis.model]")
        node = table.get("node")
        if isinstance(node, bool) or not isinstance(node, int):
            raise ConfigError(f"{where}: node must be an integer node ID, got {node!r}")
        over: dict[str, Any] = {k: table[k] for k in SECTIONS if k in table}
        for key, value in over.items():
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: '{key}' must be a table")
        over["loop"] = {**over.get("loop", {}), "node_id": node}
        if "profile" in table:
            over["drive"] = {**over.get("drive", {}), "profile": table["profile"]}
        try:
            cfg = override(base, over)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        axes.append(_files(cfg, folder))
        names.append(name)
    return SystemConfig(base=base, axes=tuple(axes), names=tuple(names), opspace=opspace)


def load_system(path: str | Path | None = None) -> SystemConfig:
    """The axes of a controller TOML file: its ``[[axis]]`` tables, else one axis."""
    if path is None:
        return SystemConfig()
    return system_from_mapping(load_toml(path), Path(path).parent)


def cogging_table(path: Path, periods: int) -> tuple[float, ...]:
    """The table of a ``characterise cogging`` CSV (angle within one period, torque; bin
    centres), resampled at entry k = 2 pi k / (len periods) by periodic linear interpolation."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()[1:]
        rows = [tuple(float(v) for v in ln.split(",")[:2]) for ln in lines if ln.strip()]
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"cogging.file {path}: cannot read a cogging table ({exc})") from None
    span = 2.0 * math.pi / periods
    require(len(rows) >= 4 and all(math.isfinite(a) and math.isfinite(t) for a, t in rows)
            and all(0.0 <= a < span for a, _ in rows)
            and all(b[0] > a[0] for a, b in itertools.pairwise(rows)),
            f"cogging.file {path}: need >= 4 finite rows with increasing angles in "
            f"[0, {span:.4g}) rad (one of {periods} periods per revolution)")
    n = len(rows)
    ang = [a for a, _ in rows] + [rows[0][0] + span]
    val = [t for _, t in rows] + [rows[0][1]]
    out = []
    for k in range(n):
        a = k * span / n
        if a < ang[0]:
            a += span
        j = bisect.bisect_right(ang, a) - 1
        out.append(val[j] + (a - ang[j]) / (ang[j + 1] - ang[j]) * (val[j + 1] - val[j]))
    return tuple(out)
