"""The controller step is pure, allocation-free, and runs its state machine correctly."""

from __future__ import annotations

import copy
import dis
import functools
import math
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from time import perf_counter_ns
from types import FrameType
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_py
from firmware_py.config import ControllerConfig
from firmware_py.step import (
    DISABLED,
    ENABLED,
    FAULT,
    RUNNING,
    Command,
    Controller,
    Feedback,
    Setpoint,
    make_controller,
)
from firmware_py.tomlconf import replace


def _fb(angle_deg: float = 10.0, **kw) -> Feedback:
    ratio = 222.1818181818182
    return Feedback(motor_angle=math.radians(angle_deg) * ratio, motor_speed=0.0, iq=0.2, **kw)


def test_step_is_a_pure_function_of_its_inputs(cfg) -> None:
    ctl = Controller(cfg)
    x = ctl.initial_state()
    sp = Setpoint(position=math.radians(30), enable=True, run=True)
    cmd = Command()
    for k in range(50):
        ctl.step(x, _fb(10 + 0.01 * k), sp, cmd)
    x1, x2 = copy.deepcopy(x), copy.deepcopy(x)
    c1, c2 = Command(), Command()
    fb = _fb(10.6)
    ctl.step(x1, fb, sp, c1)
    ctl.step(x2, fb, sp, c2)
    assert c1 == c2
    assert x1 == x2
    assert c1.iq_ref != 0.0


def test_step_allocates_nothing_that_survives(cfg) -> None:
    ctl = Controller(cfg)
    x = ctl.initial_state()
    sp = Setpoint(position=math.radians(30), enable=True, run=True)
    cmd = Command()
    fb = _fb()
    for _ in range(200):
        ctl.step(x, fb, sp, cmd)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(2000):
        fb.motor_angle += 1e-3 * (k % 7 - 3)
        ctl.step(x, fb, sp, cmd)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
    assert grown < 2048  # tracemalloc's own bookkeeping only, nothing per step


def test_state_machine_disabled_enabled_running_fault(cfg) -> None:
    ctl = Controller(cfg)
    x = ctl.initial_state()
    cmd = Command()
    ctl.step(x, _fb(), Setpoint(), cmd)
    assert cmd.mode == DISABLED and cmd.iq_ref == 0.0
    ctl.step(x, _fb(), Setpoint(enable=True), cmd)
    assert cmd.mode == ENABLED
    assert cmd.ref_pos == pytest.approx(math.radians(10.0))  # holds where it was enabled
    assert cmd.iq_ref > 0.0  # gravity compensation
    ctl.step(x, _fb(), Setpoint(position=0.5, enable=True, run=True), cmd)
    assert cmd.mode == RUNNING
    ctl.step(x, _fb(drive_fault=True), Setpoint(position=0.5, enable=True, run=True), cmd)
    assert cmd.mode == FAULT and cmd.iq_ref == 0.0
    # the fault latches while the drive still reports it, and even without a clear request
    ctl.step(x, _fb(), Setpoint(position=0.5, enable=True, run=True), cmd)
    assert cmd.mode == FAULT
    ctl.step(x, _fb(), Setpoint(clear_fault=True), cmd)
    assert cmd.mode == DISABLED
    ctl.step(x, _fb(), Setpoint(enable=True), cmd)
    assert cmd.mode == ENABLED


def test_current_command_is_saturated(cfg) -> None:
    ctl = Controller(cfg)
    x = ctl.initial_state()
    cmd = Command()
    ctl.step(x, _fb(0.0), Setpoint(enable=True), cmd)
    x.ref_pos = math.radians(20.0)  # a large error: the law asks for far more than the limit
    ctl.step(x, _fb(0.0), Setpoint(position=x.ref_pos, enable=True, run=True), cmd)
    assert cmd.saturated and abs(cmd.iq_ref) == cfg.limits.current


def test_overtravel_faults(cfg) -> None:
    ctl = Controller(cfg)
    x = ctl.initial_state()
    cmd = Command()
    ctl.step(x, _fb(cfg.limits.position_max_deg + 6.0), Setpoint(enable=True), cmd)
    assert cmd.mode == FAULT and cmd.fault


