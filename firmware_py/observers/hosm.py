"""HOSM disturbance observer: Luenberger observer + Levant's second-order differentiator.

Seed 000 eq. 2.18 to 2.24 on the rigid load-side model (eq. 3.6), two states x = [theta_L,
omega_L], u = i tau_M - i tau_f - tau_g, w = tau_d:

    A = [[0, 1], [0, 0]],  B = [0, 1/J],  D = [0, -1/J],  C = [1, 0]
    L = [2 w_o, w_o^2]  (double pole at -w_o, w_o = 2 pi bandwidth_hz), so in eq. 2.24
    a1 = -w_o^2, a2 = -2 w_o and eq. 2.23 is w hat = -J (v3 + 2 w_o v2 + w_o^2 v1).

The differentiator (eq. 2.21, lambda1 = 1.1, lambda2 = 1.5, lambda3 = 2) runs on the output
error e = y - C z. ``M`` bounds |e'''| in rad/s^3, about max|d tau_d/dt| / J: an impact that
rises by 30 N m in 5 ms on J = 11 kg m^2 needs M near 600 rad/s^3. The measured angle is
theta_M / i: the motor carries 99 % of J, whereas the light link's angle shows the 55 Hz twist
mode that the rigid model cannot explain (with the load encoder the estimate rang by +-30 N m).

Discretisation
--------------
Input timing: the current loop settles well within a tick, so the torque measured at tick k
(K_t i_q) is what acted over (k-1, k]. The Luenberger time update from k-1 to k therefore uses
the torque measured at k (with the correction by the output error of tick k-1), and the
differentiator then runs on the output error of tick k. Using the torque of tick k-1 instead
put a one-tick misalignment between torque and motion that the third-derivative chain
amplified at every change of the impedance torque: in free motion on the benchmark plant the
estimate peaked at about 20 N m at the start and end of the acceleration; it now peaks at
about 15 N m (the remaining 3 N m rms is the motor encoder's LSB, 1.7 urad at the link, seen
through J d^2/dt^2 at 1 kHz, plus the inertia error times the acceleration and the stiction
that the feedforward does not model at standstill).

The Luenberger part is the exact zero-order-hold model (scipy.signal.cont2discrete) with a
discrete gain that puts the double pole at exp(-w_o h); its error dynamics then do not depend
on the speed, and eq. 2.23's gain is scaled so that its static gain on those discrete error
dynamics is exactly one. The differentiator has two forms (``hosm_variant``):

- ``euler``: explicit Euler of eq. 2.21, as seed 000 allows for a small sampling period.
  At 1 kHz its sign term makes v3 chatter by about lambda1 M h, i.e. J lambda1 M h in the
  estimate (12 N m for M = 1000 on this plant).
- ``implicit``: implicit Euler, solved channel by channel. Each channel is
  sigma+ + h k |sigma+|^p sign(sigma+) = r, with r the explicit prediction; the solution has the
  sign of r and a magnitude found in closed form or by Newton steps. For the sign channel
  (p = 0) this is a projection: v3 sticks to v2' when |v3 - v2'| <= h lambda1 M, which removes
  the chattering of the discontinuous term (Acary, Brogliato; Carvalho Koch, Reichhartinger).

Fractional powers in fixed point
--------------------------------
No per-tick ``**``: ``euler`` takes |x|^(2/3) and |x|^(1/2) from ``fxmath.PowTable`` (tables
uniform in |x|^(1/2) so the steep part near zero keeps its resolution, saturated at a physical
range derived from the torque bound). ``implicit`` solves the p = 1/2 channel as a quadratic
in y = |sigma|^(1/2) (one integer square root) and the p = 2/3 channel as the cubic
y^3 + c y^2 = |r| in y = |sigma|^(1/3), starting from the smaller of the two upper bounds
|r|^(1/3) (a ``PowTable``) and (|r|/c)^(1/2) (an integer square root), then three Newton
steps, which decrease monotonically to the root because the cubic is convex for y > 0; each
step costs one division. The constants M^(1/3), M^(1/2) are computed once at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.config import ControllerConfig
from firmware_py.fxmath import PowTable, sat, sign, sqrt_pos
from firmware_py.observers import ObserverInput
from firmware_py.observers.lpf_dob import TAU_D_BOUND

LAMBDA1, LAMBDA2, LAMBDA3 = 1.1, 1.5, 2.0  # seed 000 after eq. 2.21
NEWTON_STEPS = 3


@dataclass(slots=True)
class LevantState:
    v1: float = 0.0  # f
    v2: float = 0.0  # f'
    v3: float = 0.0  # f''


class LevantDifferentiator:
    """Levant's second-order differentiator (seed 000 eq. 2.21) at a fixed sample period.

    ``x_max`` is the range of |v1 - f| the fractional-power tables cover (beyond it the
    correction saturates); the range of |v2 - v1'| is taken as x_max^(1/3) M^(2/3)."""

    def __init__(self, m: float, dt: float, variant: str, x_max: float) -> None:
        if variant not in ("euler", "implicit"):
            raise ValueError(f"unknown HOSM variant '{variant}'")
        self.implicit = variant == "implicit"
        self.h = dt
        self.k3 = LAMBDA3 * m ** (1.0 / 3.0)
        self.k2 = LAMBDA2 * math.sqrt(m)
        self.k1 = LAMBDA1 * m
        x2 = x_max ** (1.0 / 3.0) * m ** (2.0 / 3.0)
        self.pow23 = PowTable(2.0 / 3.0, x_max)
        self.pow12 = PowTable(0.5, x2)
        self.cbrt = PowTable(1.0 / 3.0, x_max)
        self.c1 = dt * self.k3
        self.c2 = dt * self.k2

    def step(self, s: LevantState, f: float) -> None:
        """Advance the estimates of f, f', f'' by one sample of f, in place."""
        h = self.h
        if not self.implicit:  # seed 000 eq. 2.21, explicit Euler
            d1 = -self.k3 * self.pow23(s.v1 - f) + s.v2
            d2 = -self.k2 * self.pow12(s.v2 - d1) + s.v3
            d3 = -self.k1 * sign(s.v3 - d2)
            s.v1 += h * d1
            s.v2 += h * d2
            s.v3 += h * d3
            return
        # seed 000 eq. 2.21, implicit Euler, channel by channel: each update solves its own
        # |sigma|^(1/3) (cubic, Newton) and |sigma|^(1/2) (quadratic) term exactly
        r = s.v1 + h * s.v2 - f
        a = -r if r < 0.0 else r
        c = self.c1
        y = self.cbrt(a)
        if c > 0.0:
            y = min(y, sqrt_pos(a / c))
        for _ in range(NEWTON_STEPS):
            den = y * (3.0 * y + 2.0 * c)
            if den <= 0.0:
                break
            y -= (y * y * (y + c) - a) / den
        sigma = sign(r) * y * y * y
        v1 = f + sigma
        d1 = (v1 - s.v1) / h
        r = s.v2 + h * s.v3 - d1
        a = -r if r < 0.0 else r
        y = 0.5 * (sqrt_pos(self.c2 * self.c2 + 4.0 * a) - self.c2)
        v2 = d1 + sign(r) * y * y
        d2 = (v2 - s.v2) / h
        r = s.v3 - d2
        step = h * self.k1
        v3 = d2 if -step <= r <= step else s.v3 - step * sign(r)
        s.v1, s.v2, s.v3 = v1, v2, v3


