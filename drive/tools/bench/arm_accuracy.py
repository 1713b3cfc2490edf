"""``jointsense bench accuracy --preset rdht2``: the arm's Cartesian force estimate against the
HIL's truth.

The arm demo (``drive.scenario.arm_demo``: a Cartesian circle, a known push on the end
effector) runs in lockstep, in-process, with the push's start swept over K phases of one loop
tick and on both sensor sets (with and without the load encoders). While the true external
force exceeds ``CONTACT_N``, the error is |F_hat - F| (the controller's J^-T tau_hat, damped
least squares, against the HIL's force on the arm), in N: its mean and its maximum per run;
the figure is the worst run, also over the push's hold alone (true force within 2 % of its
peak: the ramps left out). Seed 003's anchor is its closed-loop force tracking (average
0.16 N, max 0.46 N), printed beside it: that is a tracking error, this an estimation error.
"""

from __future__ import annotations

import statistics
from dataclasses import replace
from typing import Any

import numpy as np

from drive.scenario import arm_demo
from drive.sim import run_signals
from firmware_py.config import system_from_mapping
from firmware_py.tomlconf import replace as override
from hil.presets import arm_preset
from hil.server import arm_group

CONTACT_N = 0.5  # N of true force that counts as in contact
HOLD_FRACTION = 0.98  # of the peak true force: the push is held
ANCHOR = {"mean_n": 0.16, "max_n": 0.46,
          "what": "seed 003 closed-loop Cartesian force tracking (average, max)"}
SENSOR_SETS = {"load_encoder": True, "motor_encoder_only": False}
TAIL_S = 0.5  # s the run lasts past the push


def run_case(name: str, phase: float, load_encoder: bool) -> dict[str, Any]:
    """One arm demo with the push shifted by ``phase`` of a tick; its error figures."""
    pr = arm_preset(name)
    base = arm_demo()
    push = dict(base.plant.get("push", {}))
    rate = pr.arm_params().joints[0].simulation.loop_hz
    push["start_s"] = push.get("start_s", 0.0) + phase / rate
    end = push["start_s"] + 2 * push.get("ramp_s", 0.1) + push.get("hold_s", 0.0)
    scenario = replace(base, plant={**base.plant, "push": push},
                       duration_s=min(base.duration_s, end + TAIL_S))
    params = pr.arm_params(scenario.plant)
    system = system_from_mapping(pr.config)
    system = replace(system, axes=tuple(override(c, {"loop": {"use_load_encoder": load_encoder}})
                                        for c in system.axes))
    nodes = [c.loop.node_id for c in system.axes]
    r, d = run_signals(params.joints, system, scenario,
                       hil=lambda bus: arm_group(bus, params, nodes))
    true = np.hypot(d["true_fx"], d["true_fy"])
    err = np.hypot(d["fx_hat"] - d["true_fx"], d["fy_hat"] - d["true_fy"])
    on = true > CONTACT_N
    hold = true > HOLD_FRACTION * true.max()  # the push held, its ramps left out
    return {"phase": phase, "sensor_set": "load_encoder" if load_encoder else
            "motor_encoder_only", "faulted": r.loop.faulted, "contact_ticks": int(on.sum()),
            "mean_n": _mean(err[on]), "max_n": _max(err[on]),
            "hold_mean_n": _mean(err[hold]), "hold_max_n": _max(err[hold]),
            "dls_ticks": int(d["dls_active"].sum())}


def _mean(v: np.ndarray) -> float:
    return float(v.mean()) if v.size else float("nan")


def _max(v: np.ndarray) -> float:
    return float(v.max()) if v.size else float("nan")


def benchmark(name: str = "rdht2", phases: int = 4) -> dict[str, Any]:
    """Every phase on both sensor sets; the worst run's mean and max error."""
    runs = [run_case(name, k / phases, le) for le in SENSOR_SETS.values()
            for k in range(phases)]
    return {"preset": name, "phases": phases, "contact_threshold_n": CONTACT_N,
            "runs": runs, "mean_n": statistics.fmean(r["mean_n"] for r in runs),
            "worst_mean_n": max(r["mean_n"] for r in runs),
            "worst_max_n": max(r["max_n"] for r in runs),
            "worst_hold_mean_n": max(r["hold_mean_n"] for r in runs),
            "worst_hold_max_n": max(r["hold_max_n"] for r in runs), "anchor": ANCHOR}


def format_table(res: dict[str, Any]) -> str:
    lines = [f"{res['preset']}: Cartesian force estimate against the HIL truth (|F| > "
             f"{res['contact_threshold_n']:g} N), push over {res['phases']} phases of a tick",
             f"{'sensor set':<20}{'phase':>7}{'mean N':>9}{'max N':>9}{'hold mean':>11}"
             f"{'hold max':>10}{'DLS ticks':>11}"]
    for r in res["runs"]:
        lines.append(f"{r['sensor_set']:<20}{r['phase']:>7.2f}{r['mean_n']:>9.3f}"
                     f"{r['max_n']:>9.3f}{r['hold_mean_n']:>11.3f}{r['hold_max_n']:>10.3f}"
                     f"{r['dls_ticks']:>11}" + ("  faulted" if r["faulted"] else ""))
    a = res["anchor"]
    lines.append(f"worst run: mean {res['worst_mean_n']:.3f} N, max {res['worst_max_n']:.3f} N;"
                 f" push held: mean {res['worst_hold_mean_n']:.3f} N, max "
                 f"{res['worst_hold_max_n']:.3f} N   (seed 003 anchor: {a['mean_n']} N avg / "
                 f"{a['max_n']} N max, closed-loop force tracking)")
    return "\n".join(lines)
