"""The run report (``report.json`` and the printed summary) and ``plot.png``."""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import sys
from collections.abc import Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from drive.interrupt import plain_signals
from drive.loop import ControlLoop
from firmware_py.observers import resolved_kind

PLOT_WAIT_S = 60.0  # s the run waits, at most, for its plots from the worker
EXIT_CODES = {"clean": 0, "faulted": 3, "watchdog": 4, "SIGINT": 130, "SIGTERM": 143}


def outcome(loop: ControlLoop, watchdog_trips: int) -> tuple[str, str]:
    """(result, one-line reason): a fault, a stop from outside, a tripped drive watchdog."""
    if loop.stopped:
        return loop.stopped, f"stopped by {loop.stopped}; torque off, records complete"
    if loop.faulted:
        f = loop.faults[0]
        return "faulted", f"FAULTED at {f.t:.3f} s: {f.reason}; disable sent"
    if watchdog_trips:
        return "watchdog", f"the drive's command watchdog tripped {watchdog_trips} time(s)"
    return "clean", "clean run"


def summarise(loop: ControlLoop, scenario: Any, wall_s: float, missed: int,
              bus: str, clock: str, *, watchdog_trips: int = 0,
              timing: dict[str, Any] | None = None) -> dict[str, Any]:
    """The figures of one run; truth figures need the HIL's truth frames. ``timing``: the
    late-tick statistics of a host-owned clock (``TickScheduler.stats``), in real time. With
    several axes, each axis's figures are under ``axes`` by name."""
    stats = loop.stats
    sim_s = stats.ticks * loop.dt
    result, why = outcome(loop, watchdog_trips)
    profs = [a.client.profile for a in loop.axes]
    out: dict[str, Any] = {
        "result": result,
        "result_text": why,
        "exit_code": EXIT_CODES[result],
        "faults": [{"tick": f.tick, "t": f.t, "reason": f.reason,
                    **({"axis": f.axis} if f.axis else {})} for f in loop.faults],
        "watchdog_trips": watchdog_trips,
        "rejected": {"frames": sum(p.rejected for p in profs),
                     "by_reason": _sum_dicts(getattr(p, "rejections", {}) for p in profs),
                     "before_sync": sum(p.before_sync for p in profs),
                     "undecodable": stats.undecodable, "foreign_ids": stats.foreign,
                     "drive_refused_commands": sum(getattr(p, "drive_rejections", 0)
                                                   for p in profs)},
        "scenario": scenario.name,
        "bus": bus,
        "clock": clock,
        "recovered": [p.name for p in loop.recovered],
    }
    axes = [_axis_summary(loop, a, cmd, scenario)
            for a, cmd in zip(loop.axes, loop.cmds, strict=True)]
    if loop.system.opspace_kind:
        out["arm"] = _arm_summary(loop)
    if loop.n == 1:
        out.update(axes[0])
    else:
        detect = stats.first_collision_tick
        out["axes"] = {a.name: {**d, "lost_ticks": a.stats.lost_ticks}
                       for a, d in zip(loop.axes, axes, strict=True)}
        out["peak_contact_force_n"] = stats.peak_contact_force
        out["collision_detected_s"] = detect * loop.dt if detect >= 0 else None
    out.update({
        "ticks": stats.ticks,
        "missed_ticks": missed + stats.lost_ticks,
        "stale_feedback": stats.stale,
        "frames_before_hello": stats.before_hello,
        "wall_s": wall_s,
        "sim_s": sim_s,
        "realtime_factor": sim_s / wall_s if wall_s > 0 else None,
        "late_ticks": jsonable(timing) if timing else None,
    })
    return out


def _arm_summary(loop: ControlLoop) -> dict[str, Any]:
    """The end effector at the end of the run: where it is, its reference, the force
    estimate, the smallest singular value of J (controller side)."""
    x, sp = loop.state, loop.sp
    err = math.hypot(x.p[0] - x.p_ref[0], x.p[1] - x.p_ref[1])
    return {"end_effector_m": list(x.p), "reference_m": list(x.p_ref),
            "setpoint_m": [sp.x, sp.y], "error_to_reference_mm": finite(1e3 * err),
            "force_estimate_n": list(x.f_hat), "sigma_min_m": finite(x.sigma_min),
            "dls_active": bool(x.dls_active)}


def dash(v: float | None, spec: str, scale: float = 1.0) -> str:
    """``scale`` x ``v`` formatted by ``spec``, or "-" where there is none (None, inf, nan)."""
    return "-" if v is None or not math.isfinite(v) else format(scale * v, spec)


def finite(v: float) -> float | None:
    """A JSON-safe number: ``v`` as a float, or None where it is inf or nan."""
    return float(v) if math.isfinite(v) else None


