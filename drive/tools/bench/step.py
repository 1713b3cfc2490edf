"""Speed and memory of the hot paths: the controller step per observer, the plant, the codec.

Every figure is a median over repeated runs of recorded inputs (``jointsense bench step``)."""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from drive.profiles import PROFILES, for_profile, make_profile
from drive.protocol import NodeProtocol, bus_load
from drive.scenario import demo
from drive.sim import run_in_process, unless_stopped
from firmware_py.config import ControllerConfig
from firmware_py.step import Command, Controller, Feedback, Setpoint
from firmware_py.tomlconf import replace
from hil.params import PlantParams
from hil.plant import Plant, PlantInput

OBSERVERS = ("none", "lpf_dob", "medob", "hosm", "flex_kf")
BRIDGED_GAP = 5  # drive ticks: 4 lost, the most the default 5 ms feedback timeout runs on


def recorded_feedback() -> tuple[list[Feedback], list[Setpoint]]:
    """The feedback and set points of one lockstep demo (5000 ticks)."""
    sc = demo()
    with tempfile.TemporaryDirectory() as tmp:
        unless_stopped(run_in_process(sc.plant_params(PlantParams()), ControllerConfig(), sc,
                                      Path(tmp)))
        d = np.genfromtxt(Path(tmp) / "signals.csv", delimiter=",", names=True)
    fbs = [Feedback(tick=int(r["tick"]) & 0xFF, motor_angle=float(r["motor_angle"]),
                    motor_speed=float(r["motor_speed"]), iq=float(r["iq"]),
                    load_angle=float(r["load_angle"]), phase_current=float(r["phase_current"]))
           for r in d]
    sps = []
    for r in d:
        sp = Setpoint()
        sc.setpoint(float(r["t"]), sp)
        sps.append(sp)
    return fbs, sps


def _per_tick_us(fn: Any, n: int, repeats: int) -> tuple[float, float]:
    """(median, worst) over ``repeats`` of the mean time of one call, in microseconds."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(runs), max(runs)


def step_cost(kind: str, fbs: list[Feedback], sps: list[Setpoint],
              repeats: int = 5) -> dict[str, float]:
    """Time and net allocation of the controller step with observer ``kind``."""
    ctl = Controller(replace(ControllerConfig(), {"observer": {"kind": kind}}))
    cmd = Command()

    median, worst = _per_tick_us(lambda: _run(ctl, fbs, sps, cmd), len(fbs), repeats)
    gapped = [dataclasses.replace(fb, gap=BRIDGED_GAP) for fb in fbs]
    bridged, _ = _per_tick_us(lambda: _run(ctl, gapped, sps, cmd), len(fbs), repeats)
    x = ctl.initial_state()
    for fb, sp in zip(fbs[:500], sps[:500], strict=True):
        ctl.step(x, fb, sp, cmd)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for fb, sp in zip(fbs[500:], sps[500:], strict=True):
        ctl.step(x, fb, sp, cmd)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
    return {"us_per_tick": median, "us_per_tick_worst_run": worst,
            "us_per_tick_bridging_4_lost": bridged, "net_bytes_after_4500_steps": float(grown)}


def _run(ctl: Controller, fbs: list[Feedback], sps: list[Setpoint], cmd: Command) -> None:
    x = ctl.initial_state()
    for fb, sp in zip(fbs, sps, strict=True):
        ctl.step(x, fb, sp, cmd)


def plant_cost(repeats: int = 5, ticks: int = 2000) -> dict[str, float]:
    """Time of one HIL tick (``simulation.rate_hz / loop_hz`` internal steps)."""
    p = PlantParams()
    plant = Plant(p)
    u = PlantInput(iq_ref=0.3, torque_on=True)

    def once() -> None:
        x = plant.initial_state()
        for _ in range(ticks):
            plant.advance(x, u)

    median, worst = _per_tick_us(once, ticks, repeats)
    return {"us_per_tick": median, "us_per_tick_worst_run": worst,
            "internal_steps_per_tick": float(p.simulation.substeps)}


def codec_cost(repeats: int = 5, n: int = 5000) -> dict[str, float]:
    """Encode a Setpoint (with CRC) and decode a Feedback frame through cantools."""
    proto = NodeProtocol(1)
    fb = proto.message("Feedback")
    data = proto.seal("Feedback", proto.encode("Feedback", {
        "MotorAngle": 1.0, "MotorSpeed": 2.0, "Iq": 0.5, "Fault": 0, "Rejected": 0,
        "Counter": 3, "Checksum": 0}, strict=True), 3)
    enc, _ = _per_tick_us(lambda: [proto.setpoint(0.5, k) for k in range(n)], n, repeats)
    dec, _ = _per_tick_us(lambda: [fb.decode(data, decode_choices=False) for _ in range(n)], n,
                          repeats)
    return {"setpoint_encode_us": enc, "feedback_decode_us": dec}


def loop_rtf(repeats: int = 3) -> dict[str, float]:
    """Real-time factor of the in-process lockstep demo (HIL + bus + controller)."""
    sc = demo()
    plant = sc.plant_params(PlantParams())
    rtf = [unless_stopped(run_in_process(plant, ControllerConfig(), sc)).realtime_factor
           for _ in range(repeats)]
    return {"realtime_factor_median": statistics.median(rtf), "runs": float(repeats)}


def profile_bus_load(rate_hz: float = 1000.0) -> dict[str, dict[str, Any]]:
    """Frames per tick and bus load at 1 Mbit/s of every drive profile, one axis."""
    base = ControllerConfig()
    out = {}
    for name in PROFILES:
        d = dataclasses.replace(base.drive, profile=name, watchdog_confirmed=True)
        cfg = for_profile(dataclasses.replace(base, drive=d))
        out[name] = make_profile(cfg).bus_load(rate_hz)
    return out


def axes_bus_load(axes: tuple[int, ...] = (1, 2), rates: tuple[float, ...] = (1000.0, 2000.0)
                  ) -> dict[str, dict[str, dict[str, Any]]]:
    """Bus load at 1 Mbit/s of N axes of each drive profile on one bus (nodes 1..N), at each
    loop rate: ``{profile: {"<N>x<rate>": {frames_per_tick, total_pct, fits}}}``."""
    base = ControllerConfig()
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name in PROFILES:
        d = dataclasses.replace(base.drive, profile=name, watchdog_confirmed=True)
        out[name] = {}
        for n in axes:
            profs = [make_profile(for_profile(dataclasses.replace(
                base, drive=d, loop=dataclasses.replace(base.loop, node_id=k))))
                for k in range(1, n + 1)]
            for rate in rates:
                load = bus_load(profs, rate)
                out[name][f"{n}x{rate:g}"] = {k: load[k] for k in
                                              ("frames_per_tick", "total_pct", "fits")}
    return out


def run_all(repeats: int = 5) -> dict[str, Any]:
    fbs, sps = recorded_feedback()
    steps = {k: step_cost(k, fbs, sps, repeats) for k in OBSERVERS}
    out = {"step": steps, "plant": plant_cost(repeats), "codec": codec_cost(repeats),
           "loop": loop_rtf(max(3, repeats // 2)), "budget_us_per_tick": 1000.0,
           "bus_load": profile_bus_load(), "bus_load_axes": axes_bus_load()}
    return out
