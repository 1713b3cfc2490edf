"""Friction, inertia and stiction characterisation fits (pure: arrays in, results out).

Models (names as in the results file of ``firmware_py.friction``), torque tau at speed w:

- ``coulomb_viscous``: tau = coulomb*sign(w) + viscous*w                       (k = 2, linear)
- ``stribeck``:        tau = viscous*w + (coulomb + (stiction - coulomb)*exp(-(w/ws)^2))*sign(w)
                       (seed 002 eq. 16, k = 4, nonlinear least squares)
- ``quadratic``:       tau = quadratic*|w|*w + spring_rate*(theta - theta_0) + coulomb*sign(w)
                       [+ viscous*w]  (seed 003 eq. 3, k = 4, or 5 with the viscous term)

Linear models are solved by bounded linear least squares (``scipy.optimize.lsq_linear``,
magnitudes >= 0), the Stribeck model by ``scipy.optimize.least_squares``. Standard errors come
from the covariance s^2 (J^T J)^-1, s^2 = RSS/(n - k), with J the Jacobian at the solution (an
unidentifiable direction gives inf). AIC = n ln(RSS/n) + 2k.

scipy is imported where a fit runs: every command line builds its parser from these modules.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_py.errors import JointsenseError
from firmware_py.friction import FrictionParams

AIC_MARGIN = 2.0  # models within this much of the lowest AIC count as equally supported
LOAD_LOSS_T = 4.0  # standard errors that make a load-dependent friction (mesh loss) a note


class FitError(JointsenseError):
    """The data cannot support the requested fit (too few points, no motion, collinear)."""


@dataclass(frozen=True)
class FitResult:
    """One fit: parameters and standard errors by name, and its goodness on the fitted data."""

    model: str
    params: dict[str, float]
    stderr: dict[str, float]
    r2: float
    rmse: float
    n: int
    k: int
    aic: float
    rss: float

    def predict(self, w: Any, theta: Any = None) -> np.ndarray:
        """The fitted friction torque at speeds ``w`` (and angles ``theta`` for quadratic)."""
        return model_torque(self.model, self.params, w, theta)

    def stats(self) -> dict[str, Any]:
        return {"n": int(self.n), "k": int(self.k), "r2": float(self.r2),
                "rmse": float(self.rmse), "aic": float(self.aic)}

    def to_params(self, side: str = "motor", ratio: float = 1.0) -> FrictionParams:
        """The results-file parameters of a friction fit (not of an inertia fit)."""
        if self.model not in ("coulomb_viscous", "stribeck", "quadratic"):
            raise FitError(f"a {self.model} fit has no friction parameters")
        p = {k: float(v) for k, v in self.params.items()}
        if self.model != "stribeck":
            p.setdefault("stiction", p["coulomb"])  # no Stribeck peak
        return FrictionParams(model=self.model, side=side, ratio=ratio, **p)  # type: ignore[arg-type]


def fit_info(chosen: FitResult, candidates: Mapping[str, FitResult] | None = None
             ) -> dict[str, Any]:
    """The ``fit_info`` dict for ``firmware_py.friction.write_results``."""
    info: dict[str, Any] = chosen.stats()
    info["stderr"] = {k: float(v) for k, v in chosen.stderr.items()}
    if candidates:
        info["candidates"] = {name: r.stats() for name, r in candidates.items()}
    return info


# --- helpers -----------------------------------------------------------------------------------


def _arr(*xs: Any) -> list[np.ndarray]:
    out = [np.asarray(x, dtype=float).ravel() for x in xs]
    n = out[0].size
    for a in out:
        if a.size != n:
            raise FitError("input arrays differ in length")
        if not np.all(np.isfinite(a)):
            raise FitError("input contains nan or inf")
    return out


def _cov_stderr(jac: np.ndarray, rss: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Covariance and standard errors s^2 (J^T J)^-1, columns scaled first; inf if unidentified."""
    k = jac.shape[1]
    s2 = rss / max(n - k, 1)
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0] = 1.0
    _, sv, vt = np.linalg.svd(jac / scale, full_matrices=False)
    tiny = sv <= sv.max() * 1e-9 if sv.size and sv.max() > 0 else np.ones_like(sv, bool)
    inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, sv) ** 2)
    cov = (vt.T * inv) @ vt * s2 / np.outer(scale, scale)
    bad = (np.abs(vt[tiny]) > 1e-6).any(axis=0) if tiny.any() else np.zeros(k, bool)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    se[bad] = np.inf
    return cov, se


