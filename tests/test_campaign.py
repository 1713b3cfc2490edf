"""The collision-test instrument, the live limits and the campaign (pool, Dask, report, CLI)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import os
import re
import time
from typing import Any

import numpy as np
import pytest

from drive import interrupt
from drive.cli import main as cli_main
from drive.scenario import Scenario
from drive.sim import run_in_process
from drive.tools import campaign
from drive.tools.cluster import process_pool
from firmware_py.config import ControllerConfig
from firmware_py.iso15066 import (
    LinkGeometry,
    body_region,
    damped_peak_factor,
    effective_mass,
    region_limits,
)
from firmware_py.safety import (
    clamp_speed_limit,
    clamping_config,
    live_speed_limit,
    stall_channel,
)
from firmware_py.step import Controller
from firmware_py.tomlconf import replace
from hil.instrument import CollisionTestDevice, ForceRecord, force_record, judge
from hil.params import PlantParams


def _region_cfg(region: str) -> ControllerConfig:
    return replace(ControllerConfig(), {"safety": {"regions": [region]}})


def test_clamp_limit_by_hand() -> None:
    """Hand: F_T 280 N, K 75 N/mm, m_R = J/r^2 = 10.40/0.25 kg: v = 280/sqrt(m_R K) / r."""
    cfg = _region_cfg("hand_fingers")
    m_r = cfg.model.j / 0.5**2
    assert clamp_speed_limit(cfg) == pytest.approx(280.0 / math.sqrt(m_r * 75e3) / 0.5)
    assert clamp_speed_limit(cfg) < live_speed_limit(cfg) / cfg.safety.speed_margin


def test_step_speed_limit_is_closed_form() -> None:
    """The step enforces speed_margin x v / r for every permitted region, v worked here from
    the body model's row: eq. 3.1, min(F_T, p_T A) / sqrt(mu K) with mu of eq. 3.2, over the
    damped contact's peak factor at zeta sqrt(m_H / mu) where that exceeds 1."""
    for name in campaign.permitted_regions():
        cfg = _region_cfg(name)
        reg, r = body_region(name), cfg.safety.contact_radius
        m_r = effective_mass(LinkGeometry.from_config(cfg)).value
        mu = 1.0 / (1.0 / reg.m_h + 1.0 / m_r)
        f_max = min(reg.f_transient, reg.p_transient * cfg.safety.contact_area_cm2)
        v_rel = f_max / math.sqrt(mu * reg.k)
        zeta = cfg.safety.human_zeta * math.sqrt(reg.m_h / mu)
        v = v_rel / max(1.0, damped_peak_factor(zeta))
        ctl = Controller(cfg)
        assert ctl.speed_limit * r == pytest.approx(cfg.safety.speed_margin * v, rel=1e-9)
        assert ctl.v_max <= ctl.speed_limit
        bare = Controller(replace(cfg, {"safety": {"speed_margin": 1.0}}))
        assert bare.speed_limit * r == pytest.approx(v, rel=1e-9)
        assert v <= v_rel


def test_instrument_pass_rule_on_a_real_run() -> None:
    """A clamp into the hand device at 0.5 m/s (the default speed, no clamping limit) fails
    the peak check; the force record is at the 10 kHz internal rate."""
    cfg = campaign.campaign_config(_region_cfg("hand_fingers"))
    dev = CollisionTestDevice(region="hand_fingers", surface_deg=-70.0, kind="device")
    plant = replace(PlantParams(), {"simulation": {"initial_deg": -80.0},
                                    **dev.plant_overrides()})
    sc = Scenario("clamp", 0.9, moves=((0.15, 0.0),))
    res = run_in_process(plant, cfg, sc, trace=True)
    rec = force_record(res.trace, plant)
    assert np.diff(rec.t)[0] == pytest.approx(1e-4)
    assert rec.contact_start_s is not None
    verdict = judge(rec, cfg.safety.contact_area_cm2)
    reg = body_region("hand_fingers")
    assert rec.peak > reg.f_transient and not verdict.peak_ok and not verdict.passed
    assert verdict.energy == pytest.approx(rec.peak**2 / (2 * reg.k))
    # the per-tick truth agrees with the instrument's peak (same physics, coarser timing)
    assert res.loop.stats.peak_contact_force == pytest.approx(min(rec.peak, 3276.75), rel=0.01)


def _free_over_case() -> campaign.Case:
    base = ControllerConfig()
    cases = campaign.build_cases(base, regions=["hand_fingers"], contacts=("free",),
                                 observers=["lpf_dob"])
    return next(c for c in cases if not c.nominal)


