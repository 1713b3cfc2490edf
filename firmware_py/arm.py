"""Two-link planar arm in a vertical plane: kinematics and rigid-body dynamics (seed 003 eq. 4,
block S, and eq. 18).

Angles: q1 of link 1 from the horizontal, q2 of link 2 relative to link 1 (the elbow joint's
own angle), both positive counter-clockwise, y up. Link j has mass m_j, its centre of mass at
c_j from its joint and inertia i_j about that centre; a payload mass sits at the tip. Plain
tuples of floats: the controller's step calls these every tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

from firmware_py.tomlconf import require

Pair = tuple[float, float]
Mat2 = tuple[Pair, Pair]


@dataclass(frozen=True)
class ArmGeometry:
    """Lengths (m), masses (kg), centres of mass (m from the joint), inertias (kg m^2 about the
    centre of mass), the payload at the tip (kg) and gravity (m/s^2)."""

    l1: float = 0.32
    l2: float = 0.32
    m1: float = 0.9
    m2: float = 0.5
    c1: float = 0.16
    c2: float = 0.16
    i1: float = 0.008
    i2: float = 0.004
    payload: float = 0.0
    g: float = 9.81

    def __post_init__(self) -> None:
        require(0 < self.l1 <= 5 and 0 < self.l2 <= 5, "geometry.l1 and l2 must be in (0, 5] m")
        for name in ("m1", "m2", "i1", "i2", "payload"):
            require(getattr(self, name) >= 0, f"geometry.{name} must be >= 0")
        require(0 <= self.c1 <= self.l1 and 0 <= self.c2 <= self.l2,
                "geometry.c1 and c2 must lie on their links (0 <= c_j <= l_j)")
        require(0 <= self.g <= 20, "geometry.g must be in [0, 20] m/s^2")

    @cached_property
    def dynamics(self) -> Dynamics:
        """The constant coefficients of M_r, C_r and G_r, computed once."""
        return Dynamics(self)


class Dynamics:
    """Seed 003 eq. 4 with its constant coefficients folded: M_r, C_r q' and G_r take one
    sine or cosine each (the HIL integrates them ten times a tick)."""

    __slots__ = ("g1", "g2", "h", "m11", "m22")

    def __init__(self, geo: ArmGeometry) -> None:
        tip = geo.m2 * geo.c2 + geo.payload * geo.l2
        self.h = geo.l1 * tip  # the coupling l1 (m2 c2 + m_payload l2) of M_r and C_r
        self.m22 = geo.i2 + geo.m2 * geo.c2**2 + geo.payload * geo.l2**2
        self.m11 = geo.i1 + geo.m1 * geo.c1**2 + (geo.m2 + geo.payload) * geo.l1**2 + self.m22
        self.g2 = geo.g * tip
        self.g1 = geo.g * (geo.m1 * geo.c1 + (geo.m2 + geo.payload) * geo.l1)

    def acceleration(self, q0: float, q1: float, w0: float, w1: float, t0: float,
                     t1: float) -> Pair:
        """q'' = M_r^-1 (T - C_r q' - G_r) for joint torques (t0, t1) (seed 003 eq. 4)."""
        h, m22 = self.h * math.cos(q1), self.m22
        m11, m12 = self.m11 + 2.0 * h, m22 + h
        hs = self.h * math.sin(q1)
        g2 = self.g2 * math.cos(q0 + q1)
        b0 = t0 - -hs * (2.0 * w0 * w1 + w1 * w1) - (self.g1 * math.cos(q0) + g2)
        b1 = t1 - hs * w0 * w0 - g2
        det = m11 * m22 - m12 * m12
        return (m22 * b0 - m12 * b1) / det, (m11 * b1 - m12 * b0) / det


def fk(geo: ArmGeometry, q: Pair) -> Pair:
    """End-effector position P_e (m): the direct kinematics K of seed 003 section IV."""
    return point(geo, q, geo.l2)


def point(geo: ArmGeometry, q: Pair, s: float) -> Pair:
    """The point at distance ``s`` along link 2 (s = l2: the end effector)."""
    q1, q12 = q[0], q[0] + q[1]
    return (geo.l1 * math.cos(q1) + s * math.cos(q12), geo.l1 * math.sin(q1) + s * math.sin(q12))


def jacobian(geo: ArmGeometry, q: Pair, s: float | None = None) -> Mat2:
    """d point / d q at distance ``s`` along link 2 (default the end effector), rows x and y."""
    s = geo.l2 if s is None else s
    q1, q12 = q[0], q[0] + q[1]
    s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q12), math.cos(q12)
    return ((-geo.l1 * s1 - s * s12, -s * s12), (geo.l1 * c1 + s * c12, s * c12))