def _goodness(model: str, names: list[str], p: np.ndarray, se: np.ndarray, y: np.ndarray,
              resid: np.ndarray) -> FitResult:
    n, k = y.size, len(names)
    rss = float(resid @ resid)
    tss = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - rss / tss if tss > 0 else (1.0 if rss == 0 else 0.0)
    aic = n * math.log(max(rss, 1e-300) / n) + 2 * k
    return FitResult(model=model, params={a: float(b) for a, b in zip(names, p, strict=True)},
                     stderr={a: float(b) for a, b in zip(names, se, strict=True)},
                     r2=r2, rmse=math.sqrt(rss / n), n=n, k=k, aic=aic, rss=rss)


def _linear(model: str, names: list[str], x: np.ndarray, y: np.ndarray,
            lower: list[float]) -> tuple[FitResult, np.ndarray]:
    from scipy.optimize import lsq_linear
    n, k = x.shape
    if n <= k:
        raise FitError(f"{model}: {n} points cannot fit {k} parameters")
    scale = np.linalg.norm(x, axis=0)
    scale[scale == 0] = 1.0
    res = lsq_linear(x / scale, y, bounds=(np.asarray(lower) * scale, np.inf),
                     lsmr_tol="auto", method="bvls")
    p = res.x / scale
    resid = y - x @ p
    cov, se = _cov_stderr(x, float(resid @ resid), n)
    return _goodness(model, names, p, se, y, resid), cov


def model_torque(model: str, params: Mapping[str, float], w: Any, theta: Any = None
                 ) -> np.ndarray:
    """Friction torque of a named model (vectorised; the fits' model functions)."""
    w = np.asarray(w, dtype=float)
    g = params.get
    tau = g("coulomb", 0.0) * np.sign(w) + g("viscous", 0.0) * w
    if model == "stribeck":
        ws = params["stribeck_speed"]
        tau = tau + (params["stiction"] - params["coulomb"]) * np.exp(-((w / ws) ** 2)) * np.sign(w)
    elif model == "quadratic":
        tau = tau + g("quadratic", 0.0) * np.abs(w) * w
        if g("spring_rate", 0.0):
            if theta is None:
                raise FitError("the quadratic model needs theta")
            tau = tau + params["spring_rate"] * (np.asarray(theta, float) - g("theta_0", 0.0))
    elif model != "coulomb_viscous":
        raise FitError(f"unknown friction model '{model}'")
    return tau


# --- friction fits -----------------------------------------------------------------------------


def fit_coulomb_viscous(w: Any, tau: Any) -> FitResult:
    """tau = coulomb*sign(w) + viscous*w, both >= 0."""
    w, tau = _arr(w, tau)
    x = np.column_stack([np.sign(w), w])
    return _linear("coulomb_viscous", ["coulomb", "viscous"], x, tau, [0.0, 0.0])[0]