def _axis_summary(loop: ControlLoop, a: Any, cmd: Any, scenario: Any) -> dict[str, Any]:
    """One axis's drive, observer, final position against the scenario's target (a joint
    scenario; an arm's has none), contact."""
    st = a.stats
    final = st.true_load_angle
    source = "hil_truth"
    if math.isnan(final):
        final, source = cmd.theta_l, "controller_estimate"
    target = math.radians(getattr(scenario, "target_deg", math.degrees(final)))
    err = final - target
    move = abs(target) or 1.0
    detect = st.first_collision_tick
    prof = a.client.profile
    return {
        "drive": {"profile": prof.name, "node": prof.node_id, "firmware": prof.status.firmware,
                  "state": prof.status.state, "errors": prof.status.errors,
                  "error_text": prof.status.error_text,
                  "errors_before_run": max(a.errors_at_start, 0), "rejected_frames": prof.rejected},
        "observer": resolved_kind(a.cfg),
        "final_position_deg": math.degrees(final),
        "final_position_error_deg": math.degrees(err),
        "final_position_error_pct_of_move": 100.0 * abs(err) / move,
        "position_source": source,
        "peak_contact_force_n": st.peak_contact_force,
        "collision_detected_s": detect * loop.dt if detect >= 0 else None,
    }


