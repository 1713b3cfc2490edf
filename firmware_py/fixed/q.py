"""Q formats and the saturating integer arithmetic of the fixed-point step.

Every signal is a 32-bit two's-complement word with a stated number of fraction bits
(``QFormat``). Products of a 32-bit signal and a 32-bit constant are formed in 64 bits and
shifted back with rounding, as a Cortex-M4 does with SMULL/SMLAL; sums of such products are
accumulated in 64 bits and saturated to 32 bits when stored. A constant is a ``Gain``: a 32-bit
mantissa and a right shift, chosen at construction from the float value, so every gain keeps 30
significant bits whatever its magnitude. Python integers are unbounded, so every bound is
checked explicitly: a result beyond its word is saturated (never wrapped) and counted in
``Alu.overflows``; a signal clamped at the edge of its format's range at the float boundary is
counted in ``Alu.saturations``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.errors import ConfigError

I32_MIN, I32_MAX = -(1 << 31), (1 << 31) - 1
I64_MIN, I64_MAX = -(1 << 63), (1 << 63) - 1
ONE_FRAC = 30  # fraction bits of dimensionless values (Q1.30)


@dataclass(frozen=True)
class QFormat:
    """A signed 32-bit word with ``frac`` fraction bits: value = word * 2**-frac."""

    name: str
    frac: int
    unit: str

    @property
    def lsb(self) -> float:
        return 2.0**-self.frac

    @property
    def max(self) -> float:
        return I32_MAX * self.lsb


@dataclass(frozen=True, slots=True)
class Gain:
    """A constant k as ``(c * x) >> s`` with rounding: c a 32-bit mantissa, s the shift."""

    c: int
    s: int


def gain(k: float, q_in: int, q_out: int) -> Gain:
    """The Gain that maps a word with ``q_in`` fraction bits times k to ``q_out`` bits."""
    if not math.isfinite(k):
        raise ConfigError(f"fixed point: a gain of {k} cannot be represented")
    if k == 0.0:
        return Gain(0, 0)
    m = k * 2.0 ** (q_out - q_in)  # the multiplier from word to word
    s = 30 - math.floor(math.log2(abs(m)))  # |c| in [2^30, 2^31)
    c = round(m * 2.0**s)
    if c > I32_MAX or c < I32_MIN:  # rounding up to 2^31
        s -= 1
        c = round(m * 2.0**s)
    if s < 0:
        raise ConfigError(f"fixed point: the gain {k:g} is beyond a 32-bit word between "
                          f"Q{q_in} and Q{q_out}")
    return Gain(c, s)


class Alu:
    """The saturating operations, with the counts of their overflows and saturations."""

    __slots__ = ("overflows", "saturations")

    def __init__(self) -> None:
        self.overflows = 0
        self.saturations = 0

    def sat32(self, v: int) -> int:
        """v as a 32-bit word (saturated and counted when beyond)."""
        if v > I32_MAX:
            self.overflows += 1
            return I32_MAX
        if v < I32_MIN:
            self.overflows += 1
            return I32_MIN
        return v

    def acc64(self, v: int) -> int:
        """v as a 64-bit accumulator (saturated and counted when beyond)."""
        if v > I64_MAX:
            self.overflows += 1
            return I64_MAX
        if v < I64_MIN:
            self.overflows += 1
            return I64_MIN
        return v

    def add(self, a: int, b: int) -> int:
        """Saturating 32-bit a + b."""
        return self.sat32(a + b)

    def sub(self, a: int, b: int) -> int:
        """Saturating 32-bit a - b."""
        return self.sat32(a - b)

    def mulg(self, g: Gain, x: int) -> int:
        """k * x for a Gain: 64-bit product, rounded shift, saturated to 32 bits."""
        return self.sat32(shr(g.c * x, g.s))

    def mul(self, a: int, b: int, s: int) -> int:
        """(a * b) >> s of two 32-bit words: 64-bit product, rounded, saturated to 32 bits."""
        return self.sat32(shr(a * b, s))


def shr(v: int, s: int) -> int:
    """Arithmetic right shift with round-half-up (ASR of v + 2^(s-1))."""
    return (v + (1 << (s - 1))) >> s if s > 0 else v


def to_word(v: float, frac: int, alu: Alu) -> int:
    """Boundary float -> word, rounded; beyond the format's range it saturates and counts."""
    w = round(v * (1 << frac))
    if w > I32_MAX:
        alu.saturations += 1
        return I32_MAX
    if w < I32_MIN:
        alu.saturations += 1
        return I32_MIN
    return w


def to_float(w: int, frac: int) -> float:
    """Boundary word -> float."""
    return w / (1 << frac)


# --- the format of every signal (docs/fixed-point.md lists ranges and resolutions) ---------

ANG_M = QFormat("motor angle", 17, "rad")  # +-16384 rad: the whole Feedback.MotorAngle range
# flex_kf's motor angle: +-2048 rad, beyond the overtravel fault (|theta_L| < 105 deg, i.e.
# 407 rad at the motor); an offset beyond it saturates and is counted
KF_ANG_M = QFormat("motor angle (flex_kf state)", 20, "rad")
SPD_M = QFormat("motor speed", 19, "rad/s")  # +-4096 rad/s
ANG_L = QFormat("link angle", 28, "rad")  # +-8 rad
SPD_L = QFormat("link speed", 25, "rad/s")  # +-64 rad/s
ACC_L = QFormat("link acceleration", 20, "rad/s^2")  # +-2048 rad/s^2
TQ_L = QFormat("link torque", 21, "N m")  # +-1024 N m (tau_d, tau_g, the impedance law)
TQ_M = QFormat("motor torque", 28, "N m")  # +-8 N m (tau_m, tau_f, the friction error)
MOM_L = QFormat("link momentum", 21, "N m s")  # +-1024 N m s (J omega_L of lpf_dob)
CUR = QFormat("current", 24, "A")  # +-128 A
UNIT = QFormat("dimensionless", ONE_FRAC, "")  # +-2 (cos, blends)


def word(v: float, fmt: QFormat) -> int:
    """A constant as a word of ``fmt`` (construction only; beyond the range is an error)."""
    w = round(v * (1 << fmt.frac))
    if not I32_MIN <= w <= I32_MAX:
        raise ConfigError(f"fixed point: {v:g} {fmt.unit} is beyond the {fmt.name} format "
                          f"(+-{fmt.max:g})")
    return w


def acc_terms(alu: Alu, gains: tuple[Gain, ...], xs, extra: int = 0) -> int:
    """sum_k gains[k] * xs[k] in a 64-bit accumulator, with ``extra`` more fraction bits than
    the output (each product rounded once to that)."""
    acc = 0
    for k in range(len(gains)):
        g, x = gains[k], xs[k]
        acc += shr(g.c * x, g.s - extra) if g.s >= extra else (g.c * x) << (extra - g.s)
    return alu.acc64(acc)