def fit_stribeck(w: Any, tau: Any, allow_dip: bool = False) -> FitResult:
    """Seed 002 eq. 16 by nonlinear least squares, started from the Coulomb-viscous fit.

    stiction and stribeck_speed are poorly identifiable, so they are bounded: stribeck_speed
    within [0.5 min|w|, max|w|] over the nonzero speeds (outside it the exponential is flat or
    zero over the data), stiction within [coulomb, 2 max|tau|]: a breakaway hump, as the
    plant model requires (a fit free to dip below Coulomb turns a grid that starts above the
    Stribeck speed into a spurious low-speed dip). ``allow_dip`` admits stiction below Coulomb,
    as in seed 002's own identification. Several starts over stribeck_speed
    (log-spaced in that range) guard against local minima; the lowest cost wins.
    """
    from scipy.optimize import least_squares
    w, tau = _arr(w, tau)
    a = np.abs(w[w != 0])
    if a.size < 6:
        raise FitError("stribeck: needs at least 6 points at nonzero speed")
    cv = fit_coulomb_viscous(w, tau)
    lo_ws, hi_ws = 0.5 * a.min(), a.max()
    if not hi_ws > lo_ws:
        raise FitError("stribeck: needs a range of speeds")
    tmax = float(np.abs(tau).max())
    sgn = np.sign(w)

    def resid(p: np.ndarray) -> np.ndarray:
        sigma, tc, hump, ws = p  # stiction = tc + hump, hump >= 0
        return sigma * w + (tc + hump * np.exp(-((w / ws) ** 2))) * sgn - tau

    slow = np.abs(w) <= np.quantile(a, 0.1)
    slow &= w != 0
    ts0 = float(np.mean(np.abs(tau[slow]) - cv.params["viscous"] * np.abs(w[slow])))
    lower = [0.0, 0.0, -2.0 * tmax if allow_dip else 0.0, lo_ws]
    upper = [np.inf, np.inf, max(2.0 * tmax, 1e-12), hi_ws]
    best = None
    for ws0 in np.geomspace(lo_ws * 1.01, hi_ws * 0.99, 7):
        p0 = np.array([cv.params["viscous"], cv.params["coulomb"],
                       min(max(ts0 - cv.params["coulomb"], lower[2]), upper[2] * 0.999), ws0])
        r = least_squares(resid, p0, bounds=(lower, upper), x_scale="jac",
                          xtol=1e-12, ftol=1e-12, gtol=1e-12)
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None
    res = -best.fun
    cov, se = _cov_stderr(best.jac, float(res @ res), w.size)
    x = best.x.copy()
    x[2] += x[1]  # back to stiction = coulomb + hump
    if np.isfinite(se[1]) and np.isfinite(se[2]):
        se[2] = float(np.sqrt(max(cov[1, 1] + cov[2, 2] + 2.0 * cov[1, 2], 0.0)))
    names = ["viscous", "coulomb", "stiction", "stribeck_speed"]
    return _goodness("stribeck", names, x, se, tau, res)


def fit_quadratic_spring(w: Any, theta: Any, tau: Any, viscous: bool | None = None,
                         theta_0: float | None = None, spring: bool = True) -> FitResult:
    """Seed 003 eq. 3: tau = c_v|w|w + c_e(theta - theta_0) + c_u sign(w) [+ sigma w].

    Solved as a linear problem in (c_v, c_e, b, c_u[, sigma]) with b = -c_e theta_0, so
    theta_0 = -b/c_e (standard error by the delta method; theta_0 = 0 with an infinite error
    when c_e = 0). ``theta_0`` given fixes it instead. ``viscous``: True/False forces the linear
    viscous term in or out; None (default) keeps it only if it lowers the AIC by more than
    AIC_MARGIN (= 2), i.e. only if it helps. ``spring=False`` leaves the spring term (and its
    constant) out: the fit of odd-decomposed data, where a position term cannot appear.
    """
    w, theta, tau = _arr(w, theta, tau)
    if viscous is None:
        without = fit_quadratic_spring(w, theta, tau, False, theta_0, spring)
        with_v = fit_quadratic_spring(w, theta, tau, True, theta_0, spring)
        return with_v if with_v.aic < without.aic - AIC_MARGIN else without
    cols = [np.abs(w) * w]
    names = ["quadratic"]
    lower = [0.0]
    if spring:
        cols.append(theta if theta_0 is None else theta - theta_0)
        names.append("spring_rate")
        lower.append(0.0)
    if spring and theta_0 is None:
        cols.append(np.ones_like(w))
        names.append("_b")
        lower.append(-np.inf)
    cols.append(np.sign(w))
    names.append("coulomb")
    lower.append(0.0)
    if viscous:
        cols.append(w)
        names.append("viscous")
        lower.append(0.0)
    r, cov = _linear("quadratic", names, np.column_stack(cols), tau, lower)
    params = dict(r.params)
    stderr = dict(r.stderr)
    if not spring:
        params.update(spring_rate=0.0, theta_0=0.0)
        stderr.update(spring_rate=0.0, theta_0=0.0)
    elif theta_0 is None:
        b = params.pop("_b")
        se_b = stderr.pop("_b")
        ce = params["spring_rate"]
        if ce > 0 and math.isfinite(se_b):
            grad = np.zeros(len(names))
            grad[names.index("_b")] = -1.0 / ce
            grad[names.index("spring_rate")] = b / ce**2
            params["theta_0"] = -b / ce
            stderr["theta_0"] = float(math.sqrt(max(grad @ cov @ grad, 0.0)))
        else:
            params["theta_0"] = 0.0
            stderr["theta_0"] = math.inf
    else:
        params["theta_0"] = float(theta_0)
        stderr["theta_0"] = 0.0
    params.setdefault("viscous", 0.0)
    stderr.setdefault("viscous", 0.0)
    return FitResult(model="quadratic", params=params, stderr=stderr, r2=r.r2, rmse=r.rmse,
                     n=r.n, k=r.k, aic=r.aic, rss=r.rss)