def gravity(geo: ArmGeometry, q: Pair) -> Pair:
    """G_r(q) of seed 003 eq. 4 and 18: the joint torques that hold the arm against gravity."""
    d = geo.dynamics
    g2 = d.g2 * math.cos(q[0] + q[1])
    return (d.g1 * math.cos(q[0]) + g2, g2)


def mass_matrix(geo: ArmGeometry, q: Pair) -> Mat2:
    """M_r(q) of seed 003 eq. 4 (symmetric, positive definite)."""
    d = geo.dynamics
    h = d.h * math.cos(q[1])
    return ((d.m11 + 2.0 * h, d.m22 + h), (d.m22 + h, d.m22))


def coriolis(geo: ArmGeometry, q: Pair, dq: Pair) -> Pair:
    """The Coriolis and centrifugal torques C_r(q, q') q' of seed 003 eq. 4."""
    hs = geo.dynamics.h * math.sin(q[1])
    return (-hs * (2.0 * dq[0] * dq[1] + dq[1] * dq[1]), hs * dq[0] * dq[0])


def mass_matrix_rate(geo: ArmGeometry, q: Pair, dq: Pair) -> Mat2:
    """M_r'(q, q') = dM_r/dt: only the elbow's angle changes M_r."""
    r = -geo.dynamics.h * math.sin(q[1]) * dq[1]
    return ((2.0 * r, r), (r, 0.0))


def coriolis_transpose(geo: ArmGeometry, q: Pair, dq: Pair) -> Pair:
    """C_r(q, q')^T q', with C_r the Christoffel form of coriolis() (M_r' = C_r + C_r^T): the
    term of the momentum's rate p' = tau + C_r^T q' - G_r (De Luca and Mattone 2005, eq. 4)."""
    return (0.0, -geo.dynamics.h * math.sin(q[1]) * dq[0] * (dq[0] + dq[1]))


def solve2(a: Mat2, b: Pair) -> Pair:
    """a^-1 b for a 2x2 matrix (Cramer's rule)."""
    det = a[0][0] * a[1][1] - a[0][1] * a[1][0]
    return ((a[1][1] * b[0] - a[0][1] * b[1]) / det, (a[0][0] * b[1] - a[1][0] * b[0]) / det)


def transpose_times(j: Mat2, f: Pair) -> Pair:
    """J^T f: the joint torques of a Cartesian force at the Jacobian's point."""
    return (j[0][0] * f[0] + j[1][0] * f[1], j[0][1] * f[0] + j[1][1] * f[1])


def times(j: Mat2, v: Pair) -> Pair:
    """J v."""
    return (j[0][0] * v[0] + j[0][1] * v[1], j[1][0] * v[0] + j[1][1] * v[1])


def sigma_min(j: Mat2) -> float:
    """The smallest singular value of a 2x2 matrix: |det| / sigma_max."""
    t = j[0][0] ** 2 + j[0][1] ** 2 + j[1][0] ** 2 + j[1][1] ** 2
    det = abs(j[0][0] * j[1][1] - j[0][1] * j[1][0])
    smax = math.sqrt(0.5 * (t + math.sqrt(max(t * t - 4.0 * det * det, 0.0))))
    return det / smax if smax > 0.0 else 0.0
