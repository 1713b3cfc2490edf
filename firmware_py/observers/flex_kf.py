"""Twist-aware disturbance observer: a steady-state Kalman filter on the flexible joint.

State (seed 000 eq. 2.2 to 2.4 plus the disturbance as a random walk):

    x = [theta_M, omega_M, theta_L, omega_L, tau_d]   (+ tau_d' with ``rate_state``)
    J_M omega_M' = tau_M - tau_f - tau_s / i,   J_L omega_L' = tau_s - tau_d - tau_g
    tau_s = K_s (theta_M / i - theta_L) + c_s (omega_M / i - omega_L)
    tau_d' = n_d  (or tau_d'' = n_d with ``rate_state``)

Measured: the motor encoder and, when the load encoder is used, the load encoder; the noise of
each is its quantisation, lsb^2 / 12. Discretised with scipy.signal.cont2discrete (zero-order
hold on the inputs [tau_M - tau_f, tau_g]); process noise by Van Loan's method; the steady
state gain from scipy.linalg.solve_discrete_are at construction. Per tick: one prediction and
one correction with the fixed gain, in place.

Tuning, physical: ``torque_rate`` (N m/s) is how fast the disturbance may change (the RMS rate
of the random walk, the RMS rate of tau_d' with ``rate_state``, in N m/s^2 then), and
``motor_torque_noise`` (N m at the motor) the unmodelled motor-side torque (current noise,
friction and cogging error). A larger ``torque_rate`` follows an impact faster and is noisier.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, signal

from firmware_py.config import ControllerConfig
from firmware_py.fxmath import sat
from firmware_py.observers import ObserverInput
from firmware_py.observers.lpf_dob import TAU_D_BOUND

# default torque_rate (N m/s): with the 19-bit load encoder the filter can follow a 10 ms hand
# impact; from the 14-bit motor encoder alone, a faster filter is noise-dominated
RATE_LOAD_ENCODER = 2.0e4
RATE_MOTOR_ONLY = 3.0e3


@dataclass(slots=True)
class FlexKfState:
    x: array = field(default_factory=lambda: array("d"))  # state estimate
    p: array = field(default_factory=lambda: array("d"))  # prediction scratch


class FlexKf:
    """Steady-state Kalman filter on the four-state flexible joint plus the disturbance."""

    name = "flex_kf"

    def __init__(self, cfg: ControllerConfig, *, torque_rate: float | None = None,
                 motor_torque_noise: float = 2.0e-3, c_s: float = 0.0,
                 rate_state: bool = False, load_encoder: bool | None = None) -> None:
        m = cfg.model
        i, jm, jl, ks = m.ratio, m.j_m, m.j_l, m.k_s
        self.ratio = i
        self.use_load = cfg.loop.use_load_encoder if load_encoder is None else load_encoder
        if torque_rate is None:
            torque_rate = RATE_LOAD_ENCODER if self.use_load else RATE_MOTOR_ONLY
        n = 6 if rate_state else 5
        a = np.zeros((n, n))
        a[0, 1] = 1.0
        a[1, 0], a[1, 1] = -ks / (i * i * jm), -c_s / (i * i * jm)
        a[1, 2], a[1, 3] = ks / (i * jm), c_s / (i * jm)
        a[2, 3] = 1.0
        a[3, 0], a[3, 1] = ks / (i * jl), c_s / (i * jl)
        a[3, 2], a[3, 3] = -ks / jl, -c_s / jl
        a[3, 4] = -1.0 / jl
        if rate_state:
            a[4, 5] = 1.0
        b = np.zeros((n, 2))
        b[1, 0] = 1.0 / jm
        b[3, 1] = -1.0 / jl
        rows = [0, 2] if self.use_load else [0]
        c = np.zeros((len(rows), n))
        for r, k in enumerate(rows):
            c[r, k] = 1.0
        dt = cfg.dt
        ad, bd, _, _, _ = signal.cont2discrete((a, b, c, np.zeros((len(rows), 2))), dt)
        # noise densities: motor torque (white up to the loop rate) and the disturbance's drive,
        # whose per-tick change has the RMS torque_rate * dt
        qc = np.zeros((n, n))
        qc[1, 1] = (motor_torque_noise / jm) ** 2 * dt
        qc[n - 1, n - 1] = torque_rate**2 * dt
        qd = _van_loan(a, qc, dt)
        lsb_m = 2.0 * math.pi / m.motor_cpr
        lsb_l = 2.0 * math.pi / m.load_cpr
        rd = np.diag([lsb_m**2 / 12.0, lsb_l**2 / 12.0][: len(rows)])
        p = linalg.solve_discrete_are(ad.T, c.T, qd, rd)
        gain = p @ c.T @ np.linalg.inv(c @ p @ c.T + rd)
        self.dt = dt
        self.n = n
        self.rows = tuple(rows)
        self.ad = tuple(tuple(float(v) for v in row) for row in ad)
        self.bd = tuple(tuple(float(v) for v in row) for row in bd)
        self.gain = tuple(tuple(float(v) for v in row) for row in gain)
        # closed-loop error dynamics of the corrected estimate, (I - K C) A
        self.error_poles = np.linalg.eigvals((np.eye(n) - gain @ c) @ ad)

    def settle_time(self) -> float:
        """Five time constants of the slowest error pole (s)."""
        r = float(np.max(np.abs(self.error_poles)))
        return 5.0 * self.dt / -math.log(r)

    def init_state(self, inp: ObserverInput) -> FlexKfState:
        th_l = inp.theta_l if inp.theta_l == inp.theta_l else inp.theta_m / self.ratio
        x = array("d", [0.0] * self.n)
        x[0], x[2] = inp.theta_m, th_l
        return FlexKfState(x=x, p=array("d", [0.0] * self.n))

    def update(self, s: FlexKfState, inp: ObserverInput) -> float:
        # prediction x- = Ad x + Bd u, then correction x = x- + K (y - C x-)
        x, p, n, ad, bd = s.x, s.p, self.n, self.ad, self.bd
        u0 = inp.tau_m - inp.tau_f
        u1 = inp.tau_g
        for r in range(n):
            row = ad[r]
            acc = bd[r][0] * u0 + bd[r][1] * u1
            for k in range(n):
                acc += row[k] * x[k]
            p[r] = acc
        e0 = inp.theta_m - p[0]
        use_l = len(self.rows) == 2 and inp.theta_l == inp.theta_l
        e1 = inp.theta_l - p[2] if use_l else 0.0
        for r in range(n):
            g = self.gain[r]
            x[r] = p[r] + g[0] * e0 + (g[1] * e1 if use_l else 0.0)
        x[4] = sat(x[4], -TAU_D_BOUND, TAU_D_BOUND)
        return x[4]


def _van_loan(a: np.ndarray, qc: np.ndarray, dt: float) -> np.ndarray:
    """Discrete process noise of x' = A x + w, w white with density qc (Van Loan's method)."""
    n = a.shape[0]
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = -a
    big[:n, n:] = qc
    big[n:, n:] = a.T
    e = linalg.expm(big * dt)
    phi = e[n:, n:].T
    return phi @ e[:n, n:]