@pytest.fixture(scope="module")
def over_row() -> dict:
    return campaign.run_case(_free_over_case(), ControllerConfig(), png=False)


@pytest.fixture(scope="module")
def bare_over_row() -> dict:
    """The same case with no design margin: the live limit is v_rel_max itself."""
    bare = replace(ControllerConfig(), {"safety": {"speed_margin": 1.0}})
    return campaign.run_case(_free_over_case(), bare, png=False)


def _hand_v_rel_max() -> float:
    return region_limits("hand_fingers",
                         LinkGeometry.from_config(_region_cfg("hand_fingers"))).v_rel_max


def test_live_limit_holds_the_impact_speed(over_row, bare_over_row) -> None:
    """Commanded 1.5x above the limit, the hand is never hit faster than v_rel_max + 1 %."""
    for row in (over_row, bare_over_row):
        assert row["commanded_rad_s"] > 1.4 * _hand_v_rel_max() / 0.5
        assert row["impact_speed_m_s"] <= 1.01 * _hand_v_rel_max()


def test_impact_speed_matches_v_rel_max(over_row, bare_over_row) -> None:
    """Commanded 1.5x above the limit, the link reaches the hand at the live limit within 1 %:
    v_rel_max itself with no margin, speed_margin x v_rel_max by default."""
    assert bare_over_row["impact_speed_m_s"] == pytest.approx(_hand_v_rel_max(), rel=0.01)
    margin = ControllerConfig().safety.speed_margin
    assert over_row["impact_speed_m_s"] == pytest.approx(margin * _hand_v_rel_max(), rel=0.01)


def test_small_campaign_on_the_process_pool(tmp_path) -> None:
    base = ControllerConfig()
    cases = campaign.build_cases(base, regions=["hand_fingers"], observers=["lpf_dob"],
                                 monte_carlo=0, phases=1)
    cases = [c for c in cases if c.nominal]
    assert {c.contact for c in cases} == {"free", "device"}
    out = campaign.run_campaign(base, tmp_path, cases, workers=2)
    assert out["summary"]["cases"] == 2
    assert 0.0 < out["summary"]["floors"]["lpf_dob"] < base.collision.threshold  # calibrated
    text = (tmp_path / "report.md").read_text()
    assert "| case | speed |" in text
    for c in cases:
        assert f"[{c.id}](cases/{c.id}.png)" in text
        assert (tmp_path / "cases" / f"{c.id}.png").read_bytes()[:4] == b"\x89PNG"
    free = next(r for r in out["cases"] if r["contact"] == "free")
    assert free["checks"]["detect"] and free["detect_s"] < campaign.DETECT_MAX_S


def test_campaign_on_a_dask_cluster() -> None:
    import distributed
    base = ControllerConfig()
    case = dataclasses.replace(campaign.build_cases(base, regions=["hand_fingers"],
                                                    contacts=("free",),
                                                    observers=["lpf_dob"])[0])
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=None) as lc:
        rows = campaign.run_cases([case], base, scheduler=lc.scheduler_address, png=False)
    local = campaign.run_case(case, base, png=False)
    assert rows[0]["id"] == case.id
    assert rows[0]["pass_rule"]["peak_force"] == pytest.approx(local["pass_rule"]["peak_force"])


def test_monte_carlo_is_seeded_and_phases_spread() -> None:
    base = ControllerConfig()
    a = campaign.build_cases(base, regions=["neck"], observers=["lpf_dob"], monte_carlo=2,
                             phases=4)
    b = campaign.build_cases(base, regions=["neck"], observers=["lpf_dob"], monte_carlo=2,
                             phases=4)
    assert a == b
    nominal_plant = [c for c in a if c.draw == 0]
    drawn = [c for c in a if c.draw > 0]
    assert len(nominal_plant) == 4 * 4 and len(drawn) == 2 * 2  # nominal-speed cases only
    assert all(c.nominal for c in drawn) and drawn[0].plant != drawn[-1].plant
    assert sorted({c.phase for c in nominal_plant}) == [0.0, 0.25, 0.5, 0.75]
    # the contact moves by the phase's fraction of one tick of travel at the approach speed
    c0, c1 = (next(c for c in nominal_plant if c.contact == "device" and c.nominal
                   and c.phase == ph) for ph in (0.0, 0.5))
    cfg = campaign.case_config(base, c0)
    s0 = campaign.scenario_for(c0, cfg)[1].contact.surface_deg
    s1 = campaign.scenario_for(c1, cfg)[1].contact.surface_deg
    v = min(cfg.trajectory.max_speed, live_speed_limit(cfg))
    assert math.radians(s1 - s0) == pytest.approx(0.5 * v * cfg.dt)
    campaign.scenario_for(drawn[-1], campaign.case_config(base, drawn[-1]))  # a valid plant


