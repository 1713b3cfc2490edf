"""Controller configuration (moteus-style Config): the nominal model, gains, limits, safety.

The nominal model is what the controller believes; the HIL plant may differ from it.
Defaults match the default plant of ``hil/params.py`` (a test checks this).
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from firmware_py.iso15066 import body_region
from firmware_py.tomlconf import from_mapping, load_toml, require

ObserverKind = Literal["none", "lpf_dob", "medob", "hosm", "flex_kf"]
OBSERVER_KINDS = typing.get_args(ObserverKind)
Reaction = Literal["none", "compliant", "float", "stop_hold", "retract"]


@dataclass(frozen=True)
class Model:
    """Nominal drivetrain model (seed 000 eq. 2.2 to 2.4)."""

    kt: float = 0.07  # N m/A
    j_m: float = 2.09e-4  # kg m^2, motor side
    ratio: float = 222.1818181818182  # i, eq. 2.1 for the default tooth counts
    k_s: float = 1.0e4  # N m/rad
    backlash: float = 2.9e-4  # rad of total play at the output (characterise backlash)
    j_l: float = 0.0833  # kg m^2, link about the pivot
    link_mass: float = 1.0  # kg
    link_com: float = 0.25  # m
    link_length: float = 0.5  # m
    gravity: float = 9.81
    motor_cpr: int = 16384
    load_cpr: int = 524288

    def __post_init__(self) -> None:
        for name in ("kt", "j_m", "ratio", "k_s", "j_l", "link_length"):
            require(getattr(self, name) > 0, f"model.{name} must be > 0")
        for name in ("link_mass", "link_com", "gravity", "backlash"):
            require(getattr(self, name) >= 0, f"model.{name} must be >= 0")

    @property
    def j(self) -> float:
        """Load-side reflected inertia J = i^2 J_M + J_L."""
        return self.ratio**2 * self.j_m + self.j_l

    @property
    def gravity_gain(self) -> float:
        """m g l_c: tau_g = gravity_gain * cos(theta_L)."""
        return self.link_mass * self.gravity * self.link_com


@dataclass(frozen=True)
class Limits:
    """Hard limits the step enforces (torque, speed, position)."""

    current: float = 10.0  # A, |i_q| command limit
    load_speed: float = 3.0  # rad/s at the link; the step faults above 1.5x its speed limit
    position_min_deg: float = -100.0
    position_max_deg: float = 100.0

    def __post_init__(self) -> None:
        require(self.current > 0, "limits.current must be > 0")
        require(self.load_speed > 0, "limits.load_speed must be > 0")
        require(self.position_min_deg < self.position_max_deg, "limits.position_min_deg must be "
                "below limits.position_max_deg")


@dataclass(frozen=True)
class Trajectory:
    """Reference shaping: the set point is reached through a speed- and acceleration-limited
    profile, so the reference speed never exceeds the safety speed limit."""

    max_speed: float = 1.0  # rad/s at the link
    max_accel: float = 4.0  # rad/s^2 at the link

    def __post_init__(self) -> None:
        require(self.max_speed > 0, "trajectory.max_speed must be > 0")
        require(self.max_accel > 0, "trajectory.max_accel must be > 0")


@dataclass(frozen=True)
class Impedance:
    """Impedance law, intuitive parameters (seed 000 eq. 3.7, 3.8, 3.11 to 3.15)."""

    type: int = 2  # 1 uses the observer's tau_d hat, 2 does not
    a_d: float = 1.0e-4  # rad of give per N m (K_d = 1/A_d)
    r_d: float = 1.0  # J / J_d
    zeta_d: float = 0.99

    def __post_init__(self) -> None:
        require(self.type in (1, 2), "impedance.type must be 1 or 2")
        require(self.a_d > 0, "impedance.a_d must be > 0")
        require(self.r_d > 0, "impedance.r_d must be > 0")
        require(self.zeta_d > 0, "impedance.zeta_d must be > 0")

    def gains(self, j: float) -> tuple[float, float, float]:
        """(J_d, C_d, K_d) from (A_d, r_d, zeta_d) for reflected inertia J (eq. 3.13 to 3.15)."""
        j_d = j / self.r_d
        c_d = 2.0 * self.zeta_d * math.sqrt(j / (self.r_d * self.a_d))
        return j_d, c_d, 1.0 / self.a_d


@dataclass(frozen=True)
class Observer:
    """Which disturbance observer runs in the step, and its physical tuning."""

    kind: ObserverKind = "flex_kf"  # the twist-aware observer (docs/metrics.md for the figures)
    bandwidth_hz: float = 20.0
    q_order: int = 3  # 1: first-order Q; 3: binomial Q of seed 002 eq. 17
    hosm_m: float = 600.0  # bound M on |e'''| in rad/s^3, about max d(tau_d)/dt / J
    hosm_variant: Literal["euler", "implicit"] = "implicit"
    phase_current_n: int = 0  # >0: torque from one phase current (eq. 2.25, 2.26), mean of N
    backlash_addon: bool = False  # add the backlash torque estimate (eq. 2.16, load encoder)

    def __post_init__(self) -> None:
        require(self.bandwidth_hz > 0, "observer.bandwidth_hz must be > 0")
        require(self.q_order in (1, 3), "observer.q_order must be 1 or 3")
        require(self.hosm_m > 0, "observer.hosm_m must be > 0")
        require(self.phase_current_n >= 0, "observer.phase_current_n must be >= 0")


@dataclass(frozen=True)
class FrictionModel:
    """Friction feedforward at the motor side (seed 000 section 2.4.3, seed 002 eq. 16).

    ``file`` names a results file of ``jointsense characterise friction``; its values then
    replace the ones here."""

    file: str = ""
    coulomb: float = 0.0135  # N m at the motor
    viscous: float = 4.0e-5  # N m s/rad at the motor
    stiction: float = 0.018  # N m at the motor
    stribeck_speed: float = 20.0  # rad/s at the motor
    dead_zone: float = 2.0  # rad/s at the motor: no friction torque below this speed
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in ("coulomb", "viscous", "stiction", "dead_zone"):
            require(getattr(self, name) >= 0, f"friction.{name} must be >= 0")
        require(self.stribeck_speed > 0, "friction.stribeck_speed must be > 0")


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
        for kind, floor in self.floors.items():
            require(kind in OBSERVER_KINDS, f"collision.floors: unknown observer '{kind}' (one "
                    f"of: {', '.join(OBSERVER_KINDS)})")
            require(math.isfinite(floor) and floor >= 0,
                    f"collision.floors.{kind} must be finite and >= 0")
        require(0 <= self.stall_fraction < 1, "collision.stall_fraction must be in [0, 1)")
        require(self.threshold > 0, "collision.threshold must be > 0")
        require(0 <= self.hysteresis < self.threshold, "collision.hysteresis must be in "
                "[0, threshold)")
        require(self.speed_gain >= 0, "collision.speed_gain must be >= 0")
        require(self.accel_gain >= 0, "collision.accel_gain must be >= 0")
        require(self.compliant_a_d > 0, "collision.compliant_a_d must be > 0")
        require(self.release_s >= 0, "collision.release_s must be >= 0")


@dataclass(frozen=True)
class Safety:
    """ISO/TS 15066 live limits: regions that may be hit, and the contact geometry."""

    regions: tuple[str, ...] = ("hand_fingers",)
    contact_radius: float = 0.5  # m, pivot to the contact point
    contact_area_cm2: float = 1.0
    payload: float = 0.0  # kg
    speed_limit: bool = True
    speed_margin: float = 0.85  # the live limit is this fraction of the closed-form limit
    clamping: bool = False  # the regions can be pinned against a fixed surface (mu = m_R)
    human_zeta: float = 0.4  # damping ratio of the human body model (seed 000 section 3.2)

    def __post_init__(self) -> None:
        for r in self.regions:
            body_region(r)
        require(self.contact_radius > 0, "safety.contact_radius must be > 0")
        require(self.contact_area_cm2 > 0, "safety.contact_area_cm2 must be > 0")
        require(self.payload >= 0, "safety.payload must be >= 0")
        require(0 < self.speed_margin <= 1, "safety.speed_margin must be in (0, 1]")
        require(0 <= self.human_zeta < 5, "safety.human_zeta must be in [0, 5)")


@dataclass(frozen=True)
class Loop:
    """Bus addressing and loop timing."""

    rate_hz: float = 1000.0
    node_id: int = 1
    telemetry_every: int = 10
    use_load_encoder: bool = True
    watchdog_ms: int = 20

    def __post_init__(self) -> None:
        require(self.rate_hz > 0, "loop.rate_hz must be > 0")
        require(1 <= self.node_id <= 31, "loop.node_id must be in 1..31")
        require(self.telemetry_every >= 1, "loop.telemetry_every must be >= 1")
        require(1 <= self.watchdog_ms <= 255, "loop.watchdog_ms must be in 1..255")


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
    safety: Safety = field(default_factory=Safety)
    loop: Loop = field(default_factory=Loop)

    @property
    def dt(self) -> float:
        return 1.0 / self.loop.rate_hz


def load_config(path: str | Path | None = None) -> ControllerConfig:
    """The defaults, or the defaults overridden by a controller TOML file."""
    if path is None:
        return ControllerConfig()
    cfg = from_mapping(ControllerConfig, load_toml(path), "")
    file = cfg.friction.file
    if file and not Path(file).is_absolute():  # a results file next to the config file
        cfg = replace(cfg, friction=replace(cfg.friction, file=str(Path(path).parent / file)))
    return cfg