def select_model(results: Mapping[str, FitResult] | Iterable[FitResult]) -> str:
    """The chosen model's name.

    Criterion: every model whose AIC is within AIC_MARGIN (= 2) of the lowest AIC counts as
    equally supported; among those the one with the fewest parameters wins (ties: lower AIC).
    So a more complex model is chosen only if it improves the AIC by more than 2 over every
    simpler one. All fits must be on the same data (same n).
    """
    rs = list(results.values()) if isinstance(results, Mapping) else list(results)
    if not rs:
        raise FitError("select_model: no fits given")
    if len({r.n for r in rs}) != 1:
        raise FitError("select_model: the fits are on different data (n differs)")
    best = min(r.aic for r in rs)
    ok = [r for r in rs if r.aic <= best + AIC_MARGIN]
    return min(ok, key=lambda r: (r.k, r.aic)).model


def odd_part(pl: Plateaus) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[float]]:
    """Odd/even decomposition of bidirectional plateaus: (w, tau_odd, tau_even, dropped).

    Per commanded speed |w_target|, the n-weighted mean speed and torque of each direction;
    tau_odd = (tau(+w) - tau(-w)) / 2 is friction alone (any offset even in w, such as a
    gravity-model error over symmetric strokes, cancels), tau_even = (tau(+w) + tau(-w)) / 2
    is that offset. w > 0 is the mean of the two speeds' magnitudes. A speed with a plateau in
    only one direction is dropped (its |w_target| listed in ``dropped``)."""
    w_out, odd, even, dropped = [], [], [], []
    for a in np.unique(np.abs(pl.w_target)):
        side = []
        for sgn in (1.0, -1.0):
            m = pl.w_target == sgn * a
            if not m.any():
                break
            wt = pl.n[m] / pl.n[m].sum()
            side.append((float(wt @ pl.w_mean[m]), float(wt @ pl.tau_mean[m])))
        if len(side) < 2:
            dropped.append(float(a))
            continue
        (wp, tp), (wn, tn) = side
        w_out.append(0.5 * (wp - wn))
        odd.append(0.5 * (tp - tn))
        even.append(0.5 * (tp + tn))
    return np.array(w_out), np.array(odd), np.array(even), dropped


# --- stroke recordings -------------------------------------------------------------------------


@dataclass(frozen=True)
class Plateaus:
    """Per-plateau means of a constant-speed recording (arrays, one entry per plateau)."""

    w_target: np.ndarray
    w_mean: np.ndarray
    w_std: np.ndarray
    tau_mean: np.ndarray
    tau_std: np.ndarray
    theta_mean: np.ndarray  # nan without theta
    n: np.ndarray
    t_start: np.ndarray
    t_end: np.ndarray

    def __len__(self) -> int:
        return int(self.n.size)