def test_identical_runs_are_made_once() -> None:
    """back_shoulders clamping: 1.0 rad/s and 1.5x the limit are both capped at the live
    limit, so the two cases are one run reported twice."""
    base = ControllerConfig()
    cases = campaign.build_cases(base, regions=["back_shoulders"], contacts=("device",),
                                 observers=["lpf_dob"], monte_carlo=0, phases=1)
    assert len(cases) == 2 and cases[0].commanded != cases[1].commanded
    rows = campaign.run_cases(cases, base, workers=1, png=False)
    assert [r["id"] for r in rows] == [c.id for c in cases]
    assert rows[1]["shared_run"] and not rows[1]["nominal"]
    assert rows[1]["pass_rule"] == rows[0]["pass_rule"]
    assert campaign.summarise(rows, 1.0, "1")["runs"] == 1


def test_a_pre_contact_trigger_fails_the_case() -> None:
    """A threshold under the observer's noise flags a collision before the link reaches the
    hand: counted as a false trigger and failed, not reported as a 0 ms detection."""
    jumpy = replace(ControllerConfig(), {"collision": {
        "threshold": 0.2, "hysteresis": 0.0, "speed_gain": 0.0, "accel_gain": 0.0,
        "floors": {"lpf_dob": 0.0}}})
    case = next(c for c in campaign.build_cases(jumpy, regions=["hand_fingers"],
                                                contacts=("device",), observers=["lpf_dob"],
                                                monte_carlo=0, phases=1) if c.nominal)
    row = campaign.run_case(case, jumpy, png=False)
    assert row["false_trigger"] and not row["checks"]["no_false_trigger"]
    assert not row["passed"]
    s = campaign.summarise([row], 1.0, "1")
    assert s["false_triggers"] == [case.id] and not s["bars"]["no_false_trigger"]


@pytest.mark.parametrize("argv", [
    ["--monte-carlo", "-1"],
    ["--scheduler", "tcp://127.0.0.1:9", "--region", "neck", "--observer", "lpf_dob"],
    ["--observer", "bogus"],
])
def test_bad_input_is_one_line_and_exit_2(argv, tmp_path, capsys) -> None:
    rc = cli_main(["safety", "campaign", "--out", str(tmp_path), *argv])
    out = capsys.readouterr()
    text = (out.out + out.err).strip()
    assert rc == 2
    assert len(text.splitlines()) == 1 and "error" in text
    if "bogus" in argv:  # named as the flag's value, not as the config key observer.kind
        assert "unknown observer 'bogus' (one of: lpf_dob, medob, hosm, flex_kf)" in text


def test_reflected_mass_binds() -> None:
    """m_R used by both limits is J/r^2 for the default link (eq. 3.3 gives 0.5 kg)."""
    geom = LinkGeometry.from_config(ControllerConfig())
    assert effective_mass(geom).used == "reflected"
    assert live_speed_limit(_region_cfg("neck")) < ControllerConfig().limits.load_speed


def _abdomen_clamp(base: ControllerConfig, region: str = "abdomen") -> dict:
    case = next(c for c in campaign.build_cases(base, regions=[region], contacts=("device",),
                                                observers=["lpf_dob"], monte_carlo=0,
                                                phases=1) if c.nominal)
    return campaign.run_case(case, base, png=False)


def test_stall_detection_keeps_the_abdomen_clamp_margin() -> None:
    """Clamping the softest device with the rigid lpf_dob: its 20 Hz Q needs about 7 ms to
    detect and, at the speed margin of a joint with the stall channel, leaves under 10 %
    margin after detection; the stall channel of a clamping workspace detects within two
    ticks and keeps >= 10 %."""
    base = ControllerConfig()
    off = _abdomen_clamp(replace(base, {"collision": {"stall_fraction": 0.0},
                                        "safety": {"speed_margin_without_stall": 0.85}}))
    on = _abdomen_clamp(base)
    assert off["detect_s"] > 0.005 and off["margins_pct"]["after_detect"] < 10.0
    assert 0.0 < on["detect_s"] <= 0.002 and not on["false_trigger"]
    assert on["margins_pct"]["after_detect"] >= 10.0 and on["passed"]
    # a stall is seen before the estimate rises: the retract still goes away from the body
    chest = _abdomen_clamp(base, "chest")
    assert chest["passed"] and campaign.force_margin(chest) >= 10.0


