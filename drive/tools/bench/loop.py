"""Speed and timing of the loop (``jointsense bench loop``).

Per tick: the step per observer and the plant in its sticking and slipping branches (median,
p99, max of single calls); the loop overhead from a complete feedback to the set point sent
(in-process lockstep); the lockstep real-time factor of the demo and of one campaign case in
one process, and of the demo across processes; real time across processes at 1 and 2 kHz for
S seconds (set points on time, the HIL's tick lateness, missed ticks, the drive watchdog); the
bus load of the profile. Cross-process parts need root and ``ip netns`` (a loopback-only
namespace, as tests/test_crossprocess.py makes); without them they are skipped with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from drive.bus import MULTICAST_CHANNEL
from drive.errors import BusError
from drive.loop import ControlLoop
from drive.report import dash
from drive.scenario import demo
from drive.schedule import quantile, realtime_flags, split_cpus
from drive.sim import run_in_process, unless_stopped
from drive.tools.bench.step import OBSERVERS, profile_bus_load, recorded_feedback
from firmware_py.config import ControllerConfig
from firmware_py.step import Command, Controller
from firmware_py.tomlconf import as_dict, dumps, replace
from hil.params import PlantParams
from hil.plant import Plant, PlantInput


def _dist_us(samples_ns: list[int]) -> dict[str, float]:
    s = sorted(samples_ns)
    return {"median": quantile(s, 0.5) / 1e3, "p99": quantile(s, 0.99) / 1e3,
            "max": s[-1] / 1e3, "n": len(s)}


def step_timing() -> dict[str, dict[str, float]]:
    """Each observer's step, timed call by call on the demo's recorded feedback."""
    fbs, sps = recorded_feedback()
    out = {}
    for kind in OBSERVERS:
        ctl = Controller(replace(ControllerConfig(), {"observer": {"kind": kind}}))
        x, cmd, ns = ctl.initial_state(), Command(), []
        clock = time.perf_counter_ns
        for fb, sp in zip(fbs, sps, strict=True):
            t0 = clock()
            ctl.step(x, fb, sp, cmd)
            ns.append(clock() - t0)
        out[kind] = _dist_us(ns)
    return out


def plant_timing(ticks: int = 2000) -> dict[str, dict[str, float]]:
    """The plant tick held below breakaway (sticking) and driven through it (slipping)."""
    plant = Plant(PlantParams())
    out = {}
    for branch, amp in (("sticking", 0.3), ("slipping", 3.0)):
        x, u, ns, moving = plant.initial_state(), PlantInput(torque_on=True), [], 0
        clock = time.perf_counter_ns
        for k in range(ticks):
            u.iq_ref = amp * (1.0 if (k // 100) % 2 == 0 else -1.0)  # +-amp every 0.1 s
            t0 = clock()
            plant.advance(x, u)
            ns.append(clock() - t0)
            moving += x.w_m != 0.0
        out[branch] = {**_dist_us(ns), "moving_pct": 100.0 * moving / ticks}
    return out


class _TimedLoop(ControlLoop):
    """The loop with each tick timed: feedback complete -> step -> set point sent."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.tick_ns: list[int] = []

    def _tick(self) -> None:
        t0 = time.perf_counter_ns()
        super()._tick()
        self.tick_ns.append(time.perf_counter_ns() - t0)


def overhead(out_dir: Path) -> dict[str, float]:
    """Loop overhead per tick in the in-process lockstep demo, recording included."""
    import drive.sim as sim

    original = sim.ControlLoop
    sim.ControlLoop = _TimedLoop  # type: ignore[misc]
    try:
        sc = demo()
        r = unless_stopped(run_in_process(sc.plant_params(PlantParams()), ControllerConfig(),
                                          sc, out_dir))
    finally:
        sim.ControlLoop = original  # type: ignore[misc]
    return _dist_us(r.loop.tick_ns)  # type: ignore[attr-defined]


def rtf_in_process(repeats: int) -> dict[str, float]:
    """Median real-time factor of the lockstep demo and of one campaign case, in-process."""
    from drive.tools import campaign

    sc = demo()
    plant = sc.plant_params(PlantParams())
    demo_rtf = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            demo_rtf.append(unless_stopped(run_in_process(plant, ControllerConfig(), sc,
                                                          Path(d))).realtime_factor)
    base = ControllerConfig()
    case = campaign.build_cases(base, regions=["hand_fingers"], contacts=["free"],
                                observers=["flex_kf"])[0]
    case_rtf = []
    for _ in range(repeats):
        row = campaign.run_case(case, base, png=False)
        case_rtf.append(row["sim_s"] / row["wall_s"])
    return {"demo": statistics.median(demo_rtf), "campaign_case": statistics.median(case_rtf),
            "campaign_case_id": case.id}  # type: ignore[dict-item]


