"""Accuracy benchmark (``jointsense bench accuracy``): the thesis's table 1.1 on the HIL.

Every observer, with and without the load encoder, runs the same lockstep scenarios on the
nominal plant (each impact at K contact phases over one loop tick) and on seeded mismatched
plants (``hil.mismatch``). The truth is the HIL's tau_d at its internal rate (10 kHz, raw) and
its mean over each loop tick; the estimate is the step's ``tau_d_hat`` at 1 kHz. Detection
floors come from ``drive.tools.commission.floors`` on the nominal plant. The metric
definitions are in ``docs/metrics.md``; the functions here are the reference for them.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drive.errors import UsageError
from drive.report import headless_pyplot
from drive.scenario import Scenario, check_phases
from drive.sim import run_signals
from drive.tools.cluster import Progress, fan_out
from drive.tools.commission.floors import calibrate_floors
from firmware_py.config import ControllerConfig
from firmware_py.tomlconf import replace
from hil import mismatch
from hil.params import PlantParams

OBSERVERS = ("lpf_dob", "medob", "hosm", "flex_kf")
SENSOR_SETS = {"load_encoder": True, "motor_only": False}  # loop.use_load_encoder
# a sensor set may name the drive profile it runs over: "motor_only@odrive" (default jointsense)


def bars_of(sensor_set: str) -> dict[str, float]:
    """Our bar with the load encoder, the thesis's tolerances without, on any profile."""
    return BARS["load_encoder" if split_set(sensor_set)[0] else "motor_only"]


def split_set(sensor_set: str) -> tuple[bool, str]:
    """(use_load_encoder, drive profile) of a sensor set name; an unknown one is a UsageError."""
    base, _, profile = sensor_set.partition("@")
    if base not in SENSOR_SETS:
        raise UsageError(f"unknown sensor set {sensor_set!r}; choose from "
                         f"{', '.join(SENSOR_SETS)} (optionally @odrive or @mit)")
    return SENSOR_SETS[base], profile or "jointsense"
NEEDS_LOAD_ENCODER = ("medob",)
# thesis table 1.1 (detection: ISO/TS 15066, 0.5 s); our bar is half of each, detection 20 ms;
# the device impact has the impact-torque tolerance on the raw truth
TARGETS = {"impact_duration_error_pct": 50.0, "position_error_pct": 1.0,
           "impact_torque_error_pct": 10.0, "device_impact_torque_error_pct": 10.0,
           "constant_torque_error_pct": 5.0, "detection_delay_s": 0.5}
OUR_BAR = {"impact_duration_error_pct": 25.0, "position_error_pct": 0.5,
           "impact_torque_error_pct": 5.0, "device_impact_torque_error_pct": 5.0,
           "constant_torque_error_pct": 2.5, "detection_delay_s": 0.020}
BARS = {"load_encoder": OUR_BAR, "motor_only": TARGETS}
# reported, no bar; impact_torque_sampling_pct is the truth's own: its tick-mean peak against
# what exact angle samples resolve of it, and constant_torque_scale_bound_pct what the model's
# K_t and gravity alone put on a current-based push estimate (no estimator enters either)
INFO = ("impact_torque_error_raw_pct", "impact_torque_sampling_pct", "push_position_error_pct",
        "constant_torque_scale_bound_pct")
METRICS = (*OUR_BAR, *INFO)
PHASES = 8
DRAWS = 16
SEED = 1

EDGE_FRACTION = 0.05  # impact start/end: first/last sample above 5 % of the peak
IMPACT_WINDOW_S = 0.10  # impact analysis window after the first true contact
PRE_WINDOW_S = 0.02  # and before it

MOVE_DEG = 30.0
LEVER = 0.5  # m
IMPACT_SPEED = 0.25  # m/s of the link at the contact point (hand_fingers v_rel_max is higher)
SURFACE_DEG = 20.0
PUSH_TORQUE = 10.0  # N m
PUSH_START_S = 0.3
PUSH_RAMP_S = 0.1
PUSH_HOLD_S = 2.0
PUSH_AVG_S = 1.5  # the middle 1.5 s of the 2 s hold
TYPE1_A_D = 1.0e-3  # rad/N m of the type-1 push: 10 N m gives way by 10 mrad
TYPE1_R_D = 2.0  # J / J_d; at r_d = 1 the tau_d_hat terms of eq. 3.7 cancel (type 1 = type 2)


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
            "true_duration_s": tr.duration + dt_true, "est_duration_s": es.duration + dt_est}