def _rolling(x: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Centred rolling mean and std over m samples (nan where the window leaves the data)."""
    n = x.size
    mean = np.full(n, np.nan)
    std = np.full(n, np.nan)
    if n < m:
        return mean, std
    x0 = x - x.mean()
    c1 = np.concatenate([[0.0], np.cumsum(x0)])
    c2 = np.concatenate([[0.0], np.cumsum(x0 * x0)])
    s1 = (c1[m:] - c1[:-m]) / m
    s2 = (c2[m:] - c2[:-m]) / m
    h = m // 2
    mean[h:h + s1.size] = s1 + x.mean()
    std[h:h + s1.size] = np.sqrt(np.clip(s2 - s1 * s1, 0.0, None))
    return mean, std


def since_start(t: np.ndarray, start: np.ndarray) -> np.ndarray:
    """At each sample, the time since the latest sample where ``start`` is true (``start[0]``
    is); the clock may restart between runs, as a resumed sweep's segments do."""
    return t - t[np.maximum.accumulate(np.where(start, np.arange(t.size), 0))]


def steady_plateaus(t: Any, w: Any, tau: Any, w_target: Any, theta: Any = None, *,
                    settle_s: float = 0.3, window_s: float = 0.1, tol_rel: float = 0.05,
                    tol_abs: float = 0.5, std_rel: float = 0.05, std_abs: float = 0.5,
                    min_samples: int = 20) -> Plateaus:
    """Keep the steady parts of a constant-speed stroke recording; one mean per plateau.

    Criterion: a sample is steady when (1) at least ``settle_s`` has passed since the commanded
    speed ``w_target`` (array, or one number) last changed, (2) the commanded speed is nonzero,
    (3) the rolling mean of w over a centred window of ``window_s`` is within
    tol = max(tol_abs, tol_rel*|w_target|) of the target (the rolling mean rather than the raw
    sample, so that encoder-quantised speed does not chop plateaus), and (4) the rolling std of w
    over that window is below max(std_abs, std_rel*|w_target|) (no acceleration or oscillation).
    A plateau is a maximal run of steady samples at one target with at least ``min_samples``
    samples; a disturbance can split one stroke into two plateaus. Defaults suit motor-side
    speeds in rad/s from a 14-bit encoder at 1 kHz (one count per tick is 0.38 rad/s).
    """
    t, w, tau = _arr(t, w, tau)
    tgt = np.broadcast_to(np.asarray(w_target, dtype=float), t.shape).astype(float)
    th = _arr(theta)[0] if theta is not None else np.full(t.shape, np.nan)
    if th.size != t.size or tgt.size != t.size:
        raise FitError("input arrays differ in length")
    if t.size < 3 or np.any(np.diff(t) <= 0):
        raise FitError("t must be increasing with at least 3 samples")
    dt = float(np.median(np.diff(t)))
    m = max(3, round(window_s / dt))
    since = since_start(t, np.concatenate([[True], tgt[1:] != tgt[:-1]]))
    mean, std = _rolling(w, m)
    a = np.abs(tgt)
    with np.errstate(invalid="ignore"):
        ok = ((since >= settle_s) & (tgt != 0)
              & (np.abs(mean - tgt) < np.maximum(tol_abs, tol_rel * a))
              & (std < np.maximum(std_abs, std_rel * a)))
    runs: list[tuple[int, int]] = []
    i, n = 0, t.size
    while i < n:
        if not ok[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and ok[j + 1] and tgt[j + 1] == tgt[i]:
            j += 1
        if j - i + 1 >= min_samples:
            runs.append((i, j + 1))
        i = j + 1
    sl = [slice(a0, b0) for a0, b0 in runs]

    def per(x: np.ndarray, f: Any) -> np.ndarray:
        return np.array([f(x[s]) for s in sl], dtype=float)

    return Plateaus(
        w_target=per(tgt, lambda v: v[0]), w_mean=per(w, np.mean), w_std=per(w, np.std),
        tau_mean=per(tau, np.mean), tau_std=per(tau, np.std),
        theta_mean=per(th, np.mean), n=np.array([s.stop - s.start for s in sl], dtype=int),
        t_start=per(t, lambda v: v[0]), t_end=per(t, lambda v: v[-1]),
    )


# --- inertia -----------------------------------------------------------------------------------


def fit_inertia_step(t: Any, w: Any, tau: Any, tau_c: float | None = None) -> FitResult:
    """J and beta of 1/(J s + beta) from a torque-step record, in integrated form.

    Model J w' + beta w = tau - tau_c sign(w) (one direction of motion over the record),
    integrated from t[0] so that no noisy signal is differenced:

        w(t) = w0 + (1/J) int(tau) - (tau_c/J) s (t - t0) - (beta/J) int(w)

    a linear regression of w on [1, int tau, s (t - t0), int w] (trapezoidal integrals); J, beta,
    tau_c and their standard errors follow by the delta method. With ``tau_c`` given, its term is
    moved to the known side. tau_c is only separable from J when the torque takes two levels in
    the record (for example a step between two nonzero torques from a steady speed); otherwise
    give it (the Coulomb torque of the friction fit). Params: j, beta, tau_c, w0.
    """
    from scipy.integrate import cumulative_trapezoid
    t, w, tau = _arr(t, w, tau)
    if t.size < 10 or np.any(np.diff(t) <= 0):
        raise FitError("inertia: t must be increasing with at least 10 samples")
    s = float(np.sign(np.mean(w)))
    if s == 0:
        raise FitError("inertia: the record shows no motion")
    it = cumulative_trapezoid(tau, t, initial=0.0)
    iw = cumulative_trapezoid(w, t, initial=0.0)
    tt = s * (t - t[0])
    if tau_c is None:
        x = np.column_stack([np.ones_like(t), it, tt, iw])
        names = ["c0", "a_tau", "a_c", "a_w"]
    else:
        x = np.column_stack([np.ones_like(t), it - tau_c * tt, iw])
        names = ["c0", "a_tau", "a_w"]
    xs = x / np.linalg.norm(x, axis=0)
    sv = np.linalg.svd(xs, compute_uv=False)
    if sv.min() < sv.max() * 1e-7:
        raise FitError("inertia: J and tau_c are not separable (constant torque): give tau_c "
                       "or record a step between two nonzero torques")
    coef, *_ = np.linalg.lstsq(x, w, rcond=None)
    resid = w - x @ coef
    cov, _ = _cov_stderr(x, float(resid @ resid), t.size)
    a_tau, a_w = coef[1], coef[-1]
    if a_tau <= 0:
        raise FitError("inertia: the fitted 1/J is not positive (no response to the torque?)")
    j = 1.0 / a_tau
    beta = -a_w / a_tau
    ia, iw_ = 1, len(names) - 1

    def se(grad: dict[int, float]) -> float:
        g = np.zeros(len(names))
        for idx, v in grad.items():
            g[idx] = v
        return float(math.sqrt(max(g @ cov @ g, 0.0)))

    params = {"j": j, "beta": beta, "w0": float(coef[0])}
    stderr = {"j": se({ia: -1.0 / a_tau**2}),
              "beta": se({ia: a_w / a_tau**2, iw_: -1.0 / a_tau}),
              "w0": float(math.sqrt(max(cov[0, 0], 0.0)))}
    if tau_c is None:
        a_c = coef[2]
        params["tau_c"] = -a_c / a_tau
        stderr["tau_c"] = se({ia: a_c / a_tau**2, 2: -1.0 / a_tau})
    else:
        params["tau_c"] = float(tau_c)
        stderr["tau_c"] = 0.0
    r = _goodness("inertia_step", list(params), np.array(list(params.values())),
                  np.array(list(stderr.values())), w, resid)
    return FitResult(model="inertia_step", params=r.params, stderr=r.stderr, r2=r.r2,
                     rmse=r.rmse, n=r.n, k=x.shape[1], aic=t.size * math.log(
                         max(r.rss, 1e-300) / t.size) + 2 * x.shape[1], rss=r.rss)


# --- breakaway (stiction) ----------------------------------------------------------------------


@dataclass(frozen=True)
class Breakaway:
    """Stiction from a slow torque ramp: the torque at the fitted onset of motion."""

    tau: float  # N m, signed as the ramp; |tau| is the breakaway (stiction) torque
    t0: float  # s, fitted onset
    t_detect: float  # s, when the onset criterion fired
    a: float  # rad/s^3, coefficient of (t - t0)^2
    b: float  # rad/s^2, coefficient of (t - t0)
    noise: float  # speed noise level at rest (rad/s)
    threshold: float  # detection threshold (rad/s)


def breakaway(t: Any, w: Any, tau: Any, *, noise: float | None = None, k: float = 4.0,
              window_s: float = 0.02, span_s: float = 0.1, quiet_s: float | None = None,
              min_speed: float = 0.0) -> Breakaway:
    """Breakaway torque on a slow torque ramp starting at rest (seed 000 section 3.4).

    Criterion, robust to quantised noisy speed, with v = w signed in the ramp's direction:

    1. noise level: the RMS of w about its median over the first ``quiet_s`` (default 10 % of
       the record, which must be at rest), unless ``noise`` is given;
       threshold = max(k * noise, min_speed).
    2. detection: the first sample where v exceeds the threshold, the mean of v over the next
       ``window_s`` exceeds it too, and the mean over the window after that is higher still
       (the speed keeps rising; a lone noise spike fails the window means).
    3. onset: fit the hinge v = b (t - t0) + a (t - t0)^2 for t > t0, 0 before, with a, b >= 0
       (the thesis's parabola; the linear term covers the acceleration jump when stiction
       exceeds Coulomb) by least squares over [t_detect - L, t_detect + span_s], L starting at
       span_s and doubled while t0 sits at the window's start.
    4. breakaway torque: a straight line fitted to tau over the same window, at t0 (so torque
       noise averages out).

    Limitation: motion slower than the noise floor cannot be seen. With a classic Karnopp drop
    or a wide Stribeck curve the simulated error is about 1 %; a narrow Stribeck dip (stribeck
    speed of 0.5 to 2 rad/s at the motor) creeps invisibly first and reads 2 to 5 % high.
    """
    from scipy.optimize import least_squares
    t, w, tau = _arr(t, w, tau)
    n = t.size
    if n < 20 or np.any(np.diff(t) <= 0):
        raise FitError("breakaway: t must be increasing with at least 20 samples")
    dt = float(np.median(np.diff(t)))
    s = float(np.sign(tau[int(np.argmax(np.abs(tau)))]))
    if s == 0:
        raise FitError("breakaway: no torque in the record")
    v = s * w
    if noise is None:
        q = t <= t[0] + (quiet_s if quiet_s is not None else 0.1 * (t[-1] - t[0]))
        if q.sum() < 5:
            raise FitError("breakaway: the quiet part at the start is too short")
        noise = float(np.sqrt(np.mean((w[q] - np.median(w[q])) ** 2)))
    thr = max(k * noise, min_speed)
    m = max(2, round(window_s / dt))
    c = np.concatenate([[0.0], np.cumsum(v)])
    fwd = np.full(n, -np.inf)
    fwd[: n - m + 1] = (c[m:] - c[:-m]) / m
    nxt = np.full(n, -np.inf)
    nxt[: n - m] = fwd[m:]
    hit = np.flatnonzero((v > thr) & (fwd > thr) & (nxt > fwd))
    if hit.size == 0:
        raise FitError("breakaway: the speed never rises above the noise (torque too low?)")
    i_d = int(hit[0])
    n_span = max(5, round(span_s / dt))
    hi = min(n, i_d + n_span)
    pre = n_span
    while True:
        lo = max(0, i_d - pre)
        tw, vw = t[lo:hi], v[lo:hi]

        def resid(p: np.ndarray, tw: np.ndarray = tw, vw: np.ndarray = vw) -> np.ndarray:
            t0, a, b = p
            d = np.clip(tw - t0, 0.0, None)
            return b * d + a * d * d - vw

        best = None
        span = t[i_d] - t[lo]
        top = max(float(vw.max()), thr)
        for f in (0.1, 0.3, 0.5, 0.7, 0.9):
            t0 = t[lo] + f * span
            dd = max(tw[-1] - t0, dt)
            for p0 in ([t0, top / dd**2, 0.0], [t0, 0.0, top / dd]):
                r = least_squares(resid, p0, bounds=([t[lo], 0.0, 0.0], [t[i_d], np.inf, np.inf]),
                                  x_scale=[max(span, dt), top / dd**2, top / dd])
                if best is None or r.cost < best.cost:
                    best = r
        assert best is not None
        t0, a, b = best.x
        if lo == 0 or t0 > t[lo] + 0.1 * (t[i_d] - t[lo]):
            break
        pre *= 2
    coef = np.polyfit(t[lo:hi] - t0, tau[lo:hi], 1)
    return Breakaway(tau=float(coef[1]), t0=float(t0), t_detect=float(t[i_d]), a=float(a),
                     b=float(b), noise=float(noise), threshold=float(thr))
