"""Fixed-point twins of the friction feedforward and of the lpf_dob and flex_kf observers.

Each is built from its float counterpart (the design, filter coefficients and Kalman gain come
from there) and only its per-tick arithmetic is integer. Formats: ``firmware_py.fixed.q``.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.fixed.lut import ExpNegSqLut
from firmware_py.fixed.q import (
    ANG_L,
    ANG_M,
    KF_ANG_M,
    MOM_L,
    SPD_L,
    SPD_M,
    TQ_L,
    TQ_M,
    UNIT,
    Alu,
    Gain,
    acc_terms,
    gain,
    shr,
    word,
)
from firmware_py.friction import FrictionFeedforward
from firmware_py.fxmath import sat
from firmware_py.observers.flex_kf import FRICTION_ERROR_BOUND, FlexKf
from firmware_py.observers.iir import Iir
from firmware_py.observers.lpf_dob import TAU_D_BOUND, LpfDob

IIR_EXTRA = 16  # extra fraction bits of the 64-bit filter memories
KF_EXTRA = 16  # extra fraction bits of flex_kf's 64-bit prediction accumulators
INNOV_EXTRA = 8  # extra fraction bits of its 32-bit innovations (motor +-8 rad, load +-31 mrad)
M_SHIFT = KF_ANG_M.frac - ANG_M.frac


@dataclass(slots=True)
class FixedInput:
    """What an observer sees at a tick, as words (``ObserverInput`` in fixed point)."""

    tau_m: int = 0  # TQ_M
    theta_m: int = 0  # ANG_M
    omega_m: int = 0  # SPD_M
    theta_l: int = 0  # ANG_L, valid when has_l
    has_l: bool = False
    tau_f: int = 0  # TQ_M
    tau_g: int = 0  # TQ_L

    def set_between(self, alu: Alu, a: FixedInput, b: FixedInput, j: int, n: int,
                    tick_m: Gain, tick_l: Gain) -> None:
        """Overwrite with lost tick ``j`` of the ``n`` from ``a`` to ``b``, as
        ``ObserverInput.set_between``; ``tick_m`` and ``tick_l`` turn a motor speed into a
        tick's travel at the motor and at the link. One integer division, for j / n."""
        u = UNIT.frac
        f = (j << u) // n
        f2 = alu.mul(f, f, u)
        f3 = alu.mul(f2, f, u)
        h01, h10, h11 = 3 * f2 - 2 * f3, f3 - 2 * f2 + f, f3 - f2
        wa, wb = a.omega_m, b.omega_m
        self.tau_m = alu.sat32(a.tau_m + alu.mul(f, b.tau_m - a.tau_m, u))
        self.theta_m = alu.sat32(a.theta_m + alu.mul(h01, b.theta_m - a.theta_m, u)
                                 + alu.mul(h10, alu.mulg(tick_m, wa) * n, u)
                                 + alu.mul(h11, alu.mulg(tick_m, wb) * n, u))
        self.omega_m = alu.sat32(wa + alu.mul(f, wb - wa, u))
        self.has_l = a.has_l and b.has_l
        self.theta_l = alu.sat32(a.theta_l + alu.mul(h01, b.theta_l - a.theta_l, u)
                                 + alu.mul(h10, alu.mulg(tick_l, wa) * n, u)
                                 + alu.mul(h11, alu.mulg(tick_l, wb) * n, u)) if self.has_l else 0
        self.tau_f = alu.sat32(a.tau_f + alu.mul(f, b.tau_f - a.tau_f, u))
        self.tau_g = alu.sat32(a.tau_g + alu.mul(f, b.tau_g - a.tau_g, u))

    def copy_from(self, b: FixedInput) -> None:
        """Overwrite with ``b``, field by field."""
        self.tau_m, self.theta_m, self.omega_m = b.tau_m, b.theta_m, b.omega_m
        self.theta_l, self.has_l = b.theta_l, b.has_l
        self.tau_f, self.tau_g = b.tau_f, b.tau_g


