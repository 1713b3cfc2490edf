"""Integer lookup tables: cos, and exp(-x^2) of the Stribeck curve.

Each table is built once from the float helper it replaces (``firmware_py.fxmath``,
``firmware_py.friction``) and read with one multiply, one shift and a linear interpolation.
"""

from __future__ import annotations

import math
from array import array

from firmware_py.fixed.q import ONE_FRAC, Alu, gain, shr
from firmware_py.friction import EXP_TABLE_N, EXP_TABLE_X_MAX
from firmware_py.fxmath import TWO_PI

POS_FRAC = 16  # fraction bits of a table position (interpolation weight)
_POS_MASK = (1 << POS_FRAC) - 1


def _q30(values: list[float]) -> array:
    return array("i", (round(v * (1 << ONE_FRAC)) for v in values))


def _interp(t: array, pos: int) -> int:
    k = pos >> POS_FRAC
    lo = t[k]
    return lo + shr((t[k + 1] - lo) * (pos & _POS_MASK), POS_FRAC)


class CosLut:
    """cos(theta) in Q1.30 for theta with ``q_in`` fraction bits (1024 entries, as
    ``fxmath.CosTable``); the index wraps by masking, so any angle needs no modulo."""

    __slots__ = ("_g", "_mask", "_t")

    def __init__(self, q_in: int, n: int = 1024) -> None:
        if n & (n - 1):
            raise ValueError("the cos table length must be a power of two")
        self._g = gain(n / TWO_PI, q_in, POS_FRAC)
        self._mask = (n << POS_FRAC) - 1
        self._t = _q30([math.cos(TWO_PI * k / n) for k in range(n + 1)])

    def __call__(self, alu: Alu, theta: int) -> int:
        return _interp(self._t, alu.mulg(self._g, theta) & self._mask)


class ExpNegSqLut:
    """exp(-x^2) in Q1.30 for x = k * a, a a word with ``q_in`` fraction bits, from the same
    301 points as ``friction.exp_neg_sq`` (0 at x >= 3)."""

    __slots__ = ("_end", "_g", "_t")

    def __init__(self, k: float, q_in: int) -> None:
        scale = EXP_TABLE_N / EXP_TABLE_X_MAX
        self._g = gain(k * scale, q_in, POS_FRAC)
        self._end = EXP_TABLE_N << POS_FRAC
        self._t = _q30([math.exp(-((i / scale) ** 2)) for i in range(EXP_TABLE_N + 1)])

    def __call__(self, alu: Alu, a: int) -> int:
        pos = alu.mulg(self._g, a)
        return 0 if pos >= self._end else _interp(self._t, pos)
