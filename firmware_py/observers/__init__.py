"""Pluggable disturbance observers: each estimates tau_d (load side, eq. 2.3 sign) per tick.

An observer is built once from the configuration (all filter design happens there) and then
updated in place every tick with the applied, post-saturation motor torque and the encoders.
Every observer subtracts the gravity and friction estimates it is given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError


@dataclass(slots=True)
class ObserverInput:
    """What an observer sees at a tick."""

    tau_m: float = 0.0  # N m at the motor, applied (K_t * measured i_q)
    theta_m: float = 0.0  # rad, motor encoder
    omega_m: float = 0.0  # rad/s, drive speed
    theta_l: float = float("nan")  # rad, load encoder, nan when absent
    tau_f: float = 0.0  # N m at the motor, friction estimate
    tau_g: float = 0.0  # N m at the link, gravity estimate

    def set_between(self, a: ObserverInput, b: ObserverInput, f: float, span: float,
                    ratio: float) -> None:
        """Overwrite with a lost tick's input, the fraction ``f`` of the ``span`` s from the
        input ``a`` to ``b``: the angles on the cubic Hermite curve through both ends'
        angles and speeds (exact under a constant acceleration; the load's speed is the
        motor's over ``ratio``), the speed, the torque and the estimates linear. The drive
        held its set point over the gap, but whether a tick's current shows the set point
        of one or of two ticks before depends on when the drive takes it, so neither end's
        torque is right for every drive."""
        f2, f3 = f * f, f * f * f
        h01, h10, h11 = 3.0 * f2 - 2.0 * f3, (f3 - 2.0 * f2 + f) * span, (f3 - f2) * span
        wa, wb = a.omega_m, b.omega_m
        self.tau_m = a.tau_m + f * (b.tau_m - a.tau_m)
        self.theta_m = a.theta_m + h01 * (b.theta_m - a.theta_m) + h10 * wa + h11 * wb
        self.omega_m = wa + f * (wb - wa)
        self.theta_l = a.theta_l + h01 * (b.theta_l - a.theta_l) + (h10 * wa + h11 * wb) / ratio
        self.tau_f = a.tau_f + f * (b.tau_f - a.tau_f)
        self.tau_g = a.tau_g + f * (b.tau_g - a.tau_g)

    def copy_from(self, b: ObserverInput) -> None:
        """Overwrite with ``b``, field by field."""
        self.tau_m, self.theta_m, self.omega_m = b.tau_m, b.theta_m, b.omega_m
        self.theta_l, self.tau_f, self.tau_g = b.theta_l, b.tau_f, b.tau_g


class DisturbanceObserver(Protocol):
    """The interface every observer implements."""

    name: str
    detection_floor: float  # N m: the step never detects collisions below this threshold

    def init_state(self, inp: ObserverInput) -> Any:
        """A fresh state, initialised at rest at the given measurement."""
        ...

    def update(self, s: Any, inp: ObserverInput) -> float:
        """Advance ``s`` in place by one tick and return tau_d hat at the link (N m)."""
        ...


@dataclass(slots=True)
class _NoState:
    pass


class NoObserver:
    """tau_d hat = 0 (pure impedance type 2, no collision detection)."""

    name = "none"
    detection_floor = 0.0  # N m, lowest collision threshold its noise allows

    def __init__(self, cfg: ControllerConfig) -> None:
        del cfg  # nothing to configure

    def init_state(self, inp: ObserverInput) -> _NoState:
        return _NoState()

    def update(self, s: _NoState, inp: ObserverInput) -> float:
        return 0.0


def resolved_kind(cfg: ControllerConfig) -> str:
    """``observer.kind``, with ``auto`` resolved by the sensor set: the twist-aware flex_kf with
    a load encoder; without one the twist is not observable and the rigid lpf_dob detects
    earlier (``jointsense bench accuracy``)."""
    kind = cfg.observer.kind
    if kind == "auto":
        return "flex_kf" if cfg.loop.use_load_encoder else "lpf_dob"
    return kind


def make_observer(cfg: ControllerConfig) -> DisturbanceObserver:
    """The observer named by ``cfg.observer.kind``."""
    from firmware_py.observers import lpf_dob, registry

    kinds: dict[str, Any] = {"none": NoObserver, "lpf_dob": lpf_dob.LpfDob, **registry.KINDS}
    kind = resolved_kind(cfg)
    if kind not in kinds:
        raise ConfigError(f"observer '{kind}' is not available (one of: {', '.join(kinds)})")
    return kinds[kind](cfg)