def netns_unavailable() -> str | None:
    """Why a namespace cannot be made here, or None."""
    if os.geteuid() != 0:
        return "needs root for a network namespace"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip netns)"
    return None


class Namespace:
    """A loopback-only network namespace with a multicast route, deleted on exit."""

    def __enter__(self) -> Namespace:
        self.name = f"jointsense-bench-{uuid.uuid4().hex[:8]}"
        subprocess.run(["ip", "netns", "add", self.name], check=True, capture_output=True)
        try:
            subprocess.run(["ip", "netns", "exec", self.name, "sh", "-c",
                            "ip link set lo up && ip route add 224.0.0.0/4 dev lo"],
                           check=True, capture_output=True)
        except subprocess.CalledProcessError:
            self.__exit__()  # no half-made namespace is left behind
            raise
        return self

    def cmd(self, *args: str) -> list[str]:
        return ["ip", "netns", "exec", self.name, sys.executable, "-m", "drive.cli", *args]

    def __exit__(self, *exc: Any) -> None:
        subprocess.run(["ip", "netns", "del", self.name], check=False)


BUS = ("-i", "udp_multicast", "-c", MULTICAST_CHANNEL)


def rtf_cross_process(ns: Namespace, repeats: int, tmp: Path) -> float:
    """Median real-time factor of the lockstep demo with the HIL in another process."""
    rtf = []
    for k in range(repeats):
        out = tmp / f"xp{k}"
        done = subprocess.run(ns.cmd("demo", *BUS, "--out", str(out)), capture_output=True,
                              text=True, timeout=600)
        if done.returncode != 0:
            raise BusError(f"the cross-process demo failed: {_why(done)}")
        rtf.append(json.loads((out / "report.json").read_text())["realtime_factor"])
    return statistics.median(rtf)


def realtime(ns: Namespace, rate_hz: int, seconds: float, tmp: Path,
             rt_priority: int | None = None) -> dict[str, Any]:
    """``jointsense hil --realtime`` and ``jointsense run`` at ``rate_hz`` for ``seconds``;
    with ``rt_priority``, both with SCHED_FIFO, the HIL on the last CPU, the controller on
    the first."""
    plant = replace(PlantParams(), {"simulation": {"loop_hz": float(rate_hz),
                                                   "rate_hz": 10.0 * rate_hz}})
    pf, cf = tmp / f"plant{rate_hz}.toml", tmp / f"ctl{rate_hz}.toml"
    pf.write_text(dumps(as_dict(plant)))
    cf.write_text(f"[loop]\nrate_hz = {float(rate_hz)}\n")
    rt_hil: list[str] = []
    rt_ctl: list[str] = []
    if rt_priority is not None:
        ctl_cpus, hil_cpus = split_cpus() or (None, None)
        rt_hil = realtime_flags(rt_priority, hil_cpus)
        rt_ctl = realtime_flags(rt_priority, ctl_cpus)
    hil = subprocess.Popen(ns.cmd("hil", *BUS, "--plant", str(pf), "--duration", str(seconds),
                                  "--realtime", *rt_hil), stderr=subprocess.PIPE, text=True)
    try:
        run = subprocess.run(ns.cmd("run", *BUS, "--config", str(cf), "--duration",
                                    str(seconds), "--out", str(tmp / f"rt{rate_hz}"), *rt_ctl),
                             capture_output=True, text=True, timeout=seconds + 120)
        _, err = hil.communicate(timeout=seconds + 60)
    finally:
        if hil.poll() is None:
            hil.kill()
            hil.wait()
    if hil.returncode != 0:
        why = err.strip().splitlines()[-1:]
        return {"error": why[0] if why else "the HIL failed"}
    stats = json.loads(err.strip().splitlines()[-1])
    t = stats["timing"]
    ticks = stats["ticks"]
    # the controller waits for a full count of ticks: with ticks lost it is still waiting when
    # the HIL stops, and reports that; the HIL's figures stand
    ctl = "ok" if run.returncode == 0 else _why(run)
    return {"seconds": seconds, "ticks": ticks,
            "on_time_pct": 100.0 * stats["commanded"] / ticks,  # after a fault: none
            "late_p50_us": t["late_p50_us"], "late_p99_us": t["late_p99_us"],
            "late_max_us": t["late_max_us"], "missed": ticks - stats["commanded"],
            "refused_or_missed": stats["missed"], "hil_ticks_on_time_pct": t["on_time_pct"],
            "watchdog_trips": stats["watchdog_trips"], "controller": ctl}