@pytest.mark.parametrize("change", [{"loop": {"use_load_encoder": False}},
                                    {"collision": {"stall_fraction": 0.0}}])
def test_a_clamp_without_the_stall_channel_is_approached_slower(change: dict) -> None:
    """No load encoder (an ODrive-like joint) or the stall channel off: a clamp is detected
    later, so the live limit of a clamping workspace takes safety.speed_margin_without_stall;
    a free workspace keeps safety.speed_margin."""
    clamp = clamping_config(ControllerConfig())
    assert stall_channel(clamp)
    without = replace(clamp, change)
    assert not stall_channel(without)
    s = clamp.safety
    assert live_speed_limit(without) == pytest.approx(
        live_speed_limit(clamp) * s.speed_margin_without_stall / s.speed_margin)
    free = replace(ControllerConfig(), change)
    assert live_speed_limit(free) == pytest.approx(live_speed_limit(ControllerConfig()))


def test_the_fixed_point_step_detects_a_clamp_by_its_stall_on_the_float_steps_tick() -> None:
    """The integer twin has the stall channel too: the abdomen clamp with lpf_dob is flagged
    within two ticks, on the float step's tick, and keeps >= 10 % after detection."""
    base = ControllerConfig()
    fixed = replace(base, {"loop": {"arithmetic": "fixed"}})
    assert stall_channel(clamping_config(fixed))
    f, i = _abdomen_clamp(base), _abdomen_clamp(fixed)
    assert 0.0 < i["detect_s"] <= 0.002 and i["detect_s"] == pytest.approx(f["detect_s"])
    assert i["passed"] and i["margins_pct"]["after_detect"] >= 10.0


def test_a_motor_encoder_only_joint_keeps_the_abdomen_clamp_margin() -> None:
    """Without the load encoder there is no stall channel and lpf_dob detects the abdomen
    clamp after about 7 ms: at the 0.85 speed margin that leaves under 10 % after detection
    (5.4 % measured), at the default 0.75 for such a joint at least 10 %."""
    base = replace(ControllerConfig(), {"loop": {"use_load_encoder": False}})
    fast = _abdomen_clamp(replace(base, {"safety": {"speed_margin_without_stall": 0.85}}))
    slow = _abdomen_clamp(base)
    assert fast["detect_s"] > 0.005 and fast["margins_pct"]["after_detect"] < 10.0
    assert slow["passed"] and slow["margins_pct"]["after_detect"] >= 10.0


def test_stall_detection_stays_quiet_in_free_motion() -> None:
    """A clamping workspace, a mismatched plant with twice the play, no contact: no flag."""
    cfg = clamping_config(replace(ControllerConfig(), {"observer": {"kind": "lpf_dob"},
                                                       "collision": {"reaction": "none"}}))
    plant = replace(PlantParams(), {"gearbox": {"backlash": 2 * PlantParams().gearbox.backlash},
                                    "simulation": {"initial_deg": -60.0}})
    sc = Scenario("free", 2.0, moves=((0.15, 20.0), (1.0, -40.0)))
    assert Controller(cfg).stall_fraction > 0.0
    res = run_in_process(plant, cfg, sc)
    assert res.loop.stats.first_collision_tick == -1


def test_a_mismatched_plant_does_not_false_trigger_the_rigid_observer() -> None:
    """Mismatched plant 4 of the default draw (j_m x1.09, K_t x0.92): while the link
    accelerates towards the neck, lpf_dob's estimate carries J a times both errors; the
    acceleration term of the threshold covers them, so the first flag is the contact."""
    base = ControllerConfig()
    case = next(c for c in campaign.build_cases(base, regions=["neck"], contacts=("free",),
                                                observers=["lpf_dob"], monte_carlo=4,
                                                phases=1) if c.draw == 4)
    row = campaign.run_case(case, base, png=False)
    assert not row["false_trigger"] and row["passed"]
    low = replace(base, {"collision": {"accel_gain": 1.5}})
    assert campaign.run_case(case, low, png=False)["false_trigger"]


