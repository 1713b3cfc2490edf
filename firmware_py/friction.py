"""Friction feedforward of the controller, and the friction results file.

Feedforward
-----------
``FrictionFeedforward.torque(omega_m)`` is the friction torque the controller adds to its
command, at the motor side (N m at the motor, omega_m in rad/s at the motor)::

    full(w) = sign(w) * (coulomb + (stiction - coulomb) * exp(-(w/ws)^2))   # Stribeck part
              + viscous * w + quadratic * |w| * w

``model`` selects the terms: ``"coulomb_viscous"`` (no Stribeck part, stiction ignored),
``"stribeck"`` (seed 002 eq. 16) and ``"quadratic"`` (seed 003 eq. 3: Coulomb + quadratic, with
an optional viscous term; the position-dependent spring term c_e*(theta - theta_0) is kept apart
in ``spring_torque(theta_m)`` because the feedforward is a function of speed only).

Dead zone (seed 000 section 2.4.3: encoder noise at standstill must command no friction torque),
with d = ``dead_zone``::

    |w| <= d          -> 0
    d < |w| < 2 d     -> full(w) * (|w| - d) / d      (linear blend from 0 to the full value)
    |w| >= 2 d        -> full(w)

so the command is continuous in w (no step at d nor at 2 d) and odd. With d = 0 the dead zone is
off and the torque steps from -full(0-) to +full(0+) through 0 at w = 0.

Per call there is no allocation and no transcendental: exp(-x^2) comes from a table over
x = |w|/ws in [0, 3] (301 points, linear interpolation, error < 3e-5; 0 beyond 3, where the true
value is below 1.3e-4), and every division is a precomputed reciprocal, so the same code maps to
fixed point.

Results file (TOML), written by ``jointsense characterise friction``, read by the controller
-------------------------------------------------------------------------------------------
::

    [friction]                 # required; the only table the controller uses
    model = "stribeck"         # "coulomb_viscous" | "stribeck" | "quadratic"   (required)
    side = "motor"             # "motor" | "load": where the torques/speeds were measured
    ratio = 222.18             # gear ratio i; required when side = "load"
    coulomb = 0.0135           # N m                    (required)
    viscous = 4.0e-5           # N m s/rad              (required)
    stiction = 0.018           # N m      (required for "stribeck", else unused)
    stribeck_speed = 20.0      # rad/s    (required for "stribeck", else unused, > 0)
    quadratic = 0.0            # N m s^2/rad^2 (c_v); must be 0 unless model = "quadratic"
    spring_rate = 0.0          # N m/rad (c_e);        must be 0 unless model = "quadratic"
    theta_0 = 0.0              # rad, spring neutral angle

    [fit]                      # optional: goodness of the chosen fit
    n = 40                     # number of points fitted (integer >= 1)
    k = 4                      # number of fitted parameters
    r2 = 0.999
    rmse = 1.0e-4              # N m
    aic = -731.2               # n ln(RSS/n) + 2 k
    [fit.stderr]               # standard errors, same keys/units as [friction]; inf = unidentified
    coulomb = 2.0e-5
    [fit.candidates.coulomb_viscous]   # every model tried: n, k, r2, rmse, aic
    aic = -690.0

    [meta]                     # optional strings
    date = "2025-01-31T12:00:00+00:00"
    source = "runs/stroke_2025-01-31.csv"
    note = ""

Loading is strict: an unknown table or key, a wrong type, a negative magnitude, a
non-positive ``stribeck_speed`` or ``ratio`` or a term that the model does not have is a one-line
ConfigError. A load-side file is reflected to the motor side losslessly (tau_M = tau_L / i,
w_M = i w_L): coulomb/i, viscous/i^2, stiction/i, stribeck_speed*i, quadratic/i^3,
spring_rate/i^2, theta_0*i.
"""

from __future__ import annotations

import cmath
import datetime as _dt
import math
import numbers
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from firmware_py.errors import ConfigError
from firmware_py.tomlconf import dumps, from_mapping, load_toml, require