def _why(run: subprocess.CompletedProcess) -> str:
    """A failed run's reason: its last error line, else its printed result line."""
    lines = run.stderr.strip().splitlines()
    if lines:
        return lines[-1]
    result = [ln for ln in run.stdout.splitlines() if ln.startswith("result")]
    return result[0].split(None, 1)[1] if result else f"exit {run.returncode}"


def run_all(seconds: float = 60.0, rate_hz: int | None = None, repeats: int = 3,
            rt_priority: int | None = None) -> dict[str, Any]:
    """Every figure of the bench. Interrupted (Ctrl-C, SIGTERM), the KeyboardInterrupt carries
    as ``partial`` the sections finished so far."""
    out: dict[str, Any] = {}
    try:
        out["step_us"] = step_timing()
        out["plant_us"] = plant_timing()
        with tempfile.TemporaryDirectory(prefix="jointsense-bench-loop-") as d:
            tmp = Path(d)
            out["overhead_us"] = overhead(tmp)
            inp = rtf_in_process(repeats)
            out["lockstep_rtf"] = {"in_process": inp["demo"],
                                   "campaign_case_in_process": inp["campaign_case"],
                                   "campaign_case": inp["campaign_case_id"],
                                   "cross_process": None, "repeats": repeats}
            rates = (1000, 2000) if rate_hz is None else (rate_hz,)
            out["realtime"] = {str(r): None for r in rates}
            why = netns_unavailable()
            out["skipped"] = why
            if why is None:
                with Namespace() as ns:
                    out["lockstep_rtf"]["cross_process"] = rtf_cross_process(ns, repeats, tmp)
                    for r in rates:
                        out["realtime"][str(r)] = realtime(ns, r, seconds, tmp, rt_priority)
        loads = {r: profile_bus_load(r) for r in (1000, 2000)}
        out["bus_load"] = {name: {str(r): loads[r][name]["total_pct"] for r in loads}
                           for name in loads[1000]}
    except KeyboardInterrupt as exc:
        done = [k for k in ("step_us", "plant_us", "overhead_us", "lockstep_rtf") if k in out]
        done += [f"real time {k} Hz" for k, v in out.get("realtime", {}).items() if v]
        out["interrupted"] = f"after {', '.join(done) or 'no section'}"
        exc.partial = out  # type: ignore[attr-defined]
        raise
    return out


def format_table(out: dict[str, Any]) -> str:
    """The bench's table; an interrupted bench's sections so far."""
    lines = [f"INTERRUPTED {out['interrupted']}"] if "interrupted" in out else []
    lines.append(f"{'per tick (us)':<34}{'median':>9}{'p99':>9}{'max':>9}")
    for kind, d in out.get("step_us", {}).items():
        lines.append(f"  step, observer {kind:<18}{d['median']:>9.1f}{d['p99']:>9.1f}"
                     f"{d['max']:>9.1f}")
    for branch, d in out.get("plant_us", {}).items():
        lines.append(f"  plant, {branch:<10} ({d['moving_pct']:3.0f} % moving) "
                     f"{d['median']:>6.1f}{d['p99']:>9.1f}{d['max']:>9.1f}")
    if "overhead_us" in out:
        o = out["overhead_us"]
        lines.append(f"  loop overhead (feedback->set point){o['median']:>7.1f}"
                     f"{o['p99']:>9.1f}{o['max']:>9.1f}")
    if "lockstep_rtf" in out:
        r = out["lockstep_rtf"]
        lines.append(f"lockstep real-time factor (median of {r['repeats']}): demo in-process "
                     f"{dash(r['in_process'], '.1f')}, across processes "
                     f"{dash(r['cross_process'], '.1f')}; "
                     f"campaign case {r['campaign_case']} in-process "
                     f"{dash(r['campaign_case_in_process'], '.1f')}")
    for rate, d in out.get("realtime", {}).items():
        if d is None:
            lines.append(f"real time {rate} Hz: "
                         + (f"skipped ({out['skipped']})" if out.get("skipped") else "not run"))
        elif "error" in d:
            lines.append(f"real time {rate} Hz: failed: {d['error']}")
        else:
            lines.append(f"real time {rate} Hz, {d['seconds']:g} s: set points on time "
                         f"{d['on_time_pct']:.3f} %, missed {d['missed']}, HIL tick lateness "
                         f"p50 {d['late_p50_us']:.0f} p99 {d['late_p99_us']:.0f} max "
                         f"{d['late_max_us']:.0f} us, watchdog trips {d['watchdog_trips']}")
    for prof, d in out.get("bus_load", {}).items():
        lines.append(f"bus load {prof} at 1 Mbit/s: " + ", ".join(
            f"{v:.1f} % at {k} Hz" for k, v in d.items()))
    return "\n".join(lines)