def test_a_retract_that_a_false_trigger_sent_toward_the_body_turns_at_contact() -> None:
    """hosm on mismatched plant 3 flags a collision 118 ms before the lower legs' clamp, and the
    retract it starts heads for the device (434 N against the 260 N limit before the turn was
    added). The contact's estimate, over the threshold from the side the retract heads to for
    5 ticks, starts the retract again, away: the clamp stays within the limits, with margin.
    The false trigger still fails the case. (hosm at 12 N m, its former built-in floor.)"""
    base = replace(ControllerConfig(), {"collision": {"floors": {"hosm": 12.0}}})
    case = next(c for c in campaign.build_cases(base, regions=["lower_legs"],
                                                contacts=("device",), observers=["hosm"])
                if c.id == "lower_legs-device-hosm-nom-mc3")
    row = campaign.run_case(case, base, png=False)
    assert row["false_trigger"]  # the path under test: a retract running when the body is met
    assert row["checks"]["pass_rule"], row["notes"]
    assert row["margins_pct"]["peak"] > 10.0 and row["margins_pct"]["quasi_static"] > 10.0


def test_the_estimate_ringing_after_a_retract_kick_does_not_turn_it() -> None:
    """medob on mismatched plant 4 clamps the neck: the retract's own kick makes the estimate
    ring past the threshold for a few ticks from the side it heads to. Turning on that (before
    the 5-tick persistence) sent the link back into the device three times and the release
    took 0.59 s; the case passes."""
    base = ControllerConfig()
    case = next(c for c in campaign.build_cases(base, regions=["neck"], contacts=("device",),
                                                observers=["medob"])
                if c.id == "neck-device-medob-nom-mc4")
    row = campaign.run_case(case, base, png=False)
    assert row["passed"], row["notes"]
    assert row["margins_pct"]["release"] > 10.0


def test_the_campaign_calibrates_only_the_floors_the_config_does_not_name() -> None:
    """A configured floor (a commissioned model.toml's) is kept; the others come from the
    commissioning rule on the nominal plant's free move, hosm's far above its noise-free
    observers'."""
    base = replace(ControllerConfig(), {"collision": {"floors": {"lpf_dob": 2.5}}})
    cfg = campaign.calibrated(base, ["lpf_dob", "hosm", "lpf_dob"])
    floors = cfg.collision.floors
    assert floors["lpf_dob"] == 2.5 and set(floors) == {"lpf_dob", "hosm"}
    assert 5.0 < floors["hosm"] < 40.0
    assert campaign.calibrated(cfg, ["hosm"]) is cfg  # nothing left to calibrate


@pytest.mark.parametrize(("force", "expected"), [
    ((0, 50, 80, 120, 90, 100), 120.0),  # rising at detection: everything after it counts
    ((373, 207, 60, 17, 40, 113, 90), 113.0),  # the impact's rebound under way: from its end
    ((207, 150, 60, 0, 0, 0), 0.0),  # the force only falls after detection
])
def test_force_after_detection_skips_only_a_fall_under_way(force, expected) -> None:
    t = np.arange(len(force) + 2) * 1e-4
    rec = ForceRecord(t=t, f=np.array((500.0, 400.0, *force)), region="thighs_knees",
                      contact_start_s=0.0)
    assert rec.after(2e-4) == expected
    assert rec.after(1.0) == 0.0  # the record ends before the detection


def _running(pid: int | None) -> bool:
    """Whether the process exists (not via Process.is_alive: the pool's manager thread may
    reap it first, and is_alive then still says "started")."""
    try:
        os.kill(pid or 0, 0)
    except ProcessLookupError:
        return False
    return True


def _minute_of_work(k: int, started: Any) -> int:
    """A task long enough that running the queue out would show, which takes a
    KeyboardInterrupt as a stop request and goes on, as the lockstep runner does."""
    started.put(k)
    end = time.monotonic() + 60.0
    while time.monotonic() < end:
        with contextlib.suppress(KeyboardInterrupt):
            time.sleep(end - time.monotonic())
    return k


def test_an_interrupted_pool_stops_its_workers_and_starts_no_more_tasks() -> None:
    """Ctrl-C in a fan-out (campaign, benchmarks) ends it at once: the queued tasks are
    cancelled and the running ones' workers stopped, not the queue run out first."""
    with multiprocessing.Manager() as mgr:
        started = mgr.Queue()
        before = set(multiprocessing.active_children())
        t0 = time.monotonic()
        # under the CLI's handlers (interrupt.handled), which the forked workers inherit
        with interrupt.handled(), pytest.raises(KeyboardInterrupt), process_pool(2) as pool:
            futs = [pool.submit(_minute_of_work, k, started) for k in range(6)]
            workers = set(multiprocessing.active_children()) - before
            started.get(timeout=30.0), started.get(timeout=30.0)  # both workers in a task
            raise KeyboardInterrupt
        assert time.monotonic() - t0 < 30.0
    assert len(workers) == 2 and not any(_running(p.pid) for p in workers)
    # no task ran to its end (one that did would have a result)
    assert not any(f.done() and not f.cancelled() and f.exception() is None for f in futs)