FrictionKind = Literal["coulomb_viscous", "stribeck", "quadratic"]
Side = Literal["motor", "load"]
MODELS: tuple[str, ...] = ("coulomb_viscous", "stribeck", "quadratic")

# --- bounded exp(-x^2) ------------------------------------------------------------------------

EXP_TABLE_X_MAX = 3.0
EXP_TABLE_N = 300  # intervals; step 0.01
_EXP_SCALE = EXP_TABLE_N / EXP_TABLE_X_MAX
_EXP_TABLE: tuple[float, ...] = tuple(
    math.exp(-((i / _EXP_SCALE) ** 2)) for i in range(EXP_TABLE_N + 1)
)


def exp_neg_sq(x: float) -> float:
    """exp(-x^2) for x >= 0 from the lookup table (linear interpolation, 0 for x >= 3)."""
    u = x * _EXP_SCALE
    if u >= EXP_TABLE_N:
        return 0.0
    i = int(u)
    lo = _EXP_TABLE[i]
    return lo + (u - i) * (_EXP_TABLE[i + 1] - lo)


# --- parameters (the [friction] table) ---------------------------------------------------------


@dataclass(frozen=True)
class FrictionParams:
    """The fitted friction model: the [friction] table of a results file."""

    model: FrictionKind = "stribeck"
    coulomb: float = 0.0  # N m
    viscous: float = 0.0  # N m s/rad
    stiction: float = 0.0  # N m, only for "stribeck"
    stribeck_speed: float = 1.0  # rad/s, only for "stribeck"
    quadratic: float = 0.0  # N m s^2/rad^2, only for "quadratic"
    spring_rate: float = 0.0  # N m/rad, only for "quadratic"
    theta_0: float = 0.0  # rad
    side: Side = "motor"
    ratio: float = 1.0  # gear ratio i used to reflect a load-side fit

    def __post_init__(self) -> None:
        require(self.model in MODELS, f"friction.model must be one of {', '.join(MODELS)}")
        require(self.side in ("motor", "load"), "friction.side must be 'motor' or 'load'")
        for name in ("coulomb", "viscous", "stiction", "stribeck_speed", "quadratic",
                     "spring_rate", "theta_0", "ratio"):
            v = getattr(self, name)
            require(isinstance(v, int | float) and math.isfinite(v),
                    f"friction.{name} must be a finite number")
        for name in ("coulomb", "viscous", "stiction", "quadratic", "spring_rate"):
            require(getattr(self, name) >= 0, f"friction.{name} must be >= 0")
        require(self.stribeck_speed > 0, "friction.stribeck_speed must be > 0")
        require(self.ratio > 0, "friction.ratio must be > 0")
        if self.model != "quadratic":
            for name in ("quadratic", "spring_rate"):
                require(getattr(self, name) == 0,
                        f"friction.{name} must be 0 unless friction.model = 'quadratic'")

    def to_motor(self) -> FrictionParams:
        """The same friction seen from the motor side (lossless reflection through i)."""
        if self.side == "motor":
            return self
        i = self.ratio
        return FrictionParams(
            model=self.model, coulomb=self.coulomb / i, viscous=self.viscous / i**2,
            stiction=self.stiction / i, stribeck_speed=self.stribeck_speed * i,
            quadratic=self.quadratic / i**3, spring_rate=self.spring_rate / i**2,
            theta_0=self.theta_0 * i, side="motor", ratio=i,
        )


# --- the per-tick feedforward ------------------------------------------------------------------


