"""Bounded, fixed-point-friendly helpers for the step: saturation and table lookups.

On a fixed-point target every helper here maps to a table, a compare or an integer square
root; the step calls no transcendental function directly.
"""

from __future__ import annotations

import math
from array import array
from typing import TypeVar

TWO_PI = 2.0 * math.pi
Num = TypeVar("Num", int, float)


def sat(x: Num, lo: Num, hi: Num) -> Num:
    """x limited to [lo, hi] (floats, or the fixed-point twin's integers; not counted)."""
    return lo if x < lo else hi if x > hi else x


def sign(x: float) -> float:
    """-1, 0 or +1."""
    return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0


def sqrt_pos(x: float) -> float:
    """Square root of max(x, 0) (an integer square root in fixed point)."""
    return math.sqrt(x) if x > 0.0 else 0.0


class CosTable:
    """cos(theta) by a 1024-entry table with linear interpolation (error below 5e-6)."""

    __slots__ = ("_n", "_scale", "_table")

    def __init__(self, n: int = 1024) -> None:
        self._n = n
        self._scale = n / TWO_PI
        self._table = array("d", (math.cos(TWO_PI * k / n) for k in range(n + 1)))

    def __call__(self, theta: float) -> float:
        pos = (theta % TWO_PI) * self._scale
        k = int(pos)
        if k >= self._n:
            k = self._n - 1
        frac = pos - k
        t = self._table
        return t[k] + (t[k + 1] - t[k]) * frac


class PowTable:
    """|x|^p * sign(x) for 0 < p < 1 on a bounded range by a table (HOSM fractional powers).

    The table is uniform in |x|^(1/2) over [0, x_max], so the steep part near zero keeps its
    resolution; inputs beyond x_max saturate."""

    __slots__ = ("_n", "_scale", "_table", "_x_max")

    def __init__(self, p: float, x_max: float, n: int = 2048) -> None:
        self._x_max = x_max
        self._n = n
        self._scale = n / math.sqrt(x_max)
        self._table = array("d", (((k / self._scale) ** 2) ** p for k in range(n + 1)))

    def __call__(self, x: float) -> float:
        a = -x if x < 0.0 else x
        if a > self._x_max:
            a = self._x_max
        pos = math.sqrt(a) * self._scale
        k = int(pos)
        if k >= self._n:
            k = self._n - 1
        t = self._table
        v = t[k] + (t[k + 1] - t[k]) * (pos - k)
        return -v if x < 0.0 else v
