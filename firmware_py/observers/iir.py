"""One discrete IIR filter b(z)/a(z), designed once, stepped per tick without allocation.

Transposed direct form II: the filter's memory is an ``array('d')`` owned by the observer's
state, so the same coefficients serve any number of states (one per controller state).
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence


class Iir:
    """Coefficients of y = b(z)/a(z) x, normalised to a[0] = 1."""

    __slots__ = ("_a", "_b", "_n", "_zi")

    def __init__(self, b: Sequence[float], a: Sequence[float]) -> None:
        a0 = float(a[0])
        n = max(len(a), len(b))
        bb = [float(v) / a0 for v in b] + [0.0] * (n - len(b))
        aa = [float(v) / a0 for v in a] + [0.0] * (n - len(a))
        self._b = tuple(bb)  # tuples: indexing them makes no float object, unlike an array
        self._a = tuple(aa)
        self._n = n - 1
        # memory of the steady state for a unit constant input (zeros if the DC gain is infinite)
        from scipy import signal  # design only, imported when a filter is built

        zi = signal.lfilter_zi(bb, aa) if abs(sum(aa)) > 1e-12 else [0.0] * self._n
        self._zi = array("d", (float(v) for v in zi))

    @classmethod
    def bilinear(cls, num: Sequence[float], den: Sequence[float], fs: float) -> Iir:
        """The bilinear (Tustin) transform of the continuous num(s)/den(s) at rate fs."""
        from scipy import signal

        b, a = signal.bilinear(num, den, fs=fs)
        return cls(b, a)

    @property
    def b(self) -> tuple[float, ...]:
        return self._b

    @property
    def a(self) -> tuple[float, ...]:
        return self._a

    def memory(self, x0: float = 0.0) -> array:
        """Fresh filter memory at the steady state of a constant input x0."""
        return array("d", (v * x0 for v in self._zi))

    def hold_output(self, z: array, y0: float) -> None:
        """Overwrite ``z`` with the rest state of output y0 under zero input, in place; only an
        integrating filter (a pole at z = 1, 1 + sum(a[1:]) = 0) has one."""
        a, acc = self._a, 0.0
        for k in range(self._n - 1, -1, -1):
            acc -= a[k + 1] * y0
            z[k] = acc

    def step(self, z: array, x: float) -> float:
        """Filter one sample x, updating the memory z in place; returns y. Orders 1 and 2,
        every filter of the step, are unrolled (the same operations in the same order)."""
        b, a, n = self._b, self._a, self._n
        if n == 1:
            y = b[0] * x + z[0]
            z[0] = b[1] * x - a[1] * y
            return y
        if n == 2:
            y = b[0] * x + z[0]
            z[0] = b[1] * x - a[1] * y + z[1]
            z[1] = b[2] * x - a[2] * y
            return y
        y = b[0] * x + (z[0] if n else 0.0)
        for k in range(n - 1):
            z[k] = b[k + 1] * x - a[k + 1] * y + z[k + 1]
        if n:
            z[n - 1] = b[n] * x - a[n] * y
        return y
