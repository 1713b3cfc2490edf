"""The fixed-point twin of the step: integer-only hot path, formats, accuracy vs the float step."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

import firmware_py.fixed as fixed_pkg
from drive.cli import main
from drive.tools.bench.fixedpoint import shadow_demo
from firmware_py import modes
from firmware_py.config import ControllerConfig
from firmware_py.errors import ConfigError
from firmware_py.fixed import FixedController
from firmware_py.fixed.lut import CosLut, ExpNegSqLut
from firmware_py.fixed.q import ANG_L, SPD_M, Alu, gain, shr, to_word
from firmware_py.fixed.step import (
    FixedCommand,
    FixedCore,
    FixedFeedback,
    FixedSetpoint,
    FixedState,
)
from firmware_py.friction import exp_neg_sq
from firmware_py.step import Command, Controller, Feedback, Setpoint, make_controller
from firmware_py.tomlconf import replace

FIXED_DIR = str(Path(fixed_pkg.__file__).parent)
MODES_FILE = modes.__file__


def _floats_in(obj, seen: set[int]) -> list[str]:
    """Paths of every float reachable from ``obj``'s attributes (constants and state)."""
    if id(obj) in seen:
        return []
    seen.add(id(obj))
    if isinstance(obj, float):
        return ["."]
    if isinstance(obj, bool | int | str | type(None)):
        return []
    if isinstance(obj, dict):
        items = list(obj.items())
    elif isinstance(obj, list | tuple):
        items = list(enumerate(obj))
    elif hasattr(obj, "typecode"):  # array.array: its type code says it all
        return [] if obj.typecode in "bBhHiIlLqQ" else ["array"]
    else:
        names = list(getattr(obj, "__dict__", {})) + [
            n for c in type(obj).__mro__ for n in getattr(c, "__slots__", ())]
        items = [(n, getattr(obj, n)) for n in names if hasattr(obj, n)]
    out = []
    for k, v in items:
        out += [f"{k}{p}" for p in _floats_in(v, seen)]
    return out


def _trace_floats(fn, *args) -> int:
    """Run fn(*args) with opcode tracing; count the opcodes of package code that see a float
    in a local variable or return one."""
    hits = {"n": 0, "where": set()}

    def local(frame, event, arg):
        if event == "opcode":
            for name, v in frame.f_locals.items():
                if isinstance(v, float):
                    hits["n"] += 1
                    hits["where"].add(f"{frame.f_code.co_name}:{name}")
        elif event == "return" and isinstance(arg, float):
            hits["n"] += 1
            hits["where"].add(f"{frame.f_code.co_name}:return")
        return local

    def global_(frame, event, arg):
        if frame.f_code.co_filename.startswith(FIXED_DIR) or \
                frame.f_code.co_filename == MODES_FILE:  # the state machine both steps share
            frame.f_trace_opcodes = True
            return local
        return None

    sys.settrace(global_)
    try:
        fn(*args)
    finally:
        sys.settrace(None)
    assert not hits["where"], sorted(hits["where"])
    return hits["n"]


def _recorded_ticks(cfg: ControllerConfig, n: int):
    """Feedback and set points of the first ``n`` ticks of the lockstep demo under ``cfg``."""
    return shadow_demo(cfg, ticks=n, keep_inputs=True).inputs


@pytest.mark.parametrize("kind", ["lpf_dob", "flex_kf"])
def test_the_fixed_step_has_no_float_in_its_hot_path(kind) -> None:
    cfg = replace(ControllerConfig(), {"observer": {"kind": kind},
                                       "impedance": {"type": 1, "r_d": 2.0}})
    core = FixedController(cfg).core
    assert _floats_in(core.__dict__, set()) == []  # every constant of the core is an int
    a = core.alu
    words = [((to_word(f.motor_angle, 17, a), to_word(f.motor_speed, 19, a),
               to_word(f.iq, 24, a), to_word(f.load_angle, 28, a)),
              (to_word(s.position, 28, a), s.enable, s.run, s.clear_fault))
             for f, s in _recorded_ticks(cfg, 2060)]  # through the hand impact at 2.0 s
    fb, sp, cmd = FixedFeedback(has_l=True), FixedSetpoint(), FixedCommand()
    x = FixedState()
    seen = []

    def run(lo: int, hi: int) -> None:
        for (fb.theta_m, fb.omega_m, fb.iq, fb.theta_l), (
                sp.position, sp.enable, sp.run, sp.clear_fault) in words[lo:hi]:
            core.step(x, fb, sp, cmd)
            seen.append(cmd.collision)

    assert _trace_floats(run, 0, 40) == 0  # start-up: observer initialisation, enable
    run(40, 1990)
    assert _trace_floats(run, 1990, 2060) == 0  # the impact and its detection
    assert any(seen[1990:]) and not any(seen[:1990])
    assert _floats_in(x, set()) == [] and _floats_in(cmd, set()) == []
    assert core.alu.overflows == 0


