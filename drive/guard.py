"""Plausibility of the drive's feedback, checked before the step sees it.

Three physical checks, each a fault when violated (``docs/faults.md`` gives the rules):

- an encoder jump: a motor or load angle that moved farther in one tick than the joint can
  (``SPEED_FACTOR`` times the link speed limit, at the motor through the ratio), or a motor
  angle whose change disagrees with the drive's own speed by more than ``SPEED_TOL`` of that;
- encoders that disagree: the motor angle through the ratio and the load angle differ, from
  their offset at the first tick, by more than half the backlash plus the twist of the largest
  torque the drive can apply (ratio K_t i_max / k_s), with ``TWIST_MARGIN``;
- a current that does not follow: the measured q-current is farther than ``CURRENT_TOL_A``
  plus ``CURRENT_TOL_REL`` of the expected current from a first-order model of the current
  loop (its bandwidth from the command to the measurement, one tick of transport delay) for
  ``CURRENT_TICKS`` ticks in a row.

Everything the checker keeps is explicit state; it reads no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.config import ControllerConfig
from firmware_py.step import Feedback

SPEED_FACTOR = 3.0  # times the link speed limit (the step itself faults at 1.5x)
SPEED_TOL = 0.1  # of the largest physical step: the angle's change against the reported speed
TWIST_MARGIN = 2.0
CURRENT_TOL_A = 1.0
CURRENT_TOL_REL = 0.3
CURRENT_TICKS = 10
CURRENT_BANDWIDTH_HZ = 300.0  # the slowest current loop the check accepts


@dataclass(slots=True)
class GuardState:
    motor_angle: float = math.nan
    load_angle: float = math.nan
    offset: float = math.nan  # motor angle / ratio - load angle at the first tick
    iq_expected: float = 0.0
    off_ticks: int = 0


class FeedbackGuard:
    """Constants of one configuration, and the check."""

    def __init__(self, cfg: ControllerConfig, use_load: bool) -> None:
        m, lim = cfg.model, cfg.limits
        dt = cfg.dt
        self.ratio = m.ratio
        self.use_load = use_load
        self.max_load_step = SPEED_FACTOR * lim.load_speed * dt
        self.max_motor_step = self.max_load_step * m.ratio
        self.max_twist = TWIST_MARGIN * (0.5 * m.backlash + m.ratio * m.kt * lim.current / m.k_s)
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * CURRENT_BANDWIDTH_HZ * dt)
        self.dt = dt
        self.speed_tol = SPEED_TOL * self.max_motor_step

    def check(self, s: GuardState, fb: Feedback, iq_sent: float, enabled: bool | None,
              ticks: int = 1, drive_clock: bool = True) -> str:
        """'' when ``fb`` is plausible, else the reason; ``iq_sent`` is the last set point,
        ``enabled`` the drive's state (None: not known yet, the current is not judged),
        ``ticks`` the drive ticks since the last feedback (more than 1 after a loss).
        Without the drive's own tick (``drive_clock`` False) the angle's change cannot be held
        against the speed, only against the largest physical step."""
        for name, v in (("motor angle", fb.motor_angle), ("motor speed", fb.motor_speed),
                        ("current", fb.iq)):
            if not math.isfinite(v):
                return f"non-finite {name} in the feedback"
        why = ""
        if s.motor_angle == s.motor_angle:
            moved = fb.motor_angle - s.motor_angle
            if abs(moved) > self.max_motor_step * ticks:
                why = (f"motor encoder jumped {abs(moved):.3g} rad in {ticks} tick(s) (at most "
                       f"{self.max_motor_step * ticks:.3g} rad is physical)")
            elif drive_clock and abs(moved - fb.motor_speed * self.dt * ticks) > (
                    self.speed_tol * ticks):
                why = (f"motor angle moved {moved:.3g} rad in {ticks} tick(s) while the drive "
                       f"reports {fb.motor_speed:.3g} rad/s (an encoder jump)")
        if self.use_load and not why:
            la = fb.load_angle
            if not math.isfinite(la):
                return "non-finite load angle in the feedback"
            if s.load_angle == s.load_angle and abs(la - s.load_angle) > self.max_load_step * ticks:
                why = (f"load encoder jumped {abs(la - s.load_angle):.3g} rad in {ticks} tick(s) "
                       f"(at most {self.max_load_step * ticks:.3g} rad is physical)")
            offset = fb.motor_angle / self.ratio - la
            if s.offset != s.offset:
                s.offset = offset
            elif not why and abs(offset - s.offset) > self.max_twist:
                why = (f"motor and load encoders disagree by {abs(offset - s.offset):.3g} rad at "
                       f"the link (backlash plus the largest twist is {self.max_twist:.3g} rad)")
            s.load_angle = la
        s.motor_angle = fb.motor_angle
        target = 0.0 if enabled is False else iq_sent
        s.iq_expected += (target - s.iq_expected) * self.alpha
        tol = CURRENT_TOL_A + CURRENT_TOL_REL * abs(s.iq_expected)
        off = enabled is not None and abs(fb.iq - s.iq_expected) > tol
        s.off_ticks = s.off_ticks + 1 if off else 0
        if not why and s.off_ticks >= CURRENT_TICKS:
            why = (f"measured current {fb.iq:.3g} A does not follow the command "
                   f"(expected {s.iq_expected:.3g} A for {s.off_ticks} ticks)")
        return why