class FixedFriction:
    """``FrictionFeedforward.torque`` + ``spring_torque``: SPD_M, ANG_M in, TQ_M out."""

    def __init__(self, ff: FrictionFeedforward) -> None:
        self.enabled = ff.enabled
        self.stribeck = ff.model == "stribeck"
        self.dead_zone = word(ff.dead_zone, SPD_M)
        self.blend_end = word(2.0 * ff.dead_zone, SPD_M)
        self.coulomb = word(ff.coulomb, TQ_M)
        self.delta = word(ff.stiction - ff.coulomb, TQ_M)
        self.exp = ExpNegSqLut(1.0 / ff.stribeck_speed, SPD_M.frac)
        self.viscous = gain(ff.viscous, SPD_M.frac, TQ_M.frac)
        self.quadratic = gain(ff.quadratic, SPD_M.frac, TQ_M.frac)
        self.inv_dz = gain(1.0 / ff.dead_zone if ff.dead_zone > 0 else 0.0, SPD_M.frac,
                           UNIT.frac)
        self.spring = gain(ff.spring_rate, ANG_M.frac, TQ_M.frac)
        self.theta_0 = word(ff.theta_0, ANG_M)

    def torque(self, alu: Alu, omega_m: int, theta_m: int) -> int:
        """Friction feedforward at the motor (seed 002 eq. 16, seed 003 eq. 3, dead-zone blend
        of seed 000 sec. 2.4.3), plus the spring-rate term."""
        if not self.enabled:
            return 0
        spring = alu.mulg(self.spring, alu.sub(theta_m, self.theta_0)) if self.spring.c else 0
        a = -omega_m if omega_m < 0 else omega_m
        if a <= self.dead_zone:
            return spring
        level = self.coulomb
        if self.stribeck:
            level = alu.add(level, alu.mul(self.delta, self.exp(alu, a), UNIT.frac))
        slope = alu.add(alu.mulg(self.viscous, a),
                        alu.mul(alu.mulg(self.quadratic, a), a, SPD_M.frac))
        mag = alu.add(level, slope)
        if a < self.blend_end:
            mag = alu.mul(mag, alu.mulg(self.inv_dz, a - self.dead_zone), UNIT.frac)
        return alu.add(mag if omega_m > 0 else -mag, spring)


class FixedIir:
    """``Iir`` in transposed direct form II: 32-bit input and output, 64-bit memories with
    ``IIR_EXTRA`` more fraction bits than the output."""

    def __init__(self, iir: Iir, q_in: int, q_out: int) -> None:
        qz = q_out + IIR_EXTRA
        self.n = len(iir.b) - 1
        self.b = tuple(gain(v, q_in, qz) for v in iir.b)
        self.a = tuple(gain(v, q_out, qz) for v in iir.a)
        self.zi = tuple(gain(v, q_in, qz) for v in iir.memory(1.0))

    def memory(self, x0: int) -> array:
        """Memories at the steady state of the constant input word x0."""
        return array("q", (shr(g.c * x0, g.s) for g in self.zi))

    def step(self, alu: Alu, z: array, x: int) -> int:
        b, a, n = self.b, self.a, self.n
        y = alu.sat32(shr(alu.acc64(shr(b[0].c * x, b[0].s) + (z[0] if n else 0)), IIR_EXTRA))
        for k in range(n):
            nxt = z[k + 1] if k + 1 < n else 0
            z[k] = alu.acc64(shr(b[k + 1].c * x, b[k + 1].s) - shr(a[k + 1].c * y, a[k + 1].s)
                             + nxt)
        return y


@dataclass(slots=True)
class FixedLpfDobState:
    zq: array = field(default_factory=lambda: array("q"))
    zd: array = field(default_factory=lambda: array("q"))


class FixedLpfDob:
    """``LpfDob`` (seed 000 eq. 3.6): tau_d hat = Q u - Q s (J omega_L), in TQ_L."""

    def __init__(self, cfg: ControllerConfig) -> None:
        f = LpfDob(cfg)
        self.name = f.name
        self.ratio = gain(f.ratio, TQ_M.frac, TQ_L.frac)
        self.momentum = gain(f.j / f.ratio, SPD_M.frac, MOM_L.frac)
        self.q = FixedIir(f.q, TQ_L.frac, TQ_L.frac)
        self.qs = FixedIir(f.qs, MOM_L.frac, TQ_L.frac)
        self.bound = word(TAU_D_BOUND, TQ_L)

    def _u(self, alu: Alu, inp: FixedInput) -> int:
        return alu.sub(alu.mulg(self.ratio, alu.sub(inp.tau_m, inp.tau_f)), inp.tau_g)

    def init_state(self, alu: Alu, inp: FixedInput) -> FixedLpfDobState:
        return FixedLpfDobState(zq=self.q.memory(self._u(alu, inp)),
                                zd=self.qs.memory(alu.mulg(self.momentum, inp.omega_m)))

    def update(self, alu: Alu, s: FixedLpfDobState, inp: FixedInput) -> int:
        y = self.q.step(alu, s.zq, self._u(alu, inp))
        v = self.qs.step(alu, s.zd, alu.mulg(self.momentum, inp.omega_m))
        return sat(alu.sub(y, v), -self.bound, self.bound)


@dataclass(slots=True)
class FixedFlexKfState:
    x: array = field(default_factory=lambda: array("i"))  # 32-bit states
    p: array = field(default_factory=lambda: array("q"))  # 64-bit prediction scratch
    u: array = field(default_factory=lambda: array("q", [0, 0, 0]))  # the inputs' scratch
    theta_l: int = 0  # ANG_L, the load angle moved into the count's cell (FlexKf's)
    has_l: bool = False


