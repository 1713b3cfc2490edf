"""The controller step is pure, allocation-free, and runs its state machine correctly."""

from __future__ import annotations

import copy
import math
import time
import tracemalloc

import pytest

from firmware_py.step import (
    DISABLED,
    ENABLED,
    FAULT,
    RUNNING,
    Command,
    Controller,
    Feedback,
    Setpoint,
)


def _fb(angle_deg: float = 10.0, **kw) -> Feedback:
    ratio = 222.1818181818182
    return Feedback(motor_angle=math.radians(angle_deg) * ratio, motor_speed=0.0, iq=0.2, **kw)


def test_step_is_a_pure_function_of_its_inputs(cfg, monkeypatch) -> None:
    ctl = Controller(cfg)
    x = ctl.initial_state()
    sp = Setpoint(position=math.radians(30), enable=True, run=True)
    cmd = Command()
    for k in range(50):
        ctl.step(x, _fb(10 + 0.01 * k), sp, cmd)
    # no clock may be read inside the step
    for name in ("time", "monotonic", "perf_counter"):
        monkeypatch.setattr(time, name, lambda: pytest.fail("the step read a clock"))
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
def test_torque_loops_are_pure_and_allocation_free(name, monkeypatch) -> None:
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
    for clock in ("time", "monotonic", "perf_counter"):
        monkeypatch.setattr(time, clock, lambda: pytest.fail("the step read a clock"))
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