@dataclass(frozen=True)
class FrictionFeedforward:
    """Motor-side friction feedforward with a blended dead zone (see the module docstring)."""

    model: FrictionKind = "stribeck"
    coulomb: float = 0.0
    viscous: float = 0.0
    stiction: float = 0.0
    stribeck_speed: float = 1.0
    quadratic: float = 0.0
    spring_rate: float = 0.0
    theta_0: float = 0.0
    dead_zone: float = 0.0  # rad/s at the motor
    enabled: bool = True
    _stribeck: bool = field(init=False, repr=False, compare=False)
    _delta: float = field(init=False, repr=False, compare=False)
    _inv_ws: float = field(init=False, repr=False, compare=False)
    _inv_dz: float = field(init=False, repr=False, compare=False)
    _blend_end: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # the same checks as a results file, then the dead zone
        FrictionParams(self.model, self.coulomb, self.viscous, self.stiction,
                       self.stribeck_speed, self.quadratic, self.spring_rate, self.theta_0)
        require(math.isfinite(self.dead_zone) and self.dead_zone >= 0,
                "friction.dead_zone must be >= 0")
        s = object.__setattr__
        s(self, "_stribeck", self.model == "stribeck")
        s(self, "_delta", self.stiction - self.coulomb)
        s(self, "_inv_ws", 1.0 / self.stribeck_speed)
        s(self, "_inv_dz", 1.0 / self.dead_zone if self.dead_zone > 0 else 0.0)
        s(self, "_blend_end", 2.0 * self.dead_zone)

    @classmethod
    def from_params(cls, params: FrictionParams, dead_zone: float = 0.0,
                    enabled: bool = True) -> FrictionFeedforward:
        """Build from (possibly load-side) fitted parameters; reflected to the motor side."""
        p = params.to_motor()
        return cls(model=p.model, coulomb=p.coulomb, viscous=p.viscous, stiction=p.stiction,
                   stribeck_speed=p.stribeck_speed, quadratic=p.quadratic,
                   spring_rate=p.spring_rate, theta_0=p.theta_0, dead_zone=dead_zone,
                   enabled=enabled)

    def torque(self, omega_m: float) -> float:
        """Friction torque (N m at the motor) at motor speed omega_m (rad/s)."""
        if not self.enabled:
            return 0.0
        a = omega_m if omega_m >= 0.0 else -omega_m
        if a <= self.dead_zone:
            return 0.0
        level = self.coulomb
        if self._stribeck:
            level += self._delta * exp_neg_sq(a * self._inv_ws)  # seed 002 eq. 16
        mag = level + (self.viscous + self.quadratic * a) * a  # seed 003 eq. 3 (c_v |w| w)
        if a < self._blend_end:
            mag *= (a - self.dead_zone) * self._inv_dz  # dead-zone blend, seed 000 sec. 2.4.3
        return mag if omega_m > 0.0 else -mag

    def spring_torque(self, theta_m: float) -> float:
        """Position-dependent term c_e (theta_m - theta_0), N m at the motor (seed 003 eq. 3)."""
        if not self.enabled:
            return 0.0
        return self.spring_rate * (theta_m - self.theta_0)


COGGING_MAX_HZ = 50.0  # cogging faster than this (a tenth of the 1 kHz Nyquist) is left out


class CoggingFeedforward:
    """The cogging torque T_c the motor must supply at its angle (seed 003 section III-A: a
    table over the motor angle, compensated ahead of the torque loop), N m at the motor.

    ``[cogging]``: amplitude * sin(periods * theta_M + phase), or a table spanning one of the
    ``periods`` periods per revolution (linear interpolation, periodic). Zero where the ripple
    (|omega_M| periods h / 2 pi, h the table's dominant harmonic) is above COGGING_MAX_HZ: a
    1 kHz sample of a faster ripple aliases to a slow torque the motor never felt (the ripple
    itself averages out over the motion). No allocation and no transcendental per call for a
    table; the sinusoid costs one sin."""

    def __init__(self, cog: Any) -> None:
        tab = tuple(cog.table)
        self.n = len(tab)
        self.table = (*tab, tab[0]) if tab else ()
        self.scale = self.n * cog.periods / (2.0 * math.pi)  # table index per motor rad
        self.amplitude, self.periods, self.phase = cog.amplitude, cog.periods, cog.phase
        self.w_max = 2.0 * math.pi * COGGING_MAX_HZ / (cog.periods * dominant_harmonic(tab))
        self.active = bool(cog.active)

    def torque(self, theta_m: float, omega_m: float) -> float:
        if not self.active or not -self.w_max <= omega_m <= self.w_max:
            return 0.0
        if self.n:
            u = (theta_m * self.scale) % self.n
            k = int(u)
            if k >= self.n:  # u rounds up to n for a tiny negative angle
                k, u = 0, 0.0
            lo = self.table[k]
            return lo + (u - k) * (self.table[k + 1] - lo)
        return self.amplitude * math.sin(self.periods * theta_m + self.phase)