@dataclass(slots=True)
class HosmState:
    z1: float = 0.0  # Luenberger estimate of theta_L
    z2: float = 0.0  # Luenberger estimate of omega_L
    lev: LevantState | None = None
    e: float = 0.0  # output error of the last tick, for the Luenberger correction


class Hosm:
    """HOSM disturbance observer on the rigid load-side model."""

    name = "hosm"
    # N m, lowest collision threshold its noise allows: the commissioning rule's floor
    # (drive.tools.commission.floors) on the nominal plant's free motion, rounded up: 19.9 N m
    # when the position loop closes on the load encoder, 15.7 N m on the motor encoder alone
    # (`jointsense bench accuracy`, floors)
    FLOOR_WITH_LOAD_ENCODER, FLOOR_WITHOUT_LOAD_ENCODER = 20.0, 16.0

    def __init__(self, cfg: ControllerConfig) -> None:
        m = cfg.model
        ob = cfg.observer
        self.detection_floor = (self.FLOOR_WITH_LOAD_ENCODER if cfg.loop.use_load_encoder
                                else self.FLOOR_WITHOUT_LOAD_ENCODER)
        self.ratio = m.ratio
        self.j = m.j
        wo = 2.0 * math.pi * ob.bandwidth_hz
        self.l1, self.l2 = 2.0 * wo, wo * wo
        a = np.array([[0.0, 1.0], [0.0, 0.0]])
        b = np.array([[0.0, 0.0], [1.0 / m.j, -1.0 / m.j]])  # inputs [u, w]
        from scipy import signal  # design only, imported when the observer is built

        ad, bd, _, _, _ = signal.cont2discrete((a, b, np.eye(2), np.zeros((2, 2))), cfg.dt)
        # discrete Luenberger gain: double pole at exp(-w_o h), the image of -w_o
        p = math.exp(-wo * cfg.dt)
        ld = np.array([2.0 - 2.0 * p, (1.0 - p) ** 2 / cfg.dt])
        # static error per unit w of the discrete error dynamics, to scale eq. 2.23 exactly
        phi = ad - np.outer(ld, [1.0, 0.0])
        e_per_w = float(np.linalg.solve(np.eye(2) - phi, bd[:, 1])[0])
        self.w_gain = 1.0 / (self.l2 * e_per_w)
        self.ad = tuple(tuple(float(v) for v in row) for row in ad)
        self.bu = (float(bd[0, 0]), float(bd[1, 0]))
        self.ld = (float(ld[0]), float(ld[1]))
        e_max = TAU_D_BOUND / (self.j * self.l2)  # static output error at the torque bound
        self.diff = LevantDifferentiator(ob.hosm_m, cfg.dt, ob.hosm_variant, e_max)
        self.v3_bound = 2.0 * TAU_D_BOUND / self.j

    def init_state(self, inp: ObserverInput) -> HosmState:
        i = self.ratio
        return HosmState(z1=inp.theta_m / i, z2=inp.omega_m / i, lev=LevantState())

    def update(self, s: HosmState, inp: ObserverInput) -> float:
        # time update over the last tick with the torque measured now: the current loop settles
        # well within a tick, so i_q sampled at tick k is the torque applied over (k-1, k]
        u = self.ratio * (inp.tau_m - inp.tau_f) - inp.tau_g
        ad, bu, ld = self.ad, self.bu, self.ld
        z1 = ad[0][0] * s.z1 + ad[0][1] * s.z2 + bu[0] * u + ld[0] * s.e  # eq. 2.19
        s.z2 = ad[1][0] * s.z1 + ad[1][1] * s.z2 + bu[1] * u + ld[1] * s.e
        s.z1 = z1
        e = inp.theta_m / self.ratio - z1
        s.e = e
        lev = s.lev
        self.diff.step(lev, e)
        lev.v3 = sat(lev.v3, -self.v3_bound, self.v3_bound)
        # seed 000 eq. 2.23 with eq. 2.24: a1 = -l2, a2 = -l1, (C A D)^-1 = -J (here w_gain)
        w = self.w_gain * (lev.v3 + self.l1 * lev.v2 + self.l2 * lev.v1)
        return sat(w, -TAU_D_BOUND, TAU_D_BOUND)
