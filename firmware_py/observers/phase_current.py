"""Motor torque from one phase current (seed 000 eq. 2.25, 2.26).

    tau_hat = | |2 K_e i_p| - f tau_bar | + f tau_bar,   tau_bar = mean of the last N tau_hat

How the factors apply to this drive: in a 120-degree six-step drive two phases conduct and the
torque is 2 K_e i with K_e the per-phase constant, so the drive's K_t (tau_M = K_t i_q) is
2 K_e and the eq. 2.25 term |2 K_e i_p| is |K_t i_p|: the true torque on the four conducting
sectors of the HIL's phase A, (+1, +1, 0, -1, -1, 0) i_q. On the two dead sectors (i_p = 0)
the formula fills in 2 f tau_bar. With the printed f = 0.75 the fill is 1.5 tau_bar, the
sequence settles at tau_bar = 4/3 tau (samples tau on conducting sectors, 2 tau on dead ones)
and, at standstill on a dead sector, tau_bar grows by 1.5x per window (here bounded by the
torque limit). f = 0.5 fills a dead sector with exactly tau_bar, so tau_bar = tau: that is the
default here; ``fill=0.75`` gives eq. 2.25 as printed.

``update`` returns the torque sample tau_hat at the motor (N m), with the magnitude from the
formula and the sign of the current command (the phase current alone cannot tell it).
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

from firmware_py.config import ControllerConfig
from firmware_py.fxmath import sat


@dataclass(slots=True)
class PhaseCurrentState:
    ring: array = field(default_factory=lambda: array("d"))  # the last N tau_hat
    k: int = 0  # next ring slot
    total: float = 0.0  # sum of the ring


class PhaseCurrentTorque:
    """Single-phase torque estimator with a window of N samples (``observer.phase_current_n``)."""

    def __init__(self, cfg: ControllerConfig, fill: float = 0.5) -> None:
        n = cfg.observer.phase_current_n
        if n < 1:
            raise ValueError("observer.phase_current_n must be >= 1 for the phase-current torque")
        self.n = n
        self.kt = cfg.model.kt  # = 2 K_e, see the module docstring
        self.fill = fill
        self.bound = cfg.model.kt * cfg.limits.current

    def init_state(self, tau_m: float = 0.0) -> PhaseCurrentState:
        """A fresh state with the window full of |tau_m|."""
        a = abs(tau_m)
        return PhaseCurrentState(ring=array("d", [a] * self.n), k=0, total=a * self.n)

    def update(self, s: PhaseCurrentState, i_p: float, i_ref: float) -> float:
        """tau_hat (N m at the motor) from the phase current i_p; sign of the command i_ref."""
        mean = s.total / self.n  # eq. 2.26
        f = self.fill * mean
        raw = abs(self.kt * i_p) - f
        tau = sat((raw if raw >= 0.0 else -raw) + f, 0.0, self.bound)  # eq. 2.25
        s.total += tau - s.ring[s.k]
        s.ring[s.k] = tau
        s.k = s.k + 1 if s.k + 1 < self.n else 0
        return tau if i_ref >= 0.0 else -tau