_HOLDING_POOL = """
import os, threading
from drive.tools.cluster import process_pool
def hold(k):
    os.write(1, f"{os.getpid()}\\n".encode())
    threading.Event().wait()
with process_pool(2) as pool:
    futs = [pool.submit(hold, k) for k in range(2)]
    threading.Event().wait()
"""


@pytest.mark.skipif(not hasattr(os, "pidfd_open"), reason="needs Linux pidfds")
def test_a_killed_parent_leaves_no_pool_worker_behind() -> None:
    """SIGKILL reaches no handler, so the pool cannot stop its workers: they used to wait on
    their task queue for ever. They now die with their parent."""
    import select
    import signal
    import subprocess
    import sys

    parent = subprocess.Popen([sys.executable, "-c", _HOLDING_POOL], stdout=subprocess.PIPE)
    workers: list[int] = []
    try:
        assert parent.stdout is not None
        fd, said = parent.stdout.fileno(), b""
        while said.count(b"\n") < 2:  # each worker writes its pid once it holds a task
            assert select.select([fd], [], [], 30.0)[0], "the workers never started"
            got = os.read(fd, 256)  # unbuffered: both pids can come in one read
            assert got, "the parent ended"
            said += got
        workers = [int(w) for w in said.split()]
        parent.kill()
        parent.wait()
        for pid in workers:
            try:
                fd = os.pidfd_open(pid)
            except ProcessLookupError:
                continue  # already gone
            try:
                assert select.select([fd], [], [], 20.0)[0], f"worker {pid} outlived its parent"
            finally:
                os.close(fd)
    finally:
        parent.kill()
        for pid in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_a_campaign_that_misses_a_bar_exits_1(tmp_path, capsys) -> None:
    """Every case may hold the ISO limit and the campaign still fail: without the stall
    channel and at its speed margin, lpf_dob leaves the abdomen clamp under the 10 % margin.
    That is exit 1 with the bar named; the default configuration passes with exit 0."""
    argv = ["safety", "campaign", "--region", "abdomen", "--observer", "lpf_dob",
            "--monte-carlo", "0", "--phases", "1", "--workers", "1"]
    cfg = tmp_path / "nostall.toml"
    cfg.write_text("[collision]\nstall_fraction = 0.0\n\n[safety]\n"
                   "speed_margin_without_stall = 0.85\n")
    assert cli_main([*argv, "--out", str(tmp_path / "a"), "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert "FAILED: 0 of 4 cases fail; bars missed: nominal_margin_ge_10pct" in err
    assert cli_main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert "FAILED" not in capsys.readouterr().err


def test_ctrl_c_inside_a_run_stops_the_campaign_and_reports_what_ran(tmp_path, capsys,
                                                                    monkeypatch) -> None:
    """Ctrl-C arriving within a case's run (one process) used to stop that run only: the
    campaign judged the stopped run and went on, and exited 0. Now it stops there, reports
    the cases finished, marked as no verdict, and exits 130."""
    import signal

    from drive import sim

    runs = []

    class CtrlCOnTheThirdRun(sim.ControlLoop):
        def __init__(self, *a, **k) -> None:
            super().__init__(*a, **k)
            runs.append(self)

        def service(self, timeout: float) -> bool:
            if len(runs) == 3 and self.k == 100:
                signal.raise_signal(signal.SIGINT)
            return super().service(timeout)

    monkeypatch.setattr(sim, "ControlLoop", CtrlCOnTheThirdRun)
    argv = ["safety", "campaign", "--region", "abdomen", "--observer", "lpf_dob",
            "--monte-carlo", "0", "--phases", "2", "--workers", "1", "--out", str(tmp_path)]
    assert cli_main(argv) == 130
    assert len(runs) == 3  # the floors' free motion, two cases' runs; none after the stop
    head = re.search(r"interrupted after (\d+) of 8 cases: no verdict", capsys.readouterr().out)
    assert head and 0 < int(head.group(1)) < 8
    assert f"**Interrupted after {head.group(1)} of 8 cases: no verdict.**" in (
        tmp_path / "report.md").read_text()