def constant_error(t_est: np.ndarray, y_est: np.ndarray, true_torque: float, t0: float,
                   t1: float) -> float:
    """|mean(estimate over [t0, t1)) - true| / |true| * 100 (the push's constant torque)."""
    m = (t_est >= t0) & (t_est < t1)
    if not np.any(m):
        raise ValueError("no estimate samples in the averaging window")
    return pct_error(float(np.mean(y_est[m])), true_torque)


def scale_bound(r: Run, cfg: ControllerConfig, plant: PlantParams, t0: float, t1: float,
                true_torque: float) -> float:
    """|mean over [t0, t1) of what the model's ratio, K_t and gravity alone put on the current
    route's balance (seed 000 eq. 2.3), N K_t i - tau_g, every other term exact| / |true| * 100
    (docs/metrics.md, "Scale bound"): 0 on the nominal plant."""
    m = (r.t >= t0) & (r.t < t1)
    if not np.any(m):
        raise ValueError("no samples in the averaging window")
    mod = cfg.model
    tau_m = r.true_motor_torque[m]  # the plant's K_t times its current
    model_side = mod.ratio * mod.kt / plant.motor.kt * tau_m \
        - mod.gravity_gain * np.cos(r.true_angle[m] + mod.gravity_offset)
    plant_side = plant.gearbox.ratio * tau_m - np.array(
        [plant.gravity_torque(float(a)) for a in r.true_angle[m]])
    return abs(float(np.mean(model_side - plant_side))) / abs(true_torque) * 100.0


def tick_mean(truth: np.ndarray, substeps: int) -> np.ndarray:
    """The truth averaged over each loop tick (what an ideal torque sensor sampled at the loop
    rate gives): sample k covers internal samples k*substeps to (k+1)*substeps - 1."""
    n = truth.size // substeps * substeps
    return np.asarray(truth[:n], float).reshape(-1, substeps).mean(axis=1)


def sampled_truth(truth: np.ndarray, substeps: int) -> np.ndarray:
    """The truth as the second difference of exact angle samples sees it: under the triangle of
    two loop ticks centred on each sample instant (docs/metrics.md, "Sampling bound")."""
    k = np.concatenate([np.arange(1, substeps + 1), np.arange(substeps - 1, 0, -1)])
    return np.convolve(np.asarray(truth, float), k / substeps**2, mode="same")[::substeps]


def badness(key: str, v: float) -> float:
    """How bad a value is, for ordering: a NaN (a miss) and, for the detection delay, a
    delay <= 0 (detection before contact: a false trigger) are worse than any value."""
    if not math.isfinite(v) or (key == "detection_delay_s" and v <= 0.0):
        return math.inf
    return v


def worst(key: str, values: list[float]) -> float:
    """The worst of ``values`` (by ``badness``)."""
    return max(values, key=lambda v: badness(key, v)) if values else math.nan