def test_the_hot_path_code_has_no_float_literal() -> None:
    from firmware_py import fxmath
    from firmware_py.fixed import lut, observers, q

    hot = [FixedCore.step, observers.FixedFriction.torque, observers.FixedIir.step,
           observers.FixedLpfDob.update, observers.FixedLpfDob._u, observers.FixedFlexKf.update,
           lut.CosLut.__call__, lut.ExpNegSqLut.__call__, lut._interp,
           q.shr, fxmath.sat, q.acc_terms, *(getattr(q.Alu, n) for n in
                                           ("sat32", "acc64", "add", "sub", "mulg", "mul"))]
    for fn in hot:
        codes = [fn.__code__]
        while codes:
            code = codes.pop()
            assert not [c for c in code.co_consts if isinstance(c, float)], fn.__qualname__
            codes += [c for c in code.co_consts if hasattr(c, "co_consts")]


def test_a_float_in_the_core_would_be_caught() -> None:
    core = FixedCore(ControllerConfig())
    core.threshold = 4.0  # a float constant sneaks in

    def leaky() -> None:
        t = core.threshold * 2
        del t

    leaky.__code__ = leaky.__code__.replace(co_filename=FIXED_DIR + "/fake.py")
    with pytest.raises(AssertionError, match="leaky:t"):
        _trace_floats(leaky)
    assert _floats_in(core.__dict__, set()) == ["threshold."]


def test_gains_keep_thirty_bits_and_saturate() -> None:
    for k in (1e-9, 3.3e-4, 0.999, 1.0, 222.18, 1.2e4):
        g = gain(k, 20, 24)
        assert 2**30 <= abs(g.c) < 2**31
        x = 123456789
        assert shr(g.c * x, g.s) == pytest.approx(k * x * 16, rel=2e-9, abs=1)
    alu = Alu()
    assert alu.add(2**31 - 10, 100) == 2**31 - 1 and alu.overflows == 1
    assert alu.mul(-(2**30), 2**30, 20) == -(2**31) and alu.overflows == 2
    assert to_word(1e9, 28, alu) == 2**31 - 1 and alu.saturations == 1
    with pytest.raises(ConfigError, match="beyond a 32-bit word"):
        gain(1e12, 0, 20)


def test_tables_match_the_float_helpers() -> None:
    alu = Alu()
    cos = CosLut(ANG_L.frac)
    assert max(abs(cos(alu, to_word(t / 100, 28, alu)) / 2**30 - math.cos(t / 100))
               for t in range(-700, 700)) < 5e-6
    e = ExpNegSqLut(1 / 20.0, SPD_M.frac)
    assert max(abs(e(alu, to_word(w / 10, 19, alu)) / 2**30 - exp_neg_sq(w / 200))
               for w in range(0, 700)) < 1e-6
    assert alu.overflows == 0


@pytest.mark.parametrize("kind,imp", [("lpf_dob", 2), ("flex_kf", 1), ("flex_kf", 2)])
def test_the_twin_follows_the_float_step_on_the_same_feedback(kind, imp) -> None:
    cfg = replace(ControllerConfig(), {"observer": {"kind": kind},
                                               "impedance": {"type": imp, "r_d": 1.5}})
    r = shadow_demo(cfg, ticks=2100)
    assert r.max_pct["iq_ref"] < 0.5 and r.max_pct["tau_d_hat"] < 0.5
    assert r.max_pct["iq_ref"] > 0.0  # they are two different arithmetics
    assert r.detect_float is not None and r.detect_float == r.detect_fixed
    assert r.overflows == 0


