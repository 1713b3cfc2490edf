"""Twist-aware disturbance observer: a steady-state Kalman filter on the flexible joint.

State (seed 000 eq. 2.2 to 2.4 plus the disturbance as a random walk):

    x = [theta_M, omega_M, theta_L, omega_L, tau_d]   (+ tau_d' with ``rate_state``)
                                                       (+ tau_fe with the friction state)
    J_M omega_M' = tau_M - tau_f - tau_fe - tau_s / i,   J_L omega_L' = tau_s - tau_d - tau_g
    tau_s = K_s (theta_M / i - theta_L - b) + c_s (omega_M / i - omega_L)
    b = sat(theta_M / i - theta_L, -beta / 2, beta / 2)
    tau_d' = n_d  (or tau_d'' = n_d with ``rate_state``),   tau_fe' = n_f

Measured: the motor encoder and, when the load encoder is used, the load encoder. The motor
encoder's noise is its quantisation, lsb^2 / 12. The load encoder is weighed at ``load_noise``
counts rms (default ``LOAD_NOISE_COUNTS``): at a steady speed its counts per tick repeat in a
pattern of a few ticks, an error correlated over the pattern that a filter trusting the white
quantisation's 0.29 counts read as a link acceleration of +-1 to 3 N m. That ended a hand
impact's 5 % edge early and lumped its impulse into one tick. 3.3 counts (128 times that
variance) is the best trade of a scan over 1 to 512 times on 30 commissioned plants
(docs/commissioning.md). A resting encoder at a count edge is not that white
noise: it flickers between two counts, and the filter, which trusts the 19-bit load encoder,
read a one-tick flicker as a link acceleration (a 3.6 N m swing of the estimate at rest, over
the 4 N m threshold with 0.5 N m of model error). So the filter reads the load angle as the
last one moved into the count's cell [count, count + 1) lsb, where the true angle is: a
flicker between two counts moves it once, by at most one count (2.1 N m), onto the edge the
link rests at, then not at all. Discretised by ``zoh`` (scipy.signal.cont2discrete's
zero-order hold, on the inputs [tau_M - tau_f, tau_g, b]); process noise by Van Loan's
method; the steady state gain from scipy.linalg.solve_discrete_are at construction. Per tick:
one prediction and one correction with the fixed gain, in place. The prediction from tick k-1
to k uses the torque measured at tick k: the current loop settles well within a tick, so i_q
sampled at k is the torque applied over (k-1, k].

Gearbox play (``backlash`` beta, rad of total play at the output; ``model.backlash``, as
``jointsense characterise backlash`` measures it). The gearbox transmits no torque while its
twist is inside the play (eq. 2.4's dead zone), so the spring acts on the twist minus the part
b taken up by the play, b computed per tick from the estimated twist and fed to the model as a
known input. Without it, a joint that holds gravity or a push reads K_s beta / 2 = 1.45 N m too
much: the twist it measures includes half the play, which it took for spring torque (15.6 %
error on the 10 N m push).

Friction state (with the load encoder only; ``friction_rate`` N m/s at the motor, default
100 * stiction, i.e. the friction may swing by its breakaway value within 10 ms, as when the
motor crosses the feedforward's dead zone; 0 turns it off): tau_fe is the error of the
friction feedforward tau_f, a motor-side torque. With both encoders the twist tells it apart
from the link-side tau_d, so a friction error (the feedforward is 0 inside its dead zone, the
plant's friction differs from the nominal) is not booked as a disturbance. Without the load
encoder the two are not separately observable and the state is left out.

Tuning, physical: ``torque_rate`` (N m/s) is how fast the disturbance may change (the RMS rate
of the random walk, the RMS rate of tau_d' with ``rate_state``, in N m/s^2 then), and
``motor_torque_noise`` (N m at the motor) the unmodelled motor-side torque (current noise,
friction and cogging error). A larger ``torque_rate`` follows an impact faster and is noisier.
``c_s`` (N m s/rad) is the twist's structural damping, 0 by default: the nominal model has none.

Known limit: the free-hand contact is a step of the hand's damper force (C v r, about 21 N m
at 0.25 m/s) that decays within about 1 ms, while the link's own inertia takes it up. At 1 kHz
the encoders see only its impulse per tick, and the estimate follows the tick mean of the true
torque, not the 10 kHz peak: against the tick mean its peak is 9 % off on average and 16 % at
the worst of 8 sub-tick phases (``bench accuracy``), set by where the spike falls within the
tick (docs/metrics.md, sampling bound) and, through J_L alpha_L, by the model's link inertia.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.friction import feedforward_from_config
from firmware_py.fxmath import sat
from firmware_py.observers import ObserverInput
from firmware_py.observers.lpf_dob import TAU_D_BOUND

# default torque_rate (N m/s): with the 19-bit load encoder the filter can follow a 10 ms hand
# impact; from the 14-bit motor encoder alone, a faster filter is noise-dominated
RATE_LOAD_ENCODER = 2.0e4
RATE_MOTOR_ONLY = 3.0e3
FRICTION_RATE_S = 100.0  # friction_rate = this * stiction (N m/s at the motor)
FRICTION_ERROR_BOUND = 0.1  # N m at the motor, bound of the friction-error state
# load-encoder error the filter weighs (counts rms): 11 times the white quantisation's
LOAD_NOISE_COUNTS = 3.3


@dataclass(slots=True)
class FlexKfState:
    x: array = field(default_factory=lambda: array("d"))  # state estimate
    p: array = field(default_factory=lambda: array("d"))  # prediction scratch
    theta_l: float = math.nan  # load angle moved into the count's cell (rad)


class FlexKf:
    """Steady-state Kalman filter on the four-state flexible joint plus the disturbance."""

    name = "flex_kf"
    # N m, lowest collision threshold its noise allows: with the motor encoder alone the
    # estimate holds with 2.1 N m rms and 8.6 N m peaks (demo, no contact), so peak + 1 rms
    FLOOR_WITHOUT_LOAD_ENCODER = 11.0

    def __init__(self, cfg: ControllerConfig, *, torque_rate: float | None = None,
                 motor_torque_noise: float = 2.0e-3, c_s: float = 0.0,
                 rate_state: bool = False, load_encoder: bool | None = None,
                 backlash: float | None = None, friction_rate: float | None = None,
                 load_noise: float | None = None) -> None:
        m = cfg.model
        i, jm, jl, ks = m.ratio, m.j_m, m.j_l, m.k_s
        self.ratio = i
        self.use_load = cfg.loop.use_load_encoder if load_encoder is None else load_encoder
        self.detection_floor = 0.0 if self.use_load else self.FLOOR_WITHOUT_LOAD_ENCODER
        if torque_rate is None:
            torque_rate = RATE_LOAD_ENCODER if self.use_load else RATE_MOTOR_ONLY
        if backlash is None:
            backlash = m.backlash
        if load_noise is None:
            load_noise = LOAD_NOISE_COUNTS
        if friction_rate is None:
            stiction = feedforward_from_config(cfg.friction).stiction  # the fitted one, if any
            friction_rate = FRICTION_RATE_S * stiction if self.use_load else 0.0
        fric = self.use_load and friction_rate > 0.0
        n = 5 + (1 if rate_state else 0) + (1 if fric else 0)
        i_d = 4
        i_f = n - 1 if fric else -1
        a = np.zeros((n, n))
        a[0, 1] = 1.0
        a[1, 0], a[1, 1] = -ks / (i * i * jm), -c_s / (i * i * jm)
        a[1, 2], a[1, 3] = ks / (i * jm), c_s / (i * jm)
        a[2, 3] = 1.0
        a[3, 0], a[3, 1] = ks / (i * jl), c_s / (i * jl)
        a[3, 2], a[3, 3] = -ks / jl, -c_s / jl
        a[3, i_d] = -1.0 / jl
        if rate_state:
            a[i_d, 5] = 1.0
        if fric:
            a[1, i_f] = -1.0 / jm
        # inputs: [tau_M - tau_f, tau_g, b], b the part of the twist taken up by the play
        b = np.zeros((n, 3))
        b[1, 0] = 1.0 / jm
        b[3, 1] = -1.0 / jl
        b[1, 2], b[3, 2] = ks / (i * jm), -ks / jl
        rows = [0, 2] if self.use_load else [0]
        c = np.zeros((len(rows), n))
        for r, k in enumerate(rows):
            c[r, k] = 1.0
        dt = cfg.dt
        ad, bd = zoh(a, b, dt)
        # noise densities: motor torque (white up to the loop rate) and the disturbance's drive,
        # whose per-tick change has the RMS torque_rate * dt
        qc = np.zeros((n, n))
        qc[1, 1] = (motor_torque_noise / jm) ** 2 * dt
        qc[5 if rate_state else i_d, 5 if rate_state else i_d] = torque_rate**2 * dt
        if fric:
            qc[i_f, i_f] = friction_rate**2 * dt
        qd = _van_loan(a, qc, dt)
        qd = 0.5 * (qd + qd.T)  # symmetric, as a covariance is, to rounding
        lsb_m = 2.0 * math.pi / m.motor_cpr
        lsb_l = 2.0 * math.pi / m.load_cpr
        rd = np.diag([lsb_m**2 / 12.0, (load_noise * lsb_l) ** 2][: len(rows)])
        from scipy import linalg  # design only; scipy.linalg alone, not scipy.signal

        try:
            p = linalg.solve_discrete_are(ad.T, c.T, qd, rd)
            gain = p @ c.T @ np.linalg.inv(c @ p @ c.T + rd)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ConfigError(f"observer flex_kf: this model (model.k_s, j_m, j_l, ratio) "
                              f"gives no steady-state Kalman gain at the loop rate ({exc})"
                              ) from None
        if not np.all(np.isfinite(gain)):
            raise ConfigError("observer flex_kf: this model (model.k_s, j_m, j_l, ratio) gives "
                              "no finite Kalman gain at the loop rate")
        self.dt = dt
        self.n = n
        self.i_f = i_f
        self.half_bl = 0.5 * backlash
        self.lsb_l = lsb_l
        self.inv_ratio = 1.0 / i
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
        return FlexKfState(x=x, p=array("d", [0.0] * self.n), theta_l=inp.theta_l)

    def update(self, s: FlexKfState, inp: ObserverInput) -> float:
        # prediction x- = Ad x + Bd u, then correction x = x- + K (y - C x-)
        x, p, n = s.x, s.p, self.n
        ad, bd = self.ad, self.bd
        u0 = inp.tau_m - inp.tau_f
        u1 = inp.tau_g
        # backlash: the twist inside the play carries no torque (the plant's eq. 2.4 dead zone)
        h = self.half_bl
        u2 = sat(x[0] * self.inv_ratio - x[2], -h, h)
        for r in range(n):
            row = ad[r]
            b = bd[r]
            acc = b[0] * u0 + b[1] * u1 + b[2] * u2
            for k in range(n):
                acc += row[k] * x[k]
            p[r] = acc
        e0 = inp.theta_m - p[0]
        use_l = len(self.rows) == 2 and inp.theta_l == inp.theta_l
        e1 = 0.0
        if use_l:  # the true angle is in the count's cell [th, th + lsb): the last angle,
            th, y = inp.theta_l, s.theta_l  # moved into it (the count before the first)
            y = th if y != y else min(max(y, th), th + self.lsb_l)
            s.theta_l = y
            e1 = y - p[2]
        for r in range(n):
            g = self.gain[r]
            x[r] = p[r] + g[0] * e0 + (g[1] * e1 if use_l else 0.0)
        x[4] = sat(x[4], -TAU_D_BOUND, TAU_D_BOUND)
        if self.i_f >= 0:
            x[self.i_f] = sat(x[self.i_f], -FRICTION_ERROR_BOUND, FRICTION_ERROR_BOUND)
        return x[4]


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold (Ad, Bd): the one matrix exponential scipy.signal.cont2discrete's
    'zoh' method takes, without importing scipy.signal."""
    from scipy import linalg

    n, m = b.shape
    em = np.zeros((n + m, n + m))
    em[:n, :n], em[:n, n:] = a, b
    ms = linalg.expm(dt * em)[:n, :]
    return ms[:, :n], ms[:, n:]


def _van_loan(a: np.ndarray, qc: np.ndarray, dt: float) -> np.ndarray:
    """Discrete process noise of x' = A x + w, w white with density qc (Van Loan's method)."""
    from scipy import linalg

    n = a.shape[0]
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = -a
    big[:n, n:] = qc
    big[n:, n:] = a.T
    e = linalg.expm(big * dt)
    phi = e[n:, n:].T
    return phi @ e[:n, n:]
