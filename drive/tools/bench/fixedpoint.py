"""Fixed-point twin against the float step (``jointsense bench fixedpoint``).

Shadow runs: the float step drives the lockstep HIL and the fixed-point step runs beside it on
the very same feedback and set points, so every difference is arithmetic: max and RMS deviation
of iq_ref and tau_d_hat in % of full scale (iq: ``limits.current``; tau_d_hat: the range of the
Telemetry frame's TorqueEstimate), overflow and saturation counts, and the first collision tick
of each. Closed loop: the accuracy benchmark's scenarios on the nominal plant
(``accuracy.on_plant``: floors by the calibration rule, the worst of CLOSED_PHASES contact
phases) with each step driving it, against the bars of each sensor set. Sweeps observers
(lpf_dob, flex_kf), impedance types 1 (with inertia shaping) and 2, both sensor sets, and the
plant's noise seeds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

from drive.bus import virtual_pair
from drive.errors import BusError
from drive.loop import ControlLoop
from drive.protocol import NodeProtocol
from drive.scenario import Scenario, demo
from drive.tools.bench import accuracy
from drive.tools.cluster import fan_out, finished
from firmware_py.config import ControllerConfig
from firmware_py.fixed import FixedController
from firmware_py.step import Command, Controller, Feedback, Setpoint
from firmware_py.tomlconf import replace
from hil.params import PlantParams
from hil.server import HilDrive

OBSERVERS = ("lpf_dob", "flex_kf")
SIGNALS = ("iq_ref", "tau_d_hat")
GOAL_PCT = 0.5
CLOSED_PHASES = 4


def full_scale(cfg: ControllerConfig) -> dict[str, float]:
    """Full scale of each compared signal."""
    _, tau = NodeProtocol(cfg.loop.node_id).signal_range("Telemetry", "TorqueEstimate")
    return {"iq_ref": cfg.limits.current, "tau_d_hat": tau}


@dataclass
class ShadowResult:
    ticks: int = 0
    max_pct: dict[str, float] = field(default_factory=dict)
    rms_pct: dict[str, float] = field(default_factory=dict)
    overflows: int = 0
    saturations: int = 0
    detect_float: int | None = None
    detect_fixed: int | None = None
    inputs: list[tuple[Feedback, Setpoint]] = field(default_factory=list)


class ShadowController:
    """The float step, with the fixed-point step fed the same inputs beside it."""

    def __init__(self, cfg: ControllerConfig, keep_inputs: bool = False) -> None:
        self.float = Controller(cfg)
        self.fixed = FixedController(cfg)
        self.fs = full_scale(cfg)
        self.keep_inputs = keep_inputs
        self._qx = self.fixed.initial_state()
        self._qc = Command()
        self._sq = dict.fromkeys(SIGNALS, 0.0)
        self.r = ShadowResult(max_pct=dict.fromkeys(SIGNALS, 0.0))

    def initial_state(self) -> Any:
        return self.float.initial_state()

    def step(self, x: Any, fb: Feedback, sp: Setpoint, cmd: Command) -> None:
        self.float.step(x, fb, sp, cmd)
        self.fixed.step(self._qx, fb, sp, self._qc)
        r = self.r
        for name in SIGNALS:
            d = 100.0 * abs(getattr(cmd, name) - getattr(self._qc, name)) / self.fs[name]
            r.max_pct[name] = max(r.max_pct[name], d)
            self._sq[name] += d * d
        if cmd.collision and r.detect_float is None:
            r.detect_float = r.ticks
        if self._qc.collision and r.detect_fixed is None:
            r.detect_fixed = r.ticks
        r.ticks += 1
        if self.keep_inputs:
            r.inputs.append((Feedback(*(getattr(fb, f) for f in Feedback.__slots__)),
                             Setpoint(*(getattr(sp, f) for f in Setpoint.__slots__))))

    def result(self) -> ShadowResult:
        r = self.r
        r.rms_pct = {k: math.sqrt(v / max(r.ticks, 1)) for k, v in self._sq.items()}
        r.overflows, r.saturations = self.fixed.alu.overflows, self.fixed.alu.saturations
        return r


def shadow_run(plant: PlantParams, cfg: ControllerConfig, scenario: Scenario,
               ticks: int | None = None, keep_inputs: bool = False) -> ShadowResult:
    """One lockstep run of ``scenario`` (or its first ``ticks``) with the shadow step."""
    n = ticks if ticks is not None else round(scenario.duration_s * plant.simulation.loop_hz)
    ctl_bus, hil_bus = virtual_pair()
    try:
        hil = HilDrive(hil_bus, scenario.plant_params(plant), cfg.loop.node_id)
        loop = ControlLoop(ctl_bus, cfg, scenario)
        shadow = ShadowController(cfg, keep_inputs)
        loop.controller, loop.x = shadow, shadow.initial_state()
        loop.hello()
        hil.poll(0.0)
        for _ in range(n):
            hil.publish()
            if not loop.service(0.0):
                raise BusError(f"tick {hil.tick}: {loop.client.waiting_for()}")
            hil.poll(0.0)
            hil.advance()
    finally:
        ctl_bus.shutdown()
        hil_bus.shutdown()
    return shadow.result()


def shadow_demo(cfg: ControllerConfig, ticks: int | None = None,
                keep_inputs: bool = False) -> ShadowResult:
    """The demo scenario on the default plant, in shadow."""
    return shadow_run(PlantParams(), cfg, demo(), ticks, keep_inputs)


def variants(seeds: int) -> list[dict[str, Any]]:
    """Every (observer, impedance type, sensor set, seed) the bench sweeps."""
    out = []
    for kind in OBSERVERS:
        for imp in (1, 2):
            for load in (True, False):
                for seed in range(1, seeds + 1):
                    out.append({"observer": kind, "impedance_type": imp, "load_encoder": load,
                                "seed": seed})
    return out


def _setup(v: dict[str, Any], base: ControllerConfig, plant: PlantParams
           ) -> tuple[ControllerConfig, PlantParams]:
    cfg = replace(base, {"observer": {"kind": v["observer"]},
                         "impedance": {"type": v["impedance_type"],
                                       "r_d": 1.5 if v["impedance_type"] == 1 else 1.0},
                         "loop": {"use_load_encoder": v["load_encoder"]}})
    p = replace(plant, {"link": {"load_encoder": v["load_encoder"]},
                        "simulation": {"seed": v["seed"]}})
    return cfg, p


def shadow_sweep(seeds: int = 1, short: bool = False) -> list[dict[str, Any]]:
    """Shadow runs of the demo and the accuracy scenarios for every variant, in this process;
    interrupted, as ``fan_out``."""
    scen = {"demo": demo(), **accuracy.scenarios(short)}
    return fan_out(_shadow_row, [(v, name, sc) for v in variants(seeds)
                                 for name, sc in scen.items()], 1)


def _shadow_row(v: dict[str, Any], name: str, sc: Scenario) -> dict[str, Any]:
    """One shadow run of scenario ``name`` for variant ``v``."""
    ss = "load_encoder" if v["load_encoder"] else "motor_only"
    base = accuracy.bench_config(v["observer"], ss) if name != "demo" else ControllerConfig()
    plant = accuracy.bench_plant(ss) if name != "demo" else PlantParams()
    cfg, p = _setup(v, base, plant)
    r = shadow_run(p, cfg, sc)
    return {**v, "scenario": name, "ticks": r.ticks, "max_pct": r.max_pct,
            "rms_pct": r.rms_pct, "overflows": r.overflows, "saturations": r.saturations,
            "detect_tick_float": r.detect_float, "detect_tick_fixed": r.detect_fixed,
            "same_tick": r.detect_float == r.detect_fixed}


def closed_loop(short: bool = False) -> dict[str, dict[str, dict[str, Any]]]:
    """[sensor set][observer][arithmetic]: the accuracy scenarios' worst metrics with that
    step driving the nominal plant, and which bars of the sensor set they meet."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for arith in ("float", "fixed"):
        base = replace(ControllerConfig(), {"loop": {"arithmetic": arith}})
        for ss, res in accuracy.on_plant(None, base, CLOSED_PHASES, OBSERVERS,
                                         short=short).items():
            for kind, worst in res["worst"].items():
                out.setdefault(ss, {}).setdefault(kind, {})[arith] = {
                    "metrics": worst, "meets_bar": res["meets_bar"][kind]}
    return out


