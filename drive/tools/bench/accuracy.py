"""Accuracy benchmark (``jointsense bench accuracy``): the thesis's table 1.1 on the HIL.

Every observer runs the same four lockstep scenarios on a plant whose inertia and friction are
10 % above the controller's nominal model. The truth is the HIL's tau_d at its internal rate
(10 kHz, unfiltered); the estimate is the step's ``tau_d_hat`` at the loop rate (1 kHz). The
metric definitions are in ``docs/metrics.md``; the functions here are the reference for them.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drive.errors import UsageError
from drive.report import headless_pyplot
from drive.scenario import Scenario
from drive.sim import run_in_process
from firmware_py.config import ControllerConfig
from firmware_py.tomlconf import replace
from hil.params import PlantParams

OBSERVERS = ("lpf_dob", "medob", "hosm", "flex_kf")
METRICS = ("impact_duration_error_pct", "position_error_pct", "impact_torque_error_pct",
           "constant_torque_error_pct", "detection_delay_s")
# thesis table 1.1 (detection: ISO/TS 15066, 0.5 s); our bar is half of each, detection 20 ms
TARGETS = {"impact_duration_error_pct": 50.0, "position_error_pct": 1.0,
           "impact_torque_error_pct": 10.0, "constant_torque_error_pct": 5.0,
           "detection_delay_s": 0.5}
OUR_BAR = {"impact_duration_error_pct": 25.0, "position_error_pct": 0.5,
           "impact_torque_error_pct": 5.0, "constant_torque_error_pct": 2.5,
           "detection_delay_s": 0.020}

EDGE_FRACTION = 0.05  # impact start/end: first/last sample above 5 % of the peak
IMPACT_WINDOW_S = 0.10  # impact analysis window after the first true contact
PRE_WINDOW_S = 0.02  # and before it
BAND_LIMIT_HZ = 200.0  # band-limited truth: 4th-order Butterworth, zero phase, then 1 kHz
MODEL_ERROR = 1.10  # plant inertia and friction relative to the controller's nominal model

MOVE_DEG = 30.0
LEVER = 0.5  # m
IMPACT_SPEED = 0.25  # m/s of the link at the contact point (hand_fingers v_rel_max is higher)
SURFACE_DEG = 20.0
PUSH_TORQUE = 10.0  # N m
PUSH_START_S = 0.3
PUSH_RAMP_S = 0.1
PUSH_HOLD_S = 2.0
PUSH_AVG_S = 1.5  # the middle 1.5 s of the 2 s hold


# ---------------------------------------------------------------- metric functions

@dataclass(frozen=True)
class Impact:
    """One impact found in a signal: start and end time (s), duration and signed peak."""

    start: float
    end: float
    peak: float

    @property
    def duration(self) -> float:
        return self.end - self.start


def find_impact(t: np.ndarray, y: np.ndarray, fraction: float = EDGE_FRACTION) -> Impact:
    """The impact of ``y`` over its samples: peak = the sample of largest |y|; start / end = the
    first / last sample of the contiguous run around the peak where y * sign(peak) stays above
    ``fraction`` of |peak|. A run that starts at the window edge starts there."""
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    if y.size == 0 or not np.all(np.isfinite(y)):
        raise ValueError("find_impact needs a finite, non-empty signal")
    k = int(np.argmax(np.abs(y)))
    peak = float(y[k])
    if peak == 0.0:
        return Impact(float(t[k]), float(t[k]), 0.0)
    above = y * math.copysign(1.0, peak) > fraction * abs(peak)
    lo = k
    while lo > 0 and above[lo - 1]:
        lo -= 1
    hi = k
    while hi < y.size - 1 and above[hi + 1]:
        hi += 1
    return Impact(float(t[lo]), float(t[hi]), peak)


def pct_error(est: float, true: float) -> float:
    """|est - true| / |true| * 100."""
    if true == 0.0:
        return math.inf
    return abs(est - true) / abs(true) * 100.0


def impact_errors(t_true: np.ndarray, y_true: np.ndarray, t_est: np.ndarray,
                  y_est: np.ndarray) -> dict[str, float]:
    """impact_torque_error_pct and impact_duration_error_pct of an estimate against a truth,
    both already cut to the same analysis window."""
    tr = find_impact(t_true, y_true)
    es = find_impact(t_est, y_est)
    # the estimate's duration is measured on its own samples; a 1 kHz sample covers 1 ms
    dt_true = float(np.median(np.diff(t_true))) if len(t_true) > 1 else 0.0
    dt_est = float(np.median(np.diff(t_est))) if len(t_est) > 1 else 0.0
    return {"impact_torque_error_pct": pct_error(es.peak, tr.peak),
            "impact_duration_error_pct": pct_error(es.duration + dt_est, tr.duration + dt_true),
            "true_peak": tr.peak, "est_peak": es.peak,
            "true_duration_s": tr.duration + dt_true, "est_duration_s": es.duration + dt_est,
            "true_start_s": tr.start}


def constant_error(t_est: np.ndarray, y_est: np.ndarray, true_torque: float, t0: float,
                   t1: float) -> float:
    """|mean(estimate over [t0, t1)) - true| / |true| * 100 (the push's constant torque)."""
    m = (t_est >= t0) & (t_est < t1)
    if not np.any(m):
        raise ValueError("no estimate samples in the averaging window")
    return pct_error(float(np.mean(y_est[m])), true_torque)


def band_limit(y10k: np.ndarray, fs: float = 10000.0, fc: float = BAND_LIMIT_HZ,
               decimate: int = 10) -> np.ndarray:
    """The truth as a 1 kHz loop can observe it: scipy.signal.butter(4, fc) applied forwards
    and backwards (sosfiltfilt, zero phase), then every ``decimate``-th sample."""
    from scipy.signal import butter, sosfiltfilt

    sos = butter(4, fc, fs=fs, output="sos")
    y = np.asarray(y10k, float)
    yf = sosfiltfilt(sos, y) if y.size > 30 else y
    return yf[::decimate]


# ---------------------------------------------------------------- scenarios and runs

def bench_plant(base: PlantParams | None = None, model_error: float = MODEL_ERROR) -> PlantParams:
    """The default plant with inertia (j_m, j_l) and friction scaled by ``model_error``."""
    p = base or PlantParams()
    fr = p.gearbox.friction
    return replace(p, {"motor": {"j_m": p.motor.j_m * model_error},
                       "link": {"j_l": p.link.j_l * model_error},
                       "gearbox": {"friction": {"coulomb": fr.coulomb * model_error,
                                                "viscous": fr.viscous * model_error,
                                                "stiction": fr.stiction * model_error}}})


def scenarios(short: bool = False) -> dict[str, Scenario]:
    """free_move, free_hand, device and push (``short`` trims them for tests)."""
    hold = 1.0 if short else PUSH_HOLD_S
    impact_len = 1.3 if short else 1.5
    contact = {"region": "hand_fingers", "surface_deg": SURFACE_DEG, "lever": LEVER,
               "side": "above", "speed": 0.0, "start_s": 0.0}
    return {
        "free_move": Scenario("free_move", 1.6 if short else 2.0, moves=((0.1, MOVE_DEG),)),
        "free_hand": Scenario("free_hand", impact_len, moves=((0.1, 60.0),),
                              plant={"contact": {"kind": "free", **contact}}),
        "device": Scenario("device", impact_len, moves=((0.1, 60.0),),
                           plant={"contact": {"kind": "device", **contact}}),
        "push": Scenario("push", PUSH_START_S + 2 * PUSH_RAMP_S + hold + 0.1,
                         plant={"push": {"torque": PUSH_TORQUE, "start_s": PUSH_START_S,
                                         "hold_s": hold, "ramp_s": PUSH_RAMP_S}}),
    }


def bench_config(kind: str, base: ControllerConfig | None = None,
                 collision: dict[str, Any] | None = None) -> ControllerConfig:
    """The controller for one observer: link speed limited to the impact speed, so the link
    strikes at IMPACT_SPEED; every other setting is the default."""
    cfg = base or ControllerConfig()
    over: dict[str, Any] = {"observer": {"kind": kind},
                            "trajectory": {"max_speed": IMPACT_SPEED / LEVER}}
    if collision:
        over["collision"] = collision
    return replace(cfg, over)


@dataclass
class Run:
    """The signals of one run: 1 kHz loop samples and the 10 kHz truth."""

    t: np.ndarray
    est: np.ndarray
    collision: np.ndarray
    true_angle: np.ndarray
    t10k: np.ndarray
    truth: np.ndarray
    first_collision_s: float
    final_angle: float


def run(plant: PlantParams, cfg: ControllerConfig, scenario: Scenario) -> Run:
    """Run one scenario in lockstep and read back the signals."""
    with tempfile.TemporaryDirectory(prefix="jointsense-bench-") as d:
        res = run_in_process(scenario.plant_params(plant), cfg, scenario, Path(d), trace=True)
        data = np.genfromtxt(Path(d) / "signals.csv", delimiter=",", names=True)
    truth = np.asarray(res.trace, float)
    sub = plant.simulation.substeps
    t10k = np.arange(truth.size) / (plant.simulation.loop_hz * sub)
    k = res.loop.stats.first_collision_tick
    return Run(t=data["t"], est=data["cmd_tau_d_hat"], collision=data["cmd_collision"],
               true_angle=data["true_load_angle"], t10k=t10k, truth=truth,
               first_collision_s=k * cfg.dt if k >= 0 else math.nan,
               final_angle=float(res.hil.x.th_l))


def _impact_metrics(r: Run) -> tuple[dict[str, float], dict[str, float]]:
    """Impact errors against the raw and the band-limited truth, and the detection delay."""
    nz = np.flatnonzero(np.abs(r.truth) > 1e-9)
    if nz.size == 0:  # never touched (e.g. a false trigger stopped the link first)
        nan = {k: math.nan for k in ("impact_torque_error_pct", "impact_duration_error_pct",
                                     "true_peak", "est_peak", "true_duration_s",
                                     "est_duration_s", "true_start_s", "detection_delay_s")}
        return nan, dict(nan)
    t_c = r.t10k[nz[0]]
    w0, w1 = t_c - PRE_WINDOW_S, t_c + IMPACT_WINDOW_S
    m10 = (r.t10k >= w0) & (r.t10k < w1)
    m1 = (r.t >= w0) & (r.t < w1)
    raw = impact_errors(r.t10k[m10], r.truth[m10], r.t[m1], r.est[m1])
    bl_truth = band_limit(r.truth)
    n = min(bl_truth.size, r.t.size)
    t_bl = r.t10k[::10][:n]
    mb = (t_bl >= w0) & (t_bl < w1)
    bl = impact_errors(t_bl[mb], bl_truth[:n][mb], r.t[m1], r.est[m1])
    delay = r.first_collision_s - raw["true_start_s"]
    raw["detection_delay_s"] = delay
    bl["detection_delay_s"] = r.first_collision_s - bl["true_start_s"]
    return raw, bl


def _worst(*delays: float) -> float:
    """The largest delay; NaN when any contact went undetected."""
    return math.nan if any(not math.isfinite(d) for d in delays) else max(delays)


def evaluate(kind: str, plant: PlantParams, cfg: ControllerConfig,
             scen: dict[str, Scenario], keep: bool = False) -> dict[str, Any]:
    """All metrics of one observer; ``keep`` adds the runs (for the plots) under ``_runs``."""
    runs = {name: run(plant, cfg, s) for name, s in scen.items()}
    out: dict[str, Any] = {}
    bl: dict[str, Any] = {}
    # (1) free move
    pos = abs(math.degrees(runs["free_move"].final_angle) - MOVE_DEG) / MOVE_DEG * 100.0
    out["position_error_pct"] = bl["position_error_pct"] = pos
    # (2) free hand and (3) device
    hand, hand_bl = _impact_metrics(runs["free_hand"])
    dev, dev_bl = _impact_metrics(runs["device"])
    for key in ("impact_torque_error_pct", "impact_duration_error_pct"):
        out[key], bl[key] = hand[key], hand_bl[key]
    # detection: the worse of the two impacts; a contact never detected is a miss (NaN)
    out["detection_delay_s"] = _worst(hand["detection_delay_s"], dev["detection_delay_s"])
    bl["detection_delay_s"] = _worst(hand_bl["detection_delay_s"], dev_bl["detection_delay_s"])
    # (4) push: the middle PUSH_AVG_S of the hold
    p = scen["push"].plant_params(plant).push
    mid = p.start_s + p.ramp_s + 0.5 * p.hold_s
    half = 0.5 * min(PUSH_AVG_S, 0.75 * p.hold_s)
    r = runs["push"]
    out["constant_torque_error_pct"] = constant_error(r.t, r.est, p.torque, mid - half, mid + half)
    bl["constant_torque_error_pct"] = out["constant_torque_error_pct"]
    out["band_limited"] = bl
    # per-scenario detail, and honesty about false triggers
    det = {}
    for name, d in (("free_hand", hand), ("device", dev)):
        det[name] = {k: d[k] for k in ("impact_torque_error_pct", "impact_duration_error_pct",
                                       "detection_delay_s", "true_peak", "est_peak",
                                       "true_duration_s", "est_duration_s")}
    fm = runs["free_move"]
    still = fm.t >= fm.t[-1] - 0.5
    det["free_move"] = {"false_collision": bool(np.nanmax(fm.collision) > 0),
                        "noise_rms_nm": float(np.std(fm.est[still])),
                        "final_deg": math.degrees(fm.final_angle)}
    push_t0 = p.start_s
    pre = runs["push"].collision[runs["push"].t < push_t0]
    det["push"] = {"false_collision_before_push": bool(pre.size and np.nanmax(pre) > 0),
                   "window_s": [mid - half, mid + half]}
    for name in ("free_hand", "device"):
        rr = runs[name]
        nz = np.flatnonzero(np.abs(rr.truth) > 1e-9)
        t_c = rr.t10k[nz[0]] if nz.size else math.inf
        det[name]["false_collision_before_contact"] = bool(
            np.any(rr.collision[rr.t < t_c - 1e-3] > 0))
    out["scenarios"] = det
    if keep:
        out["_runs"] = runs
    return out


def meets(metrics: dict[str, float], bar: dict[str, float] = OUR_BAR) -> dict[str, bool]:
    """Which metrics meet ``bar`` (a NaN or negative detection delay does not)."""
    res = {}
    for k, lim in bar.items():
        v = metrics.get(k, math.nan)
        ok = math.isfinite(v) and v <= lim
        if k == "detection_delay_s":
            ok = ok and v >= 0.0
        res[k] = ok
    return res


def pick_best(results: dict[str, dict[str, Any]]) -> str:
    """Most metrics meeting our bar; ties by the sum of errors normalised by our bar."""
    def score(name: str) -> tuple[int, float]:
        m = results[name]
        n = sum(meets(m).values())
        s = sum(abs(m[k]) / OUR_BAR[k] if math.isfinite(m[k]) else 1e9 for k in OUR_BAR)
        return (-n, s)

    return min(results, key=score)


def benchmark(observers: tuple[str, ...] = OBSERVERS, short: bool = False,
              base_cfg: ControllerConfig | None = None, keep: bool = False,
              collision: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The benchmark's JSON object (see docs/metrics.md)."""
    for o in observers:
        if o not in OBSERVERS:
            raise UsageError(f"unknown observer {o!r}; choose from {', '.join(OBSERVERS)}")
    if not observers:
        raise UsageError("no observer to benchmark")
    plant = bench_plant()
    scen = scenarios(short)
    collision = collision if collision is not None else COLLISION_TUNING
    results = {o: evaluate(o, plant, bench_config(o, base_cfg, collision.get(o)), scen, keep)
               for o in observers}
    return {"observers": results, "targets": dict(TARGETS), "our_bar": dict(OUR_BAR),
            "best": pick_best(results),
            "setup": {"model_error": f"plant j_m, j_l and friction x{MODEL_ERROR} of nominal",
                      "truth": "HIL tau_d at 10 kHz, unfiltered",
                      "estimate": "cmd tau_d_hat at 1 kHz",
                      "band_limited": f"scipy.signal.butter(4, {BAND_LIMIT_HZ:g} Hz) "
                                      "sosfiltfilt (zero phase), decimated to 1 kHz",
                      "impact": f"link at {IMPACT_SPEED} m/s at {LEVER} m into hand_fingers",
                      "collision_tuning": {o: collision.get(o, {}) for o in observers},
                      "short": short}}


# per-observer collision settings the benchmark overrides (reported in the output); none by
# default: each observer's detection floor (e.g. hosm's) already sets its threshold.
COLLISION_TUNING: dict[str, dict[str, Any]] = {}


# ---------------------------------------------------------------- output

def strip_runs(result: dict[str, Any]) -> dict[str, Any]:
    """The result without the kept runs (JSON-safe)."""
    obs = {k: {kk: vv for kk, vv in v.items() if kk != "_runs"}
           for k, v in result["observers"].items()}
    return {**result, "observers": obs}


def _fmt(key: str, v: float) -> str:
    if not math.isfinite(v):
        return "n/a"
    return f"{v * 1000:.1f} ms" if key == "detection_delay_s" else f"{v:.2f} %"


def format_table(result: dict[str, Any]) -> str:
    """The table of every observer beside the thesis targets and our bar."""
    names = list(result["observers"])
    labels = {"impact_duration_error_pct": "impact duration error",
              "position_error_pct": "position error (free move)",
              "impact_torque_error_pct": "peak impact torque error",
              "constant_torque_error_pct": "constant torque error",
              "detection_delay_s": "detection delay"}
    w = 16
    head = f"{'metric':<28}{'thesis':>9}{'our bar':>10}" + "".join(f"{n:>{w}}" for n in names)
    lines = ["errors against the true tau_d (10 kHz, unfiltered); * = meets our bar", head,
             "-" * len(head)]

    def rows(get: Any) -> None:
        for k in METRICS:
            tgt = f"<= {TARGETS[k] * 1000:g} ms" if k == "detection_delay_s" else \
                f"<= {TARGETS[k]:g} %"
            bar = f"<= {OUR_BAR[k] * 1000:g} ms" if k == "detection_delay_s" else \
                f"<= {OUR_BAR[k]:g} %"
            cells = ""
            for n in names:
                m = get(n)
                ok = meets(m)[k]
                cells += f"{_fmt(k, m[k]) + ('*' if ok else ' '):>{w}}"
            lines.append(f"{labels[k]:<28}{tgt:>9}{bar:>10}{cells}")

    rows(lambda n: result["observers"][n])
    lines += ["", "band-limited truth (" + result["setup"]["band_limited"] + ")", head,
              "-" * len(head)]
    rows(lambda n: result["observers"][n]["band_limited"])
    lines.append("")
    for n in names:
        sc = result["observers"][n]["scenarios"]
        fh, dv = sc["free_hand"], sc["device"]
        flags = [s for s, on in (("free move", sc["free_move"]["false_collision"]),
                                 ("hand", fh["false_collision_before_contact"]),
                                 ("device", dv["false_collision_before_contact"]),
                                 ("push", sc["push"]["false_collision_before_push"])) if on]
        dd = _fmt("detection_delay_s", fh["detection_delay_s"])
        lines.append(
            f"{n:>8}: noise {sc['free_move']['noise_rms_nm']:.2f} N m rms; hand peak "
            f"{fh['est_peak']:.2f}/{fh['true_peak']:.2f} N m, "
            f"{fh['est_duration_s'] * 1000:.1f}/{fh['true_duration_s'] * 1000:.1f} ms, "
            f"detect {dd}; device peak {dv['est_peak']:.2f}/{dv['true_peak']:.2f} N m "
            f"({dv['impact_torque_error_pct']:.1f} %)"
            + (f"; FALSE TRIGGER: {', '.join(flags)}" if flags else ""))
    tun = {k: v for k, v in result["setup"]["collision_tuning"].items() if v}
    if tun:
        lines.append(f"collision tuning per observer: {tun}")
    lines.append(f"best: {result['best']}")
    return "\n".join(lines)


def plot(result: dict[str, Any], out: Path) -> list[Path]:
    """One PNG per observer: estimated vs true tau_d over the free-hand impact, the device
    impact and the push (needs ``benchmark(keep=True)``)."""
    plt = headless_pyplot()

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, res in result["observers"].items():
        runs = res.get("_runs")
        if runs is None:
            continue
        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        for ax, key in zip(axes, ("free_hand", "device", "push"), strict=True):
            r = runs[key]
            if key == "push":
                lo, hi = 0.0, r.t[-1]
            else:
                nz = np.flatnonzero(np.abs(r.truth) > 1e-9)
                t_c = r.t10k[nz[0]] if nz.size else 0.0
                lo, hi = t_c - 0.03, t_c + 0.12
            m10 = (r.t10k >= lo) & (r.t10k <= hi)
            m1 = (r.t >= lo) & (r.t <= hi)
            ax.plot(r.t10k[m10], r.truth[m10], lw=1, label="true tau_d (10 kHz)")
            bl = band_limit(r.truth)[: r.t.size]
            ax.plot(r.t[: bl.size][m1[: bl.size]], bl[m1[: bl.size]], lw=1, ls="--",
                    label=f"true, band-limited {BAND_LIMIT_HZ:g} Hz")
            ax.plot(r.t[m1], r.est[m1], lw=1.2, label="tau_d_hat (1 kHz)")
            if math.isfinite(r.first_collision_s) and lo <= r.first_collision_s <= hi:
                ax.axvline(r.first_collision_s, color="r", lw=0.8, label="detected")
            ax.set_title(f"{name}: {key}")
            ax.set_xlabel("t (s)")
            ax.set_ylabel("N m at the link")
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        p = out / f"bench_{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