def dominant_harmonic(table: tuple[float, ...]) -> int:
    """The strongest harmonic of a periodic table (1 for no table), by its DFT."""
    n = len(table)
    best, h_best = -1.0, 1
    for h in range(1, n // 2 + 1):
        c = sum(v * cmath.exp(-2j * math.pi * h * k / n) for k, v in enumerate(table))
        if abs(c) > best + 1e-12:
            best, h_best = abs(c), h
    return h_best


class MotorFeedforward:
    """All the step feeds forward at the motor beyond the load (N m at the motor): the
    friction at omega_M, the spring rate of a seed 003 eq. 3 fit and the cogging T_c at
    theta_M (seed 003 section III-A); 0 for the terms not configured."""

    def __init__(self, friction: FrictionFeedforward, cogging: CoggingFeedforward) -> None:
        self.friction = friction
        self.cogging = cogging

    def torque(self, theta_m: float, omega_m: float) -> float:
        return (self.friction.torque(omega_m) + self.friction.spring_torque(theta_m)
                + self.cogging.torque(theta_m, omega_m))


def motor_feedforward(cfg: Any) -> MotorFeedforward:
    """The feedforward of a ``ControllerConfig``'s [friction] and [cogging] tables."""
    return MotorFeedforward(feedforward_from_config(cfg.friction), CoggingFeedforward(cfg.cogging))


def feedforward_from_config(model_cfg: Any, base_dir: str | Path | None = None
                            ) -> FrictionFeedforward:
    """The feedforward for a ``config.FrictionModel``: its own values, or those of the results
    file ``model_cfg.file`` when that is non-empty (a relative path is taken from ``base_dir``,
    default the working directory). ``dead_zone`` and ``enabled`` always come from the config."""
    if model_cfg.file:
        path = Path(model_cfg.file)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        params = load_results(path)
    else:
        params = FrictionParams(model=model_cfg.model, coulomb=model_cfg.coulomb,
                                viscous=model_cfg.viscous, stiction=model_cfg.stiction,
                                stribeck_speed=model_cfg.stribeck_speed,
                                quadratic=model_cfg.quadratic,
                                spring_rate=model_cfg.spring_rate, theta_0=model_cfg.theta_0)
    return FrictionFeedforward.from_params(params, dead_zone=model_cfg.dead_zone,
                                           enabled=model_cfg.enabled)


# --- results file ------------------------------------------------------------------------------

_PARAM_NAMES = tuple(f.name for f in fields(FrictionParams)
                     if f.name not in ("model", "side"))
_STAT_KEYS = {"n": int, "k": int, "r2": float, "rmse": float, "aic": float}
_META_KEYS = ("date", "source", "note")


def _check_stats(d: Any, where: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise ConfigError(f"'{where}' must be a table")
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f"{where}.{key}"
        kind = _STAT_KEYS.get(key)
        if kind is None:
            raise ConfigError(f"unknown parameter '{name}'")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"'{name}' must be a number, got {value!r}")
        if kind is int:
            if not isinstance(value, int) or value < (1 if key == "n" else 0):
                raise ConfigError(f"'{name}' must be an integer >= {1 if key == 'n' else 0}")
        elif math.isnan(value) or (key != "aic" and math.isinf(value)):
            raise ConfigError(f"'{name}' must be finite")
        if key == "rmse" and value < 0:
            raise ConfigError(f"'{name}' must be >= 0")
        if key == "r2" and value > 1:
            raise ConfigError(f"'{name}' must be <= 1")
        out[key] = value
    return out


def _check_fit(d: Any) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise ConfigError("'fit' must be a table")
    stats = {k: v for k, v in d.items() if k not in ("stderr", "candidates")}
    out = _check_stats(stats, "fit")
    if "stderr" in d:
        se = d["stderr"]
        if not isinstance(se, dict):
            raise ConfigError("'fit.stderr' must be a table")
        for key, value in se.items():
            if key not in _PARAM_NAMES:
                raise ConfigError(f"unknown parameter 'fit.stderr.{key}'")
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or math.isnan(value) or value < 0):
                raise ConfigError(f"'fit.stderr.{key}' must be a number >= 0 (or inf)")
        out["stderr"] = {k: float(v) for k, v in se.items()}
    if "candidates" in d:
        cands = d["candidates"]
        if not isinstance(cands, dict):
            raise ConfigError("'fit.candidates' must be a table")
        out["candidates"] = {}
        for name, stats_c in cands.items():
            if name not in MODELS:
                raise ConfigError(f"unknown model 'fit.candidates.{name}'")
            out["candidates"][name] = _check_stats(stats_c, f"fit.candidates.{name}")
    return out