def _sum_dicts(dicts: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def jsonable(v: Any) -> Any:
    """``v`` with numpy scalars as Python ones and non-finite floats as None, for JSON."""
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item"):
        return jsonable(v.item())
    return v


def print_report(report: dict[str, Any]) -> None:
    """The short human summary."""
    lines = [
        f"result          {report['result_text']}",
        f"scenario        {report['scenario']} on {report['bus']} ({report['clock']})",
    ]
    if "axes" not in report:
        det = report["collision_detected_s"]
        lines += [
            f"drive           {_drive_line(report['drive'])}, observer {report['observer']}",
            f"final position  {dash(report['final_position_deg'], '.4f')} deg, error "
            f"{dash(report['final_position_error_deg'], '+.4f')} deg "
            f"({dash(report['final_position_error_pct_of_move'], '.3f')} % of the move)",
            f"peak contact    {dash(report['peak_contact_force_n'], '.1f')} N",
            f"collision       "
            f"{f'detected at {det:.3f} s' if det is not None else 'none detected'}",
        ]
    arm = report.get("arm")
    for name, a in report.get("axes", {}).items():
        det = a["collision_detected_s"]
        pct = dash(a["final_position_error_pct_of_move"], ".3f")
        move = "" if arm else (f", error {dash(a['final_position_error_deg'], '+.4f')} deg "
                               f"({pct} % of the move)")
        lines += [
            f"axis {name:<10} {_drive_line(a['drive'])}, observer {a['observer']}",
            f"  position      {dash(a['final_position_deg'], '.4f')} deg{move}",
            f"  contact       peak {dash(a['peak_contact_force_n'], '.1f')} N, collision "
            f"{f'detected at {det:.3f} s' if det is not None else 'none detected'}",
        ]
    if arm:
        p, f = arm["end_effector_m"], arm["force_estimate_n"]
        err, sig = arm["error_to_reference_mm"], arm["sigma_min_m"]
        lines += [f"end effector    ({p[0]:.4f}, {p[1]:.4f}) m, "
                  f"{dash(err, '.2f')} mm from its reference; force "
                  f"estimate ({f[0]:+.2f}, {f[1]:+.2f}) N; smallest singular value of J "
                  f"{dash(sig, '.3f')} m"]
    lines += [
        f"ticks           {report['ticks']} ({report['missed_ticks']} missed)",
        f"wall time       {dash(report['wall_s'], '.2f')} s, real-time factor "
        f"{dash(report['realtime_factor'], '.2f')}",
    ]
    rej = report["rejected"]
    if rej["frames"] or rej["undecodable"] or rej["drive_refused_commands"]:
        lines.append(f"refused frames  {rej['frames']} by the controller, {rej['undecodable']} "
                     f"undecodable, {rej['drive_refused_commands']} reported by the drive")
    if report["recovered"]:
        lines.append(f"recovered       a killed run's records: {', '.join(report['recovered'])}")
    late = report.get("late_ticks")
    if late:
        lines.append(f"tick timing     {dash(late['on_time_pct'], '.2f')} % on time, late p50 "
                     f"{dash(late['late_p50_us'], '.0f')} us, p99 "
                     f"{dash(late['late_p99_us'], '.0f')} us, max "
                     f"{dash(late['late_max_us'], '.0f')} us, {late['missed']} missed (HIL clock)")
    print("\n".join(lines))


def _drive_line(d: dict[str, Any]) -> str:
    fw = f" {d['firmware']}" if d["firmware"] else ""
    errors = f", errors {d['error_text'] or d['errors']}" if d["errors"] else ""
    old = d["errors"] & d.get("errors_before_run", 0)
    if old:  # a drive keeps its errors until cleared: say which this run did not set
        errors += (" (latched before this run)" if old == d["errors"] else
                   " (some latched before this run)")
    return f"{d['profile']}{fw} node {d['node']}, {d['state']}{errors}"


def write_report(out_dir: Path, report: dict[str, Any]) -> None:
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")


def headless_pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no screen needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_signals(csv_path: Path, png_path: Path, ratio: float, prefix: str = "") -> None:
    """Angle, torque and contact force against time (of the axis whose columns start with
    ``prefix``)."""
    import numpy as np

    plt = headless_pyplot()

    with open(csv_path) as f:
        names = f.readline().rstrip("\r\n").split(",")
        # an empty field is a NaN (SignalRecorder); loadtxt takes half genfromtxt's time
        rows = np.loadtxt(f, delimiter=",", ndmin=2, converters=lambda s: float(s or "nan"))
    t = rows[:, names.index("t")]
    d = {c[len(prefix):]: rows[:, k] for k, c in enumerate(names) if c.startswith(prefix)}
    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(9, 7.5))
    ax[0].plot(t, np.degrees(d["cmd_ref_pos"]), "--", label="reference")
    ax[0].plot(t, np.degrees(d["cmd_theta_l"]), label="measured")
    if np.isfinite(d["true_load_angle"]).any():
        ax[0].plot(t, np.degrees(d["true_load_angle"]), ":", label="true (HIL)")
    ax[0].set_ylabel("link angle [deg]")
    ax[1].plot(t, d["cmd_tau_m"] * ratio, label="motor torque x i")
    ax[1].plot(t, d["cmd_tau_d_hat"], label="estimated tau_d")
    if np.isfinite(d["true_tau_d"]).any():
        ax[1].plot(t, d["true_tau_d_peak"], label="true tau_d (peak per tick)")
    ax[1].set_ylabel("torque at link [N m]")
    if np.isfinite(d["true_contact_force"]).any():
        ax[2].plot(t, d["true_contact_force"], label="contact force (HIL)")
    col = d["cmd_collision"] > 0
    if col.any():
        ax[2].fill_between(t, 0, 1, where=col, transform=ax[2].get_xaxis_transform(),
                           alpha=0.2, color="red", label="collision detected")
    ax[2].set_ylabel("force [N]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:  # a real drive has no contact truth to label
            a.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


PlotJob = tuple[Path, Path, float, str]  # plot_signals' arguments


def _plot_worker(conn: Connection) -> None:
    plain_signals()  # Ctrl-C reaches the process group; the run is plotted even so
    os.nice(10)
    headless_pyplot()
    try:
        jobs = conn.recv()
    except EOFError:  # the run ended without a plot
        return
    try:
        for job in jobs:
            plot_signals(*job)
    except Exception:  # the demo draws them itself, and meets the same error there
        conn.send(False)
    else:
        conn.send(True)


class Plotter:
    """Plots drawn by a process forked before the run (``ahead``), which imports matplotlib
    (about 0.5 s) on the other core while the run steps, then waits for them. A stopped run is
    plotted too (the worker ignores SIGINT); when it cannot start or fails, the plots are
    drawn here."""

    def __init__(self, ahead: bool) -> None:
        self._conn: Connection | None = None
        self._proc: Any = None
        if ahead and "fork" in multiprocessing.get_all_start_methods():  # not on Windows
            ctx = multiprocessing.get_context("fork")
            self._conn, child = ctx.Pipe()
            self._proc = ctx.Process(target=_plot_worker, args=(child,), daemon=True)
            self._proc.start()
            child.close()

    def __enter__(self) -> Plotter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def plot(self, jobs: Sequence[PlotJob]) -> list[PlotJob]:
        """Write every plot and stop the worker; returns the jobs drawn, once they are on
        disk. A worker silent for ``PLOT_WAIT_S`` is stopped and its plots are not drawn (the
        caller holds Ctrl-C meanwhile, so the wait is bounded)."""
        drawn = not jobs
        if self._conn is not None and jobs:
            try:
                self._conn.send(list(jobs))
                if not self._conn.poll(PLOT_WAIT_S):
                    self.close()
                    print(f"plots: none drawn, the plot worker gave no answer in {PLOT_WAIT_S:g} s",
                          file=sys.stderr)
                    return []
                drawn = self._conn.recv() is True
            except (OSError, EOFError):  # the worker is gone
                pass
        self.close()
        if not drawn:
            for job in jobs:
                plot_signals(*job)
        return list(jobs)

    def close(self) -> None:
        """Stop the worker (safe to call twice)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            self._proc.join(timeout=5.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
            self._proc = None