def step_cost(n: int = 2000) -> dict[str, float]:
    """Time per tick of the fixed step on the demo's inputs (Python; a model, not an MCU)."""
    cfg = ControllerConfig()
    inputs = shadow_demo(cfg, ticks=n, keep_inputs=True).inputs
    ctl, cmd = FixedController(cfg), Command()
    x = ctl.initial_state()
    t0 = time.perf_counter()
    for fb, sp in inputs:
        ctl.step(x, fb, sp, cmd)
    return {"us_per_tick": (time.perf_counter() - t0) / n * 1e6}


def _shadow_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The worst deviation, overflows, saturations and detection ticks over ``rows``."""
    out: dict[str, Any] = {f"{k}_{s}": max((r[k][s] for r in rows), default=math.nan)
                           for k in ("max_pct", "rms_pct") for s in SIGNALS}
    return {**out, "overflows": sum(r["overflows"] for r in rows),
            "saturations": sum(r["saturations"] for r in rows),
            "same_tick_everywhere": all(r["same_tick"] for r in rows),
            "runs": len(rows), "goal_pct": GOAL_PCT}


def run_all(seeds: int = 1, short: bool = False) -> dict[str, Any]:
    """The bench's JSON object. Interrupted (Ctrl-C, SIGTERM), the KeyboardInterrupt carries
    as ``partial`` the shadow runs finished so far, with no closed-loop verdict."""
    rows: list[dict[str, Any]] = []
    setup = {"seeds": seeds, "short": short,
             "shadow": "float step drives the plant; fixed step on the same inputs",
             "closed_loop": "fixed step drives the plant (accuracy scenarios)"}
    try:
        rows = shadow_sweep(seeds, short)
        closed = closed_loop(short)
        fixed_step = step_cost()
    except KeyboardInterrupt as exc:
        rows = rows or finished(exc)
        n = len(variants(seeds)) * (1 + len(accuracy.scenarios(short)))
        exc.partial = {"summary": _shadow_summary(rows), "shadow": rows,  # type: ignore
                       "full_scale": full_scale(ControllerConfig()), "setup": setup,
                       "interrupted": f"after {len(rows)} of {n} shadow runs: no closed-loop "
                                      "verdict"}
        raise
    summary = _shadow_summary(rows)
    # the fixed step meets every bar the float step meets
    summary["bars_met_fixed"] = all(v["fixed"]["meets_bar"][k] or not ok
                                    for per in closed.values() for v in per.values()
                                    for k, ok in v["float"]["meets_bar"].items())
    return {"summary": summary, "shadow": rows, "closed_loop": closed,
            "fixed_step": fixed_step, "full_scale": full_scale(ControllerConfig()),
            "setup": setup}


def format_table(out: dict[str, Any]) -> str:
    s = out["summary"]
    fs = out["full_scale"]
    lines = [f"fixed-point step vs float step: {s['runs']} shadow runs (worst over all), "
             f"full scale iq {fs['iq_ref']:g} A, tau_d_hat {fs['tau_d_hat']:g} N m",
             f"  iq_ref     max {s['max_pct_iq_ref']:.4f} %  rms {s['rms_pct_iq_ref']:.4f} %",
             f"  tau_d_hat  max {s['max_pct_tau_d_hat']:.4f} %  rms "
             f"{s['rms_pct_tau_d_hat']:.4f} %   (goal <= {s['goal_pct']} %)",
             f"  overflows {s['overflows']}, saturations {s['saturations']}, detection on the "
             f"same tick in every run: {'yes' if s['same_tick_everywhere'] else 'NO'}"]
    if "interrupted" in out:
        return "\n".join([f"INTERRUPTED {out['interrupted']}", *lines])
    lines.append(f"closed loop (accuracy scenarios, each step driving the nominal plant, worst "
                 f"of {CLOSED_PHASES} phases): the fixed step meets every bar the float step "
                 f"meets: {'yes' if s['bars_met_fixed'] else 'NO'}")
    for ss, per in out["closed_loop"].items():
        for kind, res in per.items():
            for arith in ("float", "fixed"):
                r = res[arith]
                missed = [k for k, ok in r["meets_bar"].items() if not ok]
                lines.append(f"  {ss:<13}{kind:<8}{arith:<6} " + "  ".join(
                    f"{k.replace('_pct', '').replace('_s', '')}={r['metrics'][k]:.4g}"
                    for k in r["meets_bar"]) + ("  misses " + ", ".join(missed) if missed
                                                else "  meets every bar"))
    lines.append(f"fixed step in Python: {out['fixed_step']['us_per_tick']:.1f} us per tick")
    return "\n".join(lines)