@pytest.mark.parametrize("name", ["artisan", "puma", "rsea", "rdht"])
def test_torque_loops_are_pure_and_allocation_free(name) -> None:
    """Each seed controller, dispatched once at configuration, steps without a clock and
    without net allocation; a non-finite measured torque is a safe stop."""
    from firmware_py.step import FAULT_TORQUE
    from hil.presets import PRESETS

    cfg = PRESETS[name].controller_config()
    ctl = Controller(cfg)
    assert ctl.torque_loop is not None and ctl.torque_loop.name == cfg.controller.kind
    ratio = cfg.model.ratio
    fb = Feedback(motor_angle=0.1 * ratio, iq=0.1, load_angle=0.099, sensor_torque=0.2)
    x, cmd = ctl.initial_state(), Command()
    sp = Setpoint(position=0.2, enable=True, run=True)
    for k in range(200):
        fb.sensor_torque = 0.2 + 1e-3 * (k % 5)
        ctl.step(x, fb, sp, cmd)
    assert hot_path_breaches(lambda: ctl.step(x, fb, sp, cmd)) == []
    x1, x2, c1, c2 = copy.deepcopy(x), copy.deepcopy(x), Command(), Command()
    ctl.step(x1, fb, sp, c1)
    ctl.step(x2, fb, sp, c2)
    assert c1 == c2 and x1 == x2 and c1.iq_ref != 0.0 and math.isfinite(c1.tau_meas)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(2000):
        fb.motor_angle += 1e-4 * (k % 7 - 3)
        fb.sensor_torque = 0.2 + 1e-3 * (k % 5)
        ctl.step(x, fb, sp, cmd)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
    assert grown < 2048
    fb.sensor_torque = fb.load_angle = math.nan
    ctl.step(x, fb, sp, cmd)
    assert cmd.mode == FAULT and cmd.fault & FAULT_TORQUE and cmd.iq_ref == 0.0


# Hot-path audit: what one step executes, traced opcode by opcode.
HOT_ROOT = str(Path(firmware_py.__file__).parent)
# opcodes that build an object: containers, strings, closures, generators, *args calls
BUILDS = frozenset({
    "BUILD_LIST", "BUILD_MAP", "BUILD_SET", "BUILD_TUPLE", "BUILD_STRING", "BUILD_SLICE",
    "BUILD_CONST_KEY_MAP", "FORMAT_VALUE", "LIST_APPEND", "LIST_EXTEND", "LIST_TO_TUPLE",
    "SET_ADD", "SET_UPDATE", "MAP_ADD", "DICT_UPDATE", "DICT_MERGE", "MAKE_FUNCTION",
    "RETURN_GENERATOR", "CALL_FUNCTION_EX", "IMPORT_NAME"})
# builtins that build an object or reach outside the step, loaded by name
MAKERS = frozenset({
    "list", "dict", "tuple", "set", "frozenset", "bytes", "bytearray", "str", "repr", "format",
    "object", "type", "array", "zip", "map", "filter", "enumerate", "sorted", "reversed",
    "iter", "print", "open", "input", "time", "datetime", "os", "sys", "random",
    "perf_counter", "perf_counter_ns", "monotonic", "monotonic_ns", "time_ns",
    "process_time", "copy", "deepcopy", "replace"})
PURE_C = frozenset({"abs", "min", "max", "len", "round"})  # builtins a step may call


def hot_path_breaches(run: Callable[[], None]) -> list[str]:
    """What ``run`` (steps of a controller) does that a fixed-rate firmware step may not:
    build an object (a container, a string, a closure; an instance of a class whose code is
    outside ``firmware_py``, such as a dataclass), load a maker or a clock by name, call a C
    function other than ``math``'s and PURE_C (a clock read, I/O), or run Python code outside
    ``firmware_py``. A ``for`` over a range or a stored sequence is the loop's counter and
    passes; an instance of a class of ``firmware_py`` with its own ``__init__`` is not seen."""
    found: set[str] = set()
    ops: dict[Any, dict[int, dis.Instruction]] = {}

    def local(frame: FrameType, event: str, arg: Any) -> Any:
        if event == "opcode":
            code = frame.f_code
            table = ops.get(code)
            if table is None:
                table = ops[code] = {i.offset: i for i in dis.get_instructions(code)}
            ins = table.get(frame.f_lasti)
            if ins is not None and (ins.opname in BUILDS or (
                    ins.opname in ("LOAD_GLOBAL", "LOAD_NAME") and ins.argval in MAKERS)):
                found.add(f"{code.co_qualname} line {frame.f_lineno}: {ins.opname} "
                          f"{ins.argval if ins.argval is not None else ''}".rstrip())
        return local

    def on_call(frame: FrameType, event: str, arg: Any) -> Any:
        if not frame.f_code.co_filename.startswith(HOT_ROOT):
            caller = frame.f_back
            if caller is not None and caller.f_code.co_filename.startswith(HOT_ROOT):
                found.add(f"runs {frame.f_code.co_qualname} ({frame.f_code.co_filename})")
            return None
        frame.f_trace_opcodes = True
        return local

    def on_c_call(frame: FrameType, event: str, arg: Any) -> None:
        if event == "c_call" and frame.f_code.co_filename.startswith(HOT_ROOT):
            mod = getattr(arg, "__module__", None)
            if not (mod == "math" or (mod == "builtins" and arg.__name__ in PURE_C)):
                found.add(f"{frame.f_code.co_qualname} calls {mod}.{arg.__qualname__}")

    sys.setprofile(on_c_call)
    sys.settrace(on_call)
    try:
        run()
    finally:
        sys.settrace(None)
        sys.setprofile(None)
    return sorted(found)


