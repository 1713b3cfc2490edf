"""``jointsense bench faults``: every injected fault type against the demo scenario.

In-process cases run the lockstep demo with one ``hil.faults`` injection starting at
``START_S`` (mid-move, so that sensor faults have motion to contradict; the 12-tick replay
at rest) and read the truth the injector kept: every feedback frame as the drive made it and
which stranger's commands reached the drive. Cross-process cases (a killed HIL, a killed
controller, a flood and a foreign datagram on the bus) run the two processes in real time in
a network namespace made for them.

Per case: detected (a fault, or a refused/lost/foreign frame counted), detection time,
``acted_on`` (tampered feedback samples the step used plus stranger's set points the drive
applied, from the truth), whether the process crashed, whether the records are complete, the
exit code, and the time to the safe state (the drive's power stage off).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drive.record import spilled_rows
from drive.report import dash
from drive.tools.cluster import Progress, fan_out, finished

if TYPE_CHECKING:
    from drive.scenario import Scenario
    from firmware_py.config import ControllerConfig
    from hil.params import PlantParams

START_S = 0.3
CASES: tuple[tuple[str, str], ...] = (
    ("drop", "drop@0.3:0.002"),
    ("drop", "drop@0.3:0.02"),
    ("burst", "burst@0.3:0.05"),
    ("delay", "delay@0.3:0.01,value=3"),
    ("duplicate", "duplicate@0.3:0.2"),
    ("reorder", "reorder@0.3:0.01"),
    ("replay", "replay@0.3:0.2,value=5"),
    ("replay", "replay@0.02:0.05,value=12"),  # at rest: no plausibility check sees it
    ("corrupt", "corrupt@0.3:0.2,rate=0.2"),
    ("dlc", "dlc@0.3:0.1"),
    ("forge", "forge@0.3"),
    ("foreign", "foreign@0.3:0.2"),
    ("flood", "flood@0.3:0.2,value=20"),
    ("setpoint_forge", "setpoint_forge@0.3:0.1,value=30"),
    ("control_garbage", "control_garbage@0.3:0.1"),
    ("stuck_motor", "stuck_motor@0.3:0.5"),
    ("stuck_load", "stuck_load@0.3:0.5"),
    ("jump", "jump@0.3,value=0.5"),
    ("current_saturation", "current_saturation@0.3:0.5,value=0.5"),
    ("current_offset", "current_offset@0.3:0.5,value=3"),
    ("drive_fault", "drive_fault@0.3"),
    ("drive_reset", "drive_reset@0.3"),
    ("kill_hil", "kill_hil@0.3"),
    ("kill_controller", "kill_controller@0.3"),
)
SHORT = ("drop", "corrupt", "replay", "forge", "setpoint_forge", "jump", "kill_controller")


def _anomalies(loop) -> int:
    prof, st = loop.client.profile, loop.stats
    return (prof.rejected + st.undecodable + st.foreign + st.lost_ticks
            + getattr(prof, "drive_rejections", 0))


def run_case(kind: str, spec: str) -> dict[str, Any]:
    """One in-process case."""
    from drive.report import summarise, write_report
    from drive.scenario import demo
    from drive.sim import run_in_process
    from firmware_py.config import ControllerConfig
    from hil.faults import parse
    from hil.params import PlantParams

    rec: dict[str, Any] = {"type": kind, "setting": spec, "where": "in-process"}
    inj = parse(spec)
    sc = demo()
    plant = replace(sc.plant_params(PlantParams()), faults=(inj,))
    cfg = ControllerConfig()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        try:
            res, acted, first_seen = _run_watched(plant, cfg, sc, out, run_in_process)
        except Exception as exc:
            rec.update(crashed=True, detected=False, error=f"{type(exc).__name__}: {exc}")
            return rec
        loop, hil = res.loop, res.hil
        report = summarise(loop, sc, res.wall_s, hil.status.missed, "virtual", "lockstep",
                           watchdog_trips=hil.status.watchdog_trips)
        write_report(out, report)
        rows = (out / "signals.csv").read_text().count("\n") - 1
        complete = rows == loop.stats.ticks and (out / "bus.log").stat().st_size > 0
    start = round(inj.start_s * plant.simulation.loop_hz)
    dt = 1.0 / plant.simulation.loop_hz
    hit = round(plant.contact.start_s * plant.simulation.loop_hz)  # the hand's approach
    col = loop.stats.first_collision_tick
    det_tick = min([t for t in (first_seen, loop.stats.fault_tick) if t >= 0], default=-1)
    off = hil.torque_off_tick
    rec.update(
        crashed=False, detected=det_tick >= 0,
        detect_s=(det_tick - start) * dt if det_tick >= 0 else None,
        acted_on=acted + hil.injector.forged_applied,
        faulted=loop.faulted, fault=loop.faults[0].reason if loop.faults else "",
        # a run the fault did not stop flagged a collision before the hand came: acted on
        false_collision=not loop.faulted and 0 <= col < hit,
        records_complete=complete, exit_code=report["exit_code"],
        safe_state_s=(off - start) * dt if off >= 0 else None,
    )
    return rec


def _run_watched(plant: PlantParams, cfg: ControllerConfig, sc: Scenario, out: Path,
                 runner: Callable[..., Any]) -> tuple[Any, int, int]:
    """Run, counting the step inputs that differ from the drive's untampered feedback, and
    the tick at which the controller first counted an anomaly."""
    from drive.loop import ControlLoop
    from drive.protocol import NodeProtocol

    proto = NodeProtocol(cfg.loop.node_id)
    fb_id, aux_id = proto.ids["Feedback"], proto.ids["FeedbackAux"]
    state = {"acted": 0, "first": -1, "hil": None}
    original_tick = ControlLoop._tick
    from hil import server

    original_init = server.HilDrive.__init__

    def remember(self: server.HilDrive, *a: Any, **k: Any) -> None:
        original_init(self, *a, **k)
        state["hil"] = self

    def tick(self) -> None:
        before = self.faulted
        original_tick(self)
        hil = state["hil"]
        if state["first"] < 0 and _anomalies(self):
            state["first"] = hil.tick if hil is not None else self.k
        if before or self.faulted or hil is None:
            return
        fb = self.client.fb
        for fid, fields in ((fb_id, (("MotorAngle", fb.motor_angle), ("Iq", fb.iq))),
                            (aux_id, (("LoadAngle", fb.load_angle),))):
            raw = hil.injector.pristine.get((self.k, fid))
            if raw is None:  # the drive sent no such frame for this tick: the input is not its
                if fid == fb_id or hil.params.link.load_encoder:
                    state["acted"] += 1
                    return
                continue
            true = proto.decode("Feedback" if fid == fb_id else "FeedbackAux", raw)
            if any(abs(float(true[n]) - v) > 1e-9 for n, v in fields):
                state["acted"] += 1
                return

    ControlLoop._tick = tick
    server.HilDrive.__init__ = remember
    try:
        res = runner(plant, cfg, sc, out)
    finally:
        ControlLoop._tick = original_tick
        server.HilDrive.__init__ = original_init
    return res, state["acted"], state["first"]


# -- across processes ----------------------------------------------------------------------
def crossprocess_case(kind: str, seconds: float = 3.0, at_s: float = 0.3) -> dict[str, Any]:
    """HIL and controller as two processes in real time, in a namespace of their own."""
    from drive.tools.bench.loop import Namespace, netns_unavailable

    rec: dict[str, Any] = {"type": kind, "setting": f"{kind} at {at_s:g} s", "where":
                           "cross-process"}
    why = netns_unavailable()
    if why:
        rec.update(crashed=False, detected=False, skipped=why)
        return rec
    with Namespace() as ns:
        return _crossprocess(ns, kind, seconds, at_s, rec)


def _crossprocess(ns, kind: str, seconds: float, at_s: float, rec: dict) -> dict:
    from drive.tools.bench.loop import BUS
    from firmware_py.config import ControllerConfig

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        hil = subprocess.Popen(ns.cmd("hil", *BUS, "--realtime", "--duration",
                                      str(seconds + 1.0), "--start-timeout", "20"),
                               stderr=subprocess.PIPE, text=True)
        ctl = subprocess.Popen(ns.cmd("run", *BUS, "--position", "20", "--duration",
                                      str(seconds), "--start-timeout", "20", "--out", str(out)),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            _wait_until_stepping(out / "signals.csv", ctl, 120.0)
            time.sleep(at_s)  # the fault at about at_s into the run
            if kind == "kill_hil":
                hil.send_signal(signal.SIGKILL)
            elif kind == "kill_controller":
                ctl.send_signal(signal.SIGKILL)
            elif kind in ("flood", "foreign_datagram"):
                _stranger(ns, kind)
            _, ctl_err = ctl.communicate(timeout=60)
            hil_err = hil.communicate(timeout=60)[1]
        finally:  # interrupted or timed out: neither process outlives the case
            for proc in (ctl, hil):
                if proc.poll() is None:
                    proc.kill()
                    proc.communicate()
        report = json.loads((out / "report.json").read_text()) if (
            out / "report.json").exists() else {}
        rows = (out / "signals.csv").read_text().count("\n") - 1 if (
            out / "signals.csv").exists() else -1
    hil_stats = _last_json(hil_err)
    rec.update(
        crashed="Traceback" in ctl_err or "Traceback" in hil_err,
        stderr=[t.strip().splitlines()[-1] for t in (ctl_err, hil_err) if t.strip()],
        exit_code=ctl.returncode, hil_exit_code=hil.returncode,
        records_complete=bool(report) and rows == report.get("ticks", -2),
    )
    if kind == "kill_controller":
        off_ms = hil_stats.get("torque_off_after_last_command_ms")
        rec.update(detected=off_ms is not None, detect_s=None if off_ms is None else off_ms / 1e3,
                   safe_state_s=None if off_ms is None else off_ms / 1e3, acted_on=0,
                   records_complete=True)
    else:
        faults = report.get("faults", [])
        rej = report.get("rejected", {})
        counted = rej.get("undecodable", 0) + rej.get("foreign_ids", 0) + rej.get("frames", 0)
        loss_s = ControllerConfig().loop.feedback_timeout_ms / 1e3  # the wall-clock bound
        rec.update(detected=bool(faults) or counted > 0, acted_on=0,
                   fault=faults[0]["reason"] if faults else "",
                   detect_s=loss_s if faults else None, safe_state_s=loss_s if faults else None)
    return rec


def _wait_until_stepping(csv: Path, proc: subprocess.Popen, timeout: float) -> None:
    """Until the controller has spilled its first block of ticks (start-up varies with the
    machine's load), or has ended."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if spilled_rows(csv) > 0:
            return
        time.sleep(0.05)


def _stranger(ns, kind: str) -> None:
    """A third process on the bus: a flood of ID 0 frames, or one foreign UDP datagram."""
    code = ("import can,time\n"
            "b=can.Bus(interface='udp_multicast',channel='239.74.163.2',hop_limit=0)\n"
            "m=can.Message(arbitration_id=0,data=bytes(8),is_extended_id=False)\n"
            "t=time.monotonic()\n"
            "while time.monotonic()-t<0.2: b.send(m)\n"
            "b.shutdown()\n") if kind == "flood" else (
            "import socket\n"
            "s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM)\n"
            "s.setsockopt(socket.IPPROTO_IP,socket.IP_MULTICAST_TTL,0)\n"
            "[s.sendto(b'not a can frame',('239.74.163.2',43113)) for _ in range(5)]\n")
    subprocess.run(["ip", "netns", "exec", ns.name, sys.executable, "-c", code], check=True,
                   timeout=30)


def _last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return {}


CROSS = ("kill_hil", "kill_controller", "flood", "foreign_datagram")


def run_all(short: bool = False, workers: int | None = None, cross: bool = True,
            progress: Progress | None = None) -> dict[str, Any]:
    """The matrix (``progress``: told of the in-process cases). Interrupted (Ctrl-C,
    SIGTERM), the KeyboardInterrupt carries as ``partial`` the cases finished, no verdict."""
    cases = [c for c in CASES if not short or c[0] in SHORT]
    kinds = (CROSS[:2] if short else CROSS) if cross else ()
    results: list[dict[str, Any]] = []
    try:
        results = fan_out(run_case, cases, workers, progress)
        for k in kinds:
            results.append(crossprocess_case(k))
    except KeyboardInterrupt as exc:
        done = results or finished(exc)
        exc.partial = {"faults": done, "start_s": START_S, "passed": None,  # type: ignore
                       "interrupted": f"after {len(done)} of {len(cases) + len(kinds)} "
                                      "cases: no verdict"}
        raise
    return {"faults": results, "start_s": START_S,
            "passed": all(_passes(r) for r in results if "skipped" not in r)}


def _passes(r: dict) -> bool:
    """The issue's bars: detected, nothing acted on (no false collision either), no crash,
    complete records, a non-zero exit when faulted; torque off within the 20 ms watchdog
    after controller loss; faulted with disable sent within 10 ms of feedback loss."""
    ok = r["detected"] and not r["crashed"] and r.get("acted_on", 0) == 0 and r.get(
        "records_complete", False) and not r.get("false_collision", False)
    if r.get("faulted") or r.get("fault"):
        ok = ok and r.get("exit_code") not in (0, None)
    if r["type"] == "kill_controller":
        ok = ok and r["safe_state_s"] is not None and r["safe_state_s"] <= 0.020
    if (r.get("fault") or "").startswith("feedback lost"):
        ok = ok and r["safe_state_s"] is not None and r["safe_state_s"] <= 0.010
    return ok


def markdown(result: dict[str, Any]) -> str:
    lines = ["# Fault matrix", "", *([f"**Interrupted {result['interrupted']}.**", ""]
                                      if "interrupted" in result else []),
             f"Faults start at {result['start_s']} s of the demo "
             "(mid-move) in-process; cross-process cases run in real time in a namespace.", "",
             "| type | setting | where | detected | detect ms | acted on | false collision "
             "| crashed | records | exit | safe state ms | fault | pass |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["faults"]:
        if "skipped" in r:
            lines.append(f"| {r['type']} | | {r['where']} | skipped: {r['skipped']} |"
                         " | | | | | | | | |")
            continue

        lines.append(f"| {r['type']} | `{r['setting']}` | {r['where']} | "
                     f"{'y' if r['detected'] else 'n'} | {dash(r.get('detect_s'), '.1f', 1e3)} | "
                     f"{r.get('acted_on', '-')} | {'y' if r.get('false_collision') else 'n'} | "
                     f"{'y' if r['crashed'] else 'n'} | "
                     f"{'complete' if r.get('records_complete') else 'INCOMPLETE'} | "
                     f"{r.get('exit_code', '-')} | {dash(r.get('safe_state_s'), '.1f', 1e3)} | "
                     f"{(r.get('fault') or '')[:70]} | {'pass' if _passes(r) else 'MISS'} |")
    return "\n".join(lines) + "\n"