def test_both_steps_take_the_gravity_offset() -> None:
    """tau_g = m g l_c cos(theta_L + offset) in the float step and in its twin."""
    cfg = replace(ControllerConfig(), {"model": {"gravity_offset": 0.15}})
    m = cfg.model
    for deg in (-60.0, 0.0, 60.0):
        th = math.radians(deg)
        fb = Feedback(motor_angle=th * m.ratio, load_angle=th)
        want = m.gravity_gain * math.cos(th + 0.15)
        assert abs(want - m.gravity_gain * math.cos(th)) > 0.02  # the offset matters here
        for step in (Controller(cfg), FixedController(cfg)):
            cmd = Command()
            step.step(step.initial_state(), fb, Setpoint(), cmd)
            assert cmd.tau_ff_grav == pytest.approx(want, abs=1e-3), (type(step), deg)


def test_arithmetic_selects_the_step_and_refuses_what_it_lacks() -> None:
    base = ControllerConfig()
    assert isinstance(make_controller(base), Controller)
    fixed = replace(base, {"loop": {"arithmetic": "fixed"}})
    ctl = make_controller(fixed)
    assert isinstance(ctl, FixedController)
    x, cmd = ctl.initial_state(), Command()
    ctl.step(x, Feedback(motor_angle=math.nan), Setpoint(enable=True), cmd)
    assert cmd.fault and cmd.iq_ref == 0.0  # non-finite input: a safe stop
    with pytest.raises(ConfigError, match="observer 'hosm' is not available"):
        make_controller(replace(fixed, {"observer": {"kind": "hosm"}}))
    with pytest.raises(ConfigError, match=r"loop\.arithmetic"):
        replace(base, {"loop": {"arithmetic": "double"}})


def test_the_demo_runs_on_the_fixed_step(tmp_path, capsys) -> None:
    conf = tmp_path / "c.toml"
    conf.write_text('[loop]\narithmetic = "fixed"\n')
    assert main(["demo", "--config", str(conf), "--out", str(tmp_path / "o")]) == 0
    assert "detected at 2.0" in capsys.readouterr().out


def test_bench_fixedpoint_runs_and_the_fixed_step_meets_the_float_steps_bars(
        monkeypatch, capsys) -> None:
    """One variant and one contact phase (the bench sweeps 8 variants and 4 phases); the
    command had raised a TypeError since the accuracy bench took sensor sets."""
    from drive.tools.bench import fixedpoint

    monkeypatch.setattr(fixedpoint, "variants", lambda seeds: [
        {"observer": "flex_kf", "impedance_type": 2, "load_encoder": True, "seed": 1}])
    monkeypatch.setattr(fixedpoint, "OBSERVERS", ("flex_kf",))
    monkeypatch.setattr(fixedpoint, "CLOSED_PHASES", 1)
    assert main(["bench", "fixedpoint", "--short", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    s = out["summary"]
    assert s["runs"] == 6 and s["overflows"] == 0 and s["same_tick_everywhere"]
    assert s["max_pct_tau_d_hat"] <= fixedpoint.GOAL_PCT
    assert set(out["closed_loop"]) == {"load_encoder", "motor_only"}
    assert set(out["closed_loop"]["motor_only"]["flex_kf"]) == {"float", "fixed"}
    assert s["bars_met_fixed"]


def test_an_interrupted_bench_fixedpoint_reports_the_shadow_runs_it_finished(
        ctrl_c_after_first, capsys) -> None:
    """Ctrl-C in the second shadow run: the first run's row and summary are printed, marked
    as interrupted with no closed-loop verdict, and the exit is 130."""
    from drive.tools.bench import fixedpoint

    ctrl_c_after_first(fixedpoint, "shadow_run")
    assert main(["bench", "fixedpoint", "--short", "--json"]) == 130
    out = json.loads(capsys.readouterr().out)
    n = len(fixedpoint.variants(1)) * (1 + len(fixedpoint.accuracy.scenarios(True)))
    assert out["interrupted"] == f"after 1 of {n} shadow runs: no closed-loop verdict"
    assert out["summary"]["runs"] == 1 and out["shadow"][0]["scenario"] == "demo"
    assert "closed_loop" not in out and out["summary"]["overflows"] == 0