@functools.cache
def _demo_inputs() -> tuple[list[Feedback], list[Setpoint]]:
    from drive.tools.bench.step import recorded_feedback

    return recorded_feedback()


@pytest.mark.parametrize("arithmetic, kind", [
    *(("float", k) for k in ("none", "lpf_dob", "medob", "hosm", "flex_kf")),
    ("fixed", "lpf_dob"), ("fixed", "flex_kf")])
def test_the_hot_path_builds_nothing_and_reads_no_clock(arithmetic, kind) -> None:
    """The demo's ticks (enable, move, hand impact, detection, reaction, release), each
    observer, float and fixed: nothing built, no clock, no I/O (``hot_path_breaches``) on
    every 50th tick, every tick from the touch (2.0 s) to 0.1 s after it, 50 ticks from the
    detection and every tick that bridges a lost one (one in 100 is dropped). The first
    tick builds the observers' state from the first measurement, once, and is not audited."""
    cfg = replace(ControllerConfig(), {"observer": {"kind": kind},
                                       "loop": {"arithmetic": arithmetic},
                                       # hosm's own floor (20 N m) lets this hand pass
                                       "collision": {"floors": {"hosm": 12.0}}})
    ctl = make_controller(cfg)
    x, cmd = ctl.initial_state(), Command()
    fbs, sps = _demo_inputs()
    ctl.step(x, fbs[0], sps[0], cmd)
    found: set[str] = set()
    audited = modes = 0
    detected = -1
    for k in range(1, len(fbs)):
        fb, sp = fbs[k], sps[k]
        if k % 100 == 74:  # lost: the next tick bridges it
            continue
        if k % 100 == 75:
            fb = copy.copy(fb)
            fb.gap = 2
        if k % 50 == 0 or fb.gap > 1 or 2000 <= k < 2100 or 0 <= k - detected < 50:
            found.update(hot_path_breaches(lambda fb=fb, sp=sp: ctl.step(x, fb, sp, cmd)))
            audited += 1
            modes |= 1 << cmd.mode | (16 if cmd.collision else 0)
        else:
            ctl.step(x, fb, sp, cmd)
        if cmd.collision and detected < 0:
            detected = k  # the reaction's ticks from here on are audited
    assert sorted(found) == []
    assert audited > 190 and modes & (1 << ENABLED) and modes & (1 << RUNNING)
    assert modes & 16 or kind in ("none", "medob")  # medob's floor lets this hand pass


def test_a_build_or_a_clock_in_the_step_is_caught() -> None:
    """The audit fails what it is there to fail: a step that builds a list and a dict and
    reads a clock, by module and by a name imported from it, and runs a dataclass's code."""
    def leaky(fb: Feedback) -> float:
        scratch = [fb.motor_angle, {"t": time.monotonic()}]
        Command()
        return perf_counter_ns() + len(scratch)

    leaky.__code__ = leaky.__code__.replace(co_filename=HOT_ROOT + "/fake.py")
    found = hot_path_breaches(lambda: leaky(_fb()))
    text = "\n".join(found)
    for what in ("BUILD_LIST", "BUILD_MAP", "LOAD_GLOBAL time", "perf_counter_ns",
                 "calls time.monotonic", "calls time.perf_counter_ns",
                 "runs __create_fn__.<locals>.__init__"):
        assert what in text, (what, found)


@settings(max_examples=40, deadline=None)
@given(arithmetic=st.sampled_from(("float", "fixed")),
       kind=st.sampled_from(("lpf_dob", "flex_kf")),
       gaps=st.lists(st.integers(1, 300), min_size=5, max_size=40))
def test_any_gap_in_the_feedback_gives_a_finite_command_within_the_limit(arithmetic, kind,
                                                                          gaps) -> None:
    """The demo's feedback with any run of lost ticks (up to a wrapped tick counter and
    beyond the bridge): the step never raises, and its command is finite and within the
    current limit."""
    cfg = replace(ControllerConfig(), {"observer": {"kind": kind},
                                       "loop": {"arithmetic": arithmetic}})
    ctl = make_controller(cfg)
    x, cmd = ctl.initial_state(), Command()
    fbs, sps = _demo_inputs()
    k = 0
    for g in gaps * 3:
        k += g
        if k >= len(fbs):
            break
        fb = copy.copy(fbs[k])
        fb.gap = g
        ctl.step(x, fb, sps[k], cmd)
        assert math.isfinite(cmd.iq_ref) and abs(cmd.iq_ref) <= cfg.limits.current
        assert math.isfinite(cmd.tau_d_hat)