class FixedFlexKf:
    """``FlexKf``'s prediction and fixed-gain correction (seed 000 eq. 2.2 to 2.4) on
    32-bit states: theta_M KF_ANG_M, omega_M SPD_M, theta_L ANG_L, omega_L SPD_L, tau_d TQ_L and,
    with the friction state, tau_fe TQ_M; inputs [tau_M - tau_f TQ_M, tau_g TQ_L, b ANG_L]."""

    def __init__(self, cfg: ControllerConfig) -> None:
        f = FlexKf(cfg)
        fmt = [KF_ANG_M.frac, SPD_M.frac, ANG_L.frac, SPD_L.frac, TQ_L.frac]
        if f.n == 6 and f.i_f == 5:
            fmt.append(TQ_M.frac)
        elif f.n != 5:
            raise ConfigError("fixed point: flex_kf with a rate state is not available")
        self.name = f.name
        self.n, self.i_f = f.n, f.i_f
        self.use_l = len(f.rows) == 2
        ufmt = (TQ_M.frac, TQ_L.frac, ANG_L.frac)
        self.ad = tuple(tuple(gain(v, fmt[k], fmt[r]) for k, v in enumerate(row))
                        for r, row in enumerate(f.ad))
        self.bd = tuple(tuple(gain(v, ufmt[j], fmt[r]) for j, v in enumerate(row))
                        for r, row in enumerate(f.bd))
        qe_m, qe_l = KF_ANG_M.frac + INNOV_EXTRA, ANG_L.frac + INNOV_EXTRA
        self.k_m = tuple(gain(g[0], qe_m, fmt[r] + KF_EXTRA) for r, g in enumerate(f.gain))
        self.k_l = tuple(gain(g[1], qe_l, fmt[r] + KF_EXTRA) if self.use_l else gain(0.0, 0, 0)
                         for r, g in enumerate(f.gain))
        self.half_bl = word(f.half_bl, ANG_L)
        self.lsb_l = word(f.lsb_l, ANG_L)
        self.inv_ratio = gain(f.inv_ratio, KF_ANG_M.frac, ANG_L.frac)
        self.inv_ratio_in = gain(f.inv_ratio, ANG_M.frac, ANG_L.frac)
        self.bound = word(TAU_D_BOUND, TQ_L)
        self.fric_bound = word(FRICTION_ERROR_BOUND, TQ_M)

    def init_state(self, alu: Alu, inp: FixedInput) -> FixedFlexKfState:
        x = array("i", [0] * self.n)
        x[0] = alu.sat32(inp.theta_m << M_SHIFT)
        x[2] = inp.theta_l if inp.has_l else alu.mulg(self.inv_ratio_in, inp.theta_m)
        return FixedFlexKfState(x=x, p=array("q", [0] * self.n), theta_l=inp.theta_l,
                                has_l=inp.has_l)

    def update(self, alu: Alu, s: FixedFlexKfState, inp: FixedInput) -> int:
        x, p, u = s.x, s.p, s.u
        ext = KF_EXTRA
        u[0] = alu.sub(inp.tau_m, inp.tau_f)
        u[1] = inp.tau_g
        u[2] = sat(alu.sub(alu.mulg(self.inv_ratio, x[0]), x[2]), -self.half_bl, self.half_bl)
        for r in range(self.n):  # x- = Ad x + Bd u, kept with KF_EXTRA more bits
            p[r] = alu.acc64(acc_terms(alu, self.ad[r], x, ext)
                             + acc_terms(alu, self.bd[r], u, ext))
        cut = ext - INNOV_EXTRA  # the innovations as 32-bit words
        e0 = alu.sat32(shr((inp.theta_m << (ext + M_SHIFT)) - p[0], cut))
        use_l = self.use_l and inp.has_l
        e1 = 0
        if use_l:  # as FlexKf: the last load angle, moved into the count's cell
            th = inp.theta_l
            y = sat(s.theta_l, th, alu.add(th, self.lsb_l)) if s.has_l else th
            s.theta_l, s.has_l = y, True
            e1 = alu.sat32(shr((y << ext) - p[2], cut))
        for r in range(self.n):  # x = x- + K (y - C x-), rounded once into the 32-bit state
            km, kl = self.k_m[r], self.k_l[r]
            acc = p[r] + shr(km.c * e0, km.s) + (shr(kl.c * e1, kl.s) if use_l else 0)
            x[r] = alu.sat32(shr(alu.acc64(acc), ext))
        x[4] = sat(x[4], -self.bound, self.bound)
        if self.i_f >= 0:
            x[self.i_f] = sat(x[self.i_f], -self.fric_bound, self.fric_bound)
        return x[4]