def _check_meta(d: Any) -> dict[str, str]:
    if not isinstance(d, dict):
        raise ConfigError("'meta' must be a table")
    for key, value in d.items():
        if key not in _META_KEYS:
            raise ConfigError(f"unknown parameter 'meta.{key}'")
        if not isinstance(value, str):
            raise ConfigError(f"'meta.{key}' must be a string")
    return dict(d)


def _parse(data: dict[str, Any]) -> tuple[FrictionParams, dict[str, Any]]:
    for key in data:
        if key not in ("friction", "fit", "meta"):
            raise ConfigError(f"unknown table '{key}'")
    if "friction" not in data:
        raise ConfigError("missing table [friction]")
    fr = data["friction"]
    if not isinstance(fr, dict):
        raise ConfigError("'friction' must be a table")
    required = ["model", "coulomb", "viscous"]
    if fr.get("model") == "stribeck":
        required += ["stiction", "stribeck_speed"]
    if fr.get("side") == "load":
        required.append("ratio")
    for key in required:
        if key not in fr:
            raise ConfigError(f"missing parameter 'friction.{key}'")
    params = from_mapping(FrictionParams, fr, "friction")
    info: dict[str, Any] = {}
    if "fit" in data:
        info.update(_check_fit(data["fit"]))
    if "meta" in data:
        info["meta"] = _check_meta(data["meta"])
    return params, info


def read_results(path: str | Path) -> tuple[FrictionParams, dict[str, Any]]:
    """Parameters and fit information (the [fit] table plus ``meta``) of a results file."""
    try:
        return _parse(load_toml(path))
    except ConfigError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(f"{path}:") else f"{path}: {msg}") from None


def load_results(path: str | Path) -> FrictionParams:
    """The [friction] table of a results file, strictly checked (ConfigError otherwise)."""
    return read_results(path)[0]


def _plain(v: Any) -> Any:
    """numpy scalars and nested dicts as plain Python values."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, bool | str):
        return v
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real):
        return float(v)
    return v


def write_results(path: str | Path, params: FrictionParams, fit_info: dict[str, Any],
                  meta: dict[str, str] | None = None) -> None:
    """Write a results file (format in the module docstring).

    ``fit_info`` holds the [fit] keys (n, k, r2, rmse, aic, stderr, candidates) and may hold
    ``meta``; the ``meta`` argument overrides it. ``date`` defaults to now (UTC, ISO 8601).
    The file is checked exactly as ``load_results`` would check it before anything is written.
    """
    info = _plain(dict(fit_info))
    meta_d = dict(info.pop("meta", {}) or {})
    meta_d.update(meta or {})
    meta_d.setdefault("date", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    fr: dict[str, Any] = {"model": params.model, "side": params.side}
    fr.update({name: float(getattr(params, name)) for name in _PARAM_NAMES})
    data = {"friction": fr, "fit": info, "meta": meta_d}
    _parse(data)  # refuse to write what could not be loaded
    if not info:
        del data["fit"]
    header = "# jointsense friction characterisation results (firmware_py/friction.py)\n\n"
    Path(path).write_text(header + dumps(data), encoding="utf-8")