def median(key: str, values: list[float]) -> float:
    """The median of ``values`` ordered by ``badness`` (upper median for an even count)."""
    if not values:
        return math.nan
    return sorted(values, key=lambda v: badness(key, v))[len(values) // 2]


def summary(key: str, phases: list[float], draws: list[float]) -> dict[str, float]:
    """mean and worst over the phases, median and worst over the mismatched plants."""
    mean = statistics.fmean(phases) if all(badness(key, v) < math.inf for v in phases) \
        else worst(key, phases)
    return {"mean": mean, "worst": worst(key, phases), "median_mismatch": median(key, draws),
            "worst_mismatch": worst(key, draws)}


# ---------------------------------------------------------------- scenarios and runs

def scenarios(short: bool = False) -> dict[str, Scenario]:
    """free_move, free_hand, device, push and push_type1 (``short`` trims them for tests)."""
    hold = 1.0 if short else PUSH_HOLD_S
    contact = {"region": "hand_fingers", "surface_deg": SURFACE_DEG, "lever": LEVER,
               "side": "above", "speed": 0.0, "start_s": 0.0}
    push = Scenario("push", PUSH_START_S + 2 * PUSH_RAMP_S + hold + 0.1,
                    plant={"push": {"torque": PUSH_TORQUE, "start_s": PUSH_START_S,
                                    "hold_s": hold, "ramp_s": PUSH_RAMP_S}})
    return {
        "free_move": Scenario("free_move", 1.6 if short else 2.0, moves=((0.1, MOVE_DEG),)),
        # the link cruises at IMPACT_SPEED from about 0.25 s and meets the surface at ~0.8 s
        "free_hand": Scenario("free_hand", IMPACT_LEN_S, moves=((0.1, 60.0),),
                              plant={"contact": {"kind": "free", **contact}}),
        "device": Scenario("device", IMPACT_LEN_S, moves=((0.1, 60.0),),
                           plant={"contact": {"kind": "device", **contact}}),
        "push": push,
        "push_type1": Scenario("push_type1", push.duration_s, plant=push.plant),
    }


IMPACT_LEN_S = 1.0


def phase_shift_deg(phase: float) -> float:
    """The surface moved by ``phase`` of the link's travel in one tick at the impact speed."""
    return math.degrees(phase * IMPACT_SPEED / LEVER / 1000.0)


def bench_config(kind: str, sensor_set: str = "load_encoder",
                 base: ControllerConfig | None = None,
                 floors: dict[str, float] | None = None) -> ControllerConfig:
    """The controller for one observer and sensor set: link speed limited to the impact
    speed, so the link strikes at IMPACT_SPEED; the calibrated floors; else the defaults."""
    cfg = base or ControllerConfig()
    over: dict[str, Any] = {"observer": {"kind": kind},
                            "trajectory": {"max_speed": IMPACT_SPEED / LEVER},
                            "loop": {"use_load_encoder": split_set(sensor_set)[0]},
                            "drive": {"profile": split_set(sensor_set)[1],
                                      "watchdog_confirmed": True}}
    if floors:
        over["collision"] = {"floors": dict(floors)}
    return replace(cfg, over)


def bench_plant(sensor_set: str, draw: dict[str, Any] | None = None) -> PlantParams:
    """The nominal plant (equal to the nominal model), or a mismatched draw, with or without
    the load encoder."""
    over: dict[str, Any] = {"link": {"load_encoder": split_set(sensor_set)[0]}}
    p = replace(PlantParams(), draw) if draw else PlantParams()
    return replace(p, over)


@dataclass
class Run:
    """The signals of one run: 1 kHz loop samples and the 10 kHz truth, each sample stamped
    at the time of the state it comes from (docs/metrics.md, "Timestamps")."""

    t: np.ndarray
    est: np.ndarray
    collision: np.ndarray
    true_angle: np.ndarray
    true_motor_torque: np.ndarray
    ref_pos: np.ndarray
    t10k: np.ndarray
    truth: np.ndarray
    substeps: int
    first_collision_s: float
    final_angle: float


def run(plant: PlantParams, cfg: ControllerConfig, scenario: Scenario) -> Run:
    """Run one scenario in lockstep and read back the signals."""
    res, data = run_signals(scenario.plant_params(plant), cfg, scenario, trace=True)
    truth = np.asarray(res.trace, float)
    sub = plant.simulation.substeps
    t10k = np.arange(truth.size) / (plant.simulation.loop_hz * sub)
    k = res.loop.stats.first_collision_tick
    return Run(t=data["t"], est=data["cmd_tau_d_hat"], collision=data["cmd_collision"],
               true_angle=data["true_load_angle"], true_motor_torque=data["true_motor_torque"],
               ref_pos=data["cmd_ref_pos"], t10k=t10k,
               truth=truth, substeps=sub, first_collision_s=k * cfg.dt if k >= 0 else math.nan,
               final_angle=float(res.hil.x.th_l))


def contact_sample(r: Run) -> int:
    """Index of the first internal truth sample with contact (-1: never touched)."""
    nz = np.flatnonzero(np.abs(r.truth) > 1e-9)
    return int(nz[0]) if nz.size else -1


def impact_metrics(r: Run) -> dict[str, float]:
    """Peak and duration errors against the raw and the tick-mean truth, and the detection
    delay (negative: flagged before contact)."""
    n0 = contact_sample(r)
    if n0 < 0:  # never touched (e.g. a false trigger stopped the link first)
        return {"peak_raw": math.nan, "peak_tick": math.nan, "peak_sampling": math.nan,
                "duration": math.nan,
                "delay": r.first_collision_s - math.inf if math.isfinite(r.first_collision_s)
                else math.nan, "contact_sample": -1, "true_peak": math.nan,
                "est_peak": math.nan}
    t_c = r.t10k[n0]
    w0, w1 = t_c - PRE_WINDOW_S, t_c + IMPACT_WINDOW_S
    m10 = (r.t10k >= w0) & (r.t10k < w1)
    m1 = (r.t >= w0) & (r.t < w1)
    raw = impact_errors(r.t10k[m10], r.truth[m10], r.t[m1], r.est[m1])
    tm = tick_mean(r.truth, r.substeps)
    t_tm = np.arange(tm.size) * (r.substeps * (r.t10k[1] - r.t10k[0]))
    mt = (t_tm >= w0 - 1e-3) & (t_tm < w1)
    tick = impact_errors(t_tm[mt], tm[mt], r.t[m1], r.est[m1])
    seen = sampled_truth(r.truth, r.substeps)[:tm.size][mt]
    return {"peak_raw": raw["impact_torque_error_pct"],
            "peak_tick": tick["impact_torque_error_pct"],
            "peak_sampling": pct_error(float(seen[np.argmax(np.abs(seen))]), tick["true_peak"]),
            "duration": raw["impact_duration_error_pct"],
            "delay": detection_delay(r, n0), "contact_sample": n0,
            "true_peak": raw["true_peak"], "true_peak_tick": tick["true_peak"],
            "est_peak": raw["est_peak"]}


def detection_delay(r: Run, n0: int) -> float:
    """First flagged tick k less the first internal sample with contact n0, in s (docs/
    metrics.md, "Timestamps"): <= 0 when flagged before contact (10 k <= n0), NaN if never.
    Not from the impact's 5 % edge: a clamp's first touch can fall below 5 % of its later
    peak before the compression builds, which read a detection 1.3 ms after the touch as
    0.7 ms before it."""
    if not math.isfinite(r.first_collision_s):
        return math.nan
    h = r.t10k[1] - r.t10k[0]  # the internal sample period
    k = round(r.first_collision_s / (r.substeps * h))
    return (k * r.substeps - n0) * h


def push_window(scen: Scenario, plant: PlantParams) -> tuple[float, float, float]:
    """(t0, t1, torque): the middle PUSH_AVG_S of the push's hold."""
    p = scen.plant_params(plant).push
    mid = p.start_s + p.ramp_s + 0.5 * p.hold_s
    half = 0.5 * min(PUSH_AVG_S, 0.75 * p.hold_s)
    return mid - half, mid + half, p.torque


def job(task: tuple[Any, ...]) -> dict[str, float]:
    """One run of the benchmark and its figures (a process-pool task):
    (scenario, sensor set, observer, plant draw, contact phase, short, floors[, base config])."""
    name, sset, kind, draw, phase, short, floors = task[:7]
    base = task[7] if len(task) > 7 else None
    plant = bench_plant(sset, draw)
    cfg = bench_config(kind, sset, base=base, floors=floors)
    scen = scenarios(short)[name]
    if name in ("free_hand", "device"):
        c = scen.plant["contact"]
        scen = Scenario(scen.name, scen.duration_s, scen.moves, plant={
            "contact": {**c, "surface_deg": c["surface_deg"] + phase_shift_deg(phase)}})
    if name == "push_type1":  # eq. 3.7: the link gives way by A_d tau_d; no reaction
        cfg = replace(cfg, {"impedance": {"type": 1, "a_d": TYPE1_A_D, "r_d": TYPE1_R_D},
                            "collision": {"reaction": "none"}})
    r = run(plant, cfg, scen)
    out: dict[str, float] = {}
    if name == "free_move":
        out["position_error_pct"] = abs(math.degrees(r.final_angle) - MOVE_DEG) / MOVE_DEG * 100
        out["false_trigger"] = float(np.nanmax(r.collision) > 0)
        still = r.t >= r.t[-1] - 0.5
        out["noise_rms_nm"] = float(np.std(r.est[still]))
    elif name in ("free_hand", "device"):
        out.update(impact_metrics(r))
    else:
        t0, t1, torque = push_window(scen, plant)
        if name == "push":
            out["constant_torque_error_pct"] = constant_error(r.t, r.est, torque, t0, t1)
            out["scale_bound_pct"] = scale_bound(r, cfg, scen.plant_params(plant), t0, t1,
                                                 torque)
        else:  # deviation from the reference against the compliance A_d tau (eq. 3.11)
            m = (r.t >= t0) & (r.t < t1)
            dev = float(np.mean(r.ref_pos[m] - r.true_angle[m]))
            # a positive push opposes positive motion: the link gives way below its reference
            out["push_position_error_pct"] = pct_error(dev, TYPE1_A_D * torque)
        out["false_trigger"] = float(np.nanmax(r.collision[r.t < PUSH_START_S]) > 0)
    return out


def observers_for(sensor_set: str, observers: tuple[str, ...]) -> tuple[str, ...]:
    """The observers that can run with ``sensor_set`` (medob needs the load encoder)."""
    return tuple(o for o in observers
                 if split_set(sensor_set)[0] or o not in NEEDS_LOAD_ENCODER)


def _floor_job(task: tuple[str, str]) -> float:
    """One observer's floor on the nominal plant, from its free motion without the reaction
    (as ``on_plant``): an observer whose built-in floor is below its noise would flag and
    react, and the reacted motion's residuals are not the free motion's."""
    sset, kind = task
    return calibrate_floors(bench_config(kind, sset), bench_plant(sset), (kind,),
                            react=False)[kind]


def _metrics_of(runs: dict[str, dict[str, float]]) -> dict[str, float]:
    """The benchmark's metrics from one plant's runs (free_hand and device at one phase)."""
    hand, dev = runs["free_hand"], runs["device"]
    return {"impact_duration_error_pct": hand["duration"],
            "position_error_pct": runs["free_move"]["position_error_pct"],
            "impact_torque_error_pct": hand["peak_tick"],
            "impact_torque_error_raw_pct": hand["peak_raw"],
            "impact_torque_sampling_pct": hand["peak_sampling"],
            "device_impact_torque_error_pct": dev["peak_raw"],
            "constant_torque_error_pct": runs["push"]["constant_torque_error_pct"],
            "constant_torque_scale_bound_pct": runs["push"]["scale_bound_pct"],
            "detection_delay_s": worst("detection_delay_s", [hand["delay"], dev["delay"]]),
            "push_position_error_pct": runs["push_type1"]["push_position_error_pct"]}


def benchmark(observers: tuple[str, ...] = OBSERVERS, short: bool = False,
              phases: int = PHASES, draws: int = DRAWS, seed: int = SEED,
              sensor_sets: tuple[str, ...] = tuple(SENSOR_SETS),
              workers: int | None = None,
              progress: Progress | None = None) -> dict[str, Any]:
    """The benchmark's JSON object (see docs/metrics.md); ``progress`` is told of the runs
    (after the floors). Interrupted (Ctrl-C, SIGTERM), the
    KeyboardInterrupt carries as ``partial`` the same object over the observers whose runs
    all finished, with no ``best``."""
    for o in observers:
        if o not in OBSERVERS:
            raise UsageError(f"unknown observer {o!r}; choose from {', '.join(OBSERVERS)}")
    for ss in sensor_sets:
        split_set(ss)
    if not observers or not sensor_sets:
        raise UsageError("no observer to benchmark")
    check_phases(phases)
    if draws < 1:
        raise UsageError("--draws must be >= 1")
    pairs = [(ss, o) for ss in sensor_sets for o in observers_for(ss, observers)]
    plants = mismatch.draws(draws, seed)
    setup = {"plant": "nominal plant = the controller's nominal model; phases on it",
             "phases": phases, "draws": draws, "seed": seed,
             "mismatch": f"{draws} plants, hil.mismatch (Latin hypercube): +-10 % on "
                         + ", ".join(p for p in mismatch.PARAMS if p != "backlash")
                         + "; backlash x0.5 to x2; draw k at phase k/draws",
             "truth": "HIL tau_d at 10 kHz (raw) and its mean over each 1 ms tick",
             "estimate": "cmd tau_d_hat at 1 kHz",
             "impact": f"link at {IMPACT_SPEED} m/s at {LEVER} m into hand_fingers",
             "floors": "drive.tools.commission.floors: peak + 3 rms of |tau_d_hat| past the "
                       "step's allowance on a free motion of the nominal plant, per sensor set",
             "bar_value": "the worse of the worst phase and the median mismatch",
             "short": short}
    floors: dict[str, dict[str, float]] = {ss: {} for ss in sensor_sets}
    done: dict[tuple[Any, ...], dict[str, float]] = {}
    keys: list[tuple[Any, ...]] = []
    n_runs = len(pairs) * (3 + 2 * phases + 5 * draws)
    try:
        fl = fan_out(_floor_job, [(p,) for p in pairs], workers)
        for (ss, o), f in zip(pairs, fl, strict=True):
            floors[ss][o] = f
        tasks: list[tuple[Any, ...]] = []
        for ss, o in pairs:
            f = floors[ss]
            for name in ("free_move", "push", "push_type1"):
                tasks.append((name, ss, o, None, 0.0, short, f))
            for j in range(phases):
                for name in ("free_hand", "device"):
                    tasks.append((name, ss, o, None, j / phases, short, f))
            for k, d in enumerate(plants):
                for name in ("free_move", "free_hand", "device", "push", "push_type1"):
                    tasks.append((name, ss, o, d, k / draws, short, f))
        keys = [(t[0], t[1], t[2], id(t[3]), t[4]) for t in tasks]
        done = dict(zip(keys, fan_out(job, [(t,) for t in tasks], workers, progress),
                        strict=True))
    except KeyboardInterrupt as exc:  # the observers whose runs all finished are reported
        done = {k: r for k, r in zip(keys, getattr(exc, "partial_rows", []), strict=False)
                if r is not None}
        part = _aggregate(pairs, sensor_sets, done, plants, phases, draws, floors, setup)
        ran = [f"{o} ({ss})" for ss, r in part["results"].items() for o in r]
        part["interrupted"] = (f"after {len(done)} of {n_runs} runs: figures for "
                               f"{', '.join(ran) or 'no observer'}; no best")
        part["best"] = {}
        exc.partial = part  # type: ignore[attr-defined]
        raise
    return _aggregate(pairs, sensor_sets, done, plants, phases, draws, floors, setup)


def _aggregate(pairs: list[tuple[str, str]], sensor_sets: tuple[str, ...],
               done: dict[tuple[Any, ...], dict[str, float]], plants: list[Any], phases: int,
               draws: int, floors: dict[str, dict[str, float]],
               setup: dict[str, Any]) -> dict[str, Any]:
    """The benchmark's JSON object from the runs ``done``, over the pairs all of whose runs
    are in it."""
    results: dict[str, dict[str, Any]] = {ss: {} for ss in sensor_sets}
    detail: dict[str, dict[str, Any]] = {ss: {} for ss in sensor_sets}
    for ss, o in pairs:
        def get(name: str, d: Any, ph: float, ss: str = ss, o: str = o) -> dict[str, float]:
            return done[(name, ss, o, id(d), ph)]

        try:
            nominal = {nm: get(nm, None, 0.0) for nm in ("free_move", "push", "push_type1")}
            hand = [get("free_hand", None, j / phases) for j in range(phases)]
            per_phase = [_metrics_of({**nominal, "free_hand": hand[j],
                                      "device": get("device", None, j / phases)})
                         for j in range(phases)]
            per_draw = [_metrics_of({nm: get(nm, d, k / draws) for nm in
                                     ("free_move", "free_hand", "device", "push",
                                      "push_type1")})
                        for k, d in enumerate(plants)]
        except KeyError:  # a run of this pair did not finish (interrupted)
            continue
        results[ss][o] = {key: summary(key, [m[key] for m in per_phase],
                                       [m[key] for m in per_draw]) for key in METRICS}
        false = false_triggers(
            [get(nm, d, ph) for nm, d, ph in [("free_move", None, 0.0), ("push", None, 0.0)]
             + [("free_move", d, k / draws) for k, d in enumerate(plants)]
             + [("push", d, k / draws) for k, d in enumerate(plants)]], per_phase + per_draw)
        detail[ss][o] = {"false_triggers": false,
                         "noise_rms_nm": nominal["free_move"]["noise_rms_nm"],
                         "free_hand_true_peak_nm": [h["true_peak"] for h in hand],
                         "free_hand_true_peak_tick_nm": [h.get("true_peak_tick", math.nan)
                                                         for h in hand],
                         "free_hand_est_peak_nm": [h["est_peak"] for h in hand],
                         "contact_sample_in_tick": [h["contact_sample"] % 10 for h in hand],
                         # per mismatched plant, in draw order (hil.mismatch.factors)
                         "push_error_pct_per_draw": [m["constant_torque_error_pct"]
                                                     for m in per_draw],
                         "push_scale_bound_pct_per_draw": [
                             m["constant_torque_scale_bound_pct"] for m in per_draw]}
    best = {ss: pick_best(results[ss], bars_of(ss)) for ss in sensor_sets if results[ss]}
    return {"results": results, "best": best, "targets": dict(TARGETS),
            "our_bar": dict(OUR_BAR), "bars": {ss: bars_of(ss) for ss in sensor_sets},
            "floors": floors, "detail": detail, "setup": setup}


def on_plant(draw: dict[str, Any] | None, base: ControllerConfig, phases: int = 4,
             observers: tuple[str, ...] = OBSERVERS,
             sensor_sets: tuple[str, ...] = tuple(SENSOR_SETS),
             short: bool = False) -> dict[str, Any]:
    """The accuracy scenarios on one plant (``draw``: its tables; None: the nominal plant)
    under a controller whose model is ``base`` (a commissioned model.toml): the impacts at
    ``phases`` contact phases, floors by the calibration rule on that plant, the worst phase
    per metric; per sensor set the best observer and whether it meets the thesis's
    tolerances and our bar, and which of the sensor set's bars each observer meets."""
    out: dict[str, Any] = {}
    for ss in sensor_sets:
        cfg_ss = replace(base, {"loop": {"use_load_encoder": split_set(ss)[0]}})
        plant = bench_plant(ss, draw)
        res: dict[str, dict[str, Any]] = {}
        false: dict[str, int] = {}
        for o in observers_for(ss, observers):
            f = calibrate_floors(bench_config(o, ss, base=cfg_ss), plant, (o,), react=False)
            fixed = {nm: job((nm, ss, o, draw, 0.0, short, f, cfg_ss))
                     for nm in ("free_move", "push", "push_type1")}
            per_phase = [_metrics_of({**fixed, **{nm: job((nm, ss, o, draw, j / phases, short,
                                                           f, cfg_ss))
                                                  for nm in ("free_hand", "device")}})
                         for j in range(phases)]
            w = {k: worst(k, [m[k] for m in per_phase]) for k in METRICS}
            # one plant: the bars judge its worst phase (there is no mismatch draw to take
            # the median of)
            res[o] = {k: {"worst": v, "median_mismatch": v} for k, v in w.items()}
            false[o] = false_triggers([fixed["free_move"], fixed["push"]], per_phase)
        best = pick_best(res, bars_of(ss))
        m, clean = res[best], not false[best]
        out[ss] = {"best": best, "meets_thesis": all(meets(m, TARGETS).values()) and clean,
                   "meets_our_bar": all(meets(m, OUR_BAR).values()) and clean,
                   "worst": {o: {k: v["worst"] for k, v in r.items()} for o, r in res.items()},
                   "meets_bar": {o: meets(r, bars_of(ss)) for o, r in res.items()},
                   "false_triggers": false}
    return out


def false_triggers(runs: list[dict[str, float]], metrics: list[dict[str, float]]) -> int:
    """Contact-free runs that flagged a collision, and impacts flagged before the contact."""
    return (sum(int(r.get("false_trigger", 0.0)) for r in runs)
            + sum(m["detection_delay_s"] <= 0 for m in metrics))


def bar_value(m: dict[str, dict[str, float]], key: str) -> float:
    """What a bar is judged on: the worse of the worst phase and the median mismatched plant."""
    a, b = m[key]["worst"], m[key]["median_mismatch"]
    return a if badness(key, a) >= badness(key, b) else b


def meets(m: dict[str, dict[str, float]], bar: dict[str, float]) -> dict[str, bool]:
    """Which barred metrics meet ``bar`` (a NaN or a detection delay <= 0 does not)."""
    return {k: badness(k, bar_value(m, k)) <= lim for k, lim in bar.items()}


def pick_best(results: dict[str, dict[str, Any]], bar: dict[str, float]) -> str:
    """Most metrics meeting ``bar``; ties by the sum of the bar values normalised by the bar."""
    def score(name: str) -> tuple[int, float]:
        m = results[name]
        n = sum(meets(m, bar).values())
        s = sum(min(badness(k, bar_value(m, k)), 1e9) / bar[k] for k in bar)
        return (-n, s)

    return min(results, key=score)


# ---------------------------------------------------------------- output

def _fmt(key: str, v: float) -> str:
    if not math.isfinite(v):
        return "n/a"
    return f"{v * 1000:.1f} ms" if key == "detection_delay_s" else f"{v:.2f} %"


LABELS = {"impact_duration_error_pct": "impact duration",
          "position_error_pct": "position (free move)",
          "impact_torque_error_pct": "hand peak (tick-mean)",
          "device_impact_torque_error_pct": "device peak (raw)",
          "constant_torque_error_pct": "constant torque",
          "detection_delay_s": "detection delay",
          "impact_torque_error_raw_pct": "hand peak (raw), info",
          "impact_torque_sampling_pct": "hand peak sampling, info",
          "push_position_error_pct": "type-1 push give, info",
          "constant_torque_scale_bound_pct": "push scale bound, info"}


def format_table(result: dict[str, Any]) -> str:
    """Per sensor set, every observer: worst phase / median mismatch / worst mismatch, with
    MISS where the bar value misses the set's bar."""
    s = result["setup"]
    lines = [f"{s['phases']} contact phases on the nominal plant; {s['draws']} mismatched "
             "plants; cell = worst phase / median mismatch / worst mismatch"]
    if "interrupted" in result:
        lines.insert(0, f"INTERRUPTED {result['interrupted']}")
    for ss, res in result["results"].items():
        if not res:
            continue
        bar = result["bars"][ss]
        names = list(res)
        w = 30
        lines += ["", f"{ss} (bar: {'ours' if bar is OUR_BAR else 'thesis'}); floors "
                  + ", ".join(f"{k} {v:.1f} N m" for k, v in result["floors"][ss].items())]
        head = f"{'metric':<24}{'bar':>9}" + "".join(f"{n:>{w}}" for n in names)
        lines += [head, "-" * len(head)]
        for k in METRICS:
            lim = bar.get(k)
            lim_s = "-" if lim is None else (f"{lim * 1000:g} ms" if k == "detection_delay_s"
                                            else f"{lim:g} %")
            cells = ""
            for n in names:
                m = res[n][k]
                txt = "/".join(_fmt(k, m[x]).replace(" ", "") for x in
                               ("worst", "median_mismatch", "worst_mismatch"))
                if lim is not None and not meets(res[n], {k: lim})[k]:
                    txt += " MISS"
                cells += f"{txt:>{w}}"
            lines.append(f"{LABELS[k]:<24}{lim_s:>9}{cells}")
        det = result["detail"][ss]
        lines.append("false triggers: " + ", ".join(f"{n} {det[n]['false_triggers']}"
                                                    for n in names))
        if ss in result["best"]:
            lines.append(f"best ({ss}): {result['best'][ss]}")
    return "\n".join(lines)


def plot(out: Path, floors: dict[str, float]) -> list[Path]:
    """One PNG per observer of ``floors`` (the benchmark's load-encoder floors; nominal plant,
    phase 0): estimated vs true tau_d (raw and tick-mean) over the free-hand impact, the
    device impact and the push."""
    plt = headless_pyplot()

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    plant = bench_plant("load_encoder")
    for name in floors:
        cfg = bench_config(name, floors=floors)
        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        for ax, key in zip(axes, ("free_hand", "device", "push"), strict=True):
            r = run(plant, cfg, scenarios()[key])
            n0 = contact_sample(r)
            if key == "push" or n0 < 0:
                lo, hi = 0.0, r.t[-1]
            else:
                lo, hi = r.t10k[n0] - 0.03, r.t10k[n0] + 0.12
            m10 = (r.t10k >= lo) & (r.t10k <= hi)
            m1 = (r.t >= lo) & (r.t <= hi)
            tm = tick_mean(r.truth, r.substeps)
            t_tm = np.arange(tm.size) / 1000.0
            mt = (t_tm >= lo) & (t_tm <= hi)
            ax.plot(r.t10k[m10], r.truth[m10], lw=1, label="true tau_d (10 kHz)")
            ax.step(t_tm[mt], tm[mt], where="post", lw=1, ls="--", label="true, tick mean")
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
