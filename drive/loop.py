"""The controller side of the 1 kHz loop: wait for feedback, run the step, send the command.

N >= 1 axes share one bus: a tick is complete once every axis's feedback for it is, then one
step runs over all of them and every set point is sent. The loop never reads a clock to
decide anything: each tick is triggered by feedback frames from the drives (or the HIL), which
own the clock. HIL truth frames are routed to the
recorder only; the controller never sees them. No frame raises out of the receive path: what
cannot be decoded is counted. A fault (refused frames, implausible feedback, a drive that is
not enabled or reports a fault, lost feedback, a non-finite command) on any axis sends
``disable`` to every drive at once, is recorded with its reason and axis, and ends the
stepping: the run is then a faulted run.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import can
import cantools

from drive import interrupt
from drive.bus import receive
from drive.client import DriveClient
from drive.errors import BusError, ConfigError, ProtocolError
from drive.guard import FeedbackGuard, GuardState
from drive.profiles import for_profile
from drive.protocol import codec, database, truth_ids
from drive.record import ARM_COLS, ARM_TRUTH_COLS, TRUTH_COLS, BusRecorder, SignalRecorder
from drive.schedule import WARMUP_TICKS
from firmware_py.config import ControllerConfig, SystemConfig
from firmware_py.step import FAULT, Command, Feedback, JointGroup, Setpoint

DRAIN_MOST_S = 0.5  # s the run's end waits, at most, for the bus to fall quiet
ANSWER_MARGIN = 1.5  # real time: feedback older than a period less this x the answer time skips


@dataclass
class LoopStats:
    ticks: int = 0
    lost_ticks: int = 0  # gaps in the drive's tick counter (the largest of any axis)
    first_collision_tick: int = -1  # on any axis
    peak_contact_force: float = 0.0  # N, from the HIL truth frames (the largest of any axis)
    true_load_angle: float = float("nan")  # rad, last HIL truth (of the first axis)
    undecodable: int = 0  # datagrams or frames no decoder could take (foreign, short, garbage)
    foreign: int = 0  # frames on IDs that are neither the drives' nor the HIL's
    missing_ticks: int = 0  # consecutive drive ticks without complete feedback (in-process)
    stale: int = 0  # real time: feedback a period old when complete, skipped unanswered
    before_hello: int = 0  # frames queued before the session's hello, logged, not answered
    fault_tick: int = -1


@dataclass
class AxisStats:
    """What one axis measured (the loop's ``LoopStats`` holds the run's totals)."""

    lost_ticks: int = 0
    first_collision_tick: int = -1
    peak_contact_force: float = 0.0  # N
    true_load_angle: float = float("nan")  # rad


@dataclass(frozen=True)
class FaultRecord:
    tick: int
    t: float
    reason: str
    axis: str = ""  # the axis it came from ("" when the loop has one axis)


# the recorder's truth column of each HIL truth signal (HilTruth, HilTruthState)
TRUTH_SIGNALS = {"ExternalTorque": "true_tau_d", "ExternalTorquePeak": "true_tau_d_peak",
                 "ContactForce": "true_contact_force", "ContactActive": "true_contact",
                 "LoadAngle": "true_load_angle", "MotorTorque": "true_motor_torque"}


@dataclass(frozen=True)
class TruthFrame:
    """How the loop reads one HIL truth frame: its length and decoder, where its tick, contact
    force and load angle are among the decoded values, and which recorder columns
    (``TRUTH_COLS`` indices, ``cols``) its other values (``signals``) fill."""

    length: int
    decode_values: Callable[[bytes], tuple]
    tick: int
    force: int | None
    load_angle: int | None
    signals: tuple[int, ...]
    cols: tuple[int, ...]

    @classmethod
    def of(cls, name: str) -> TruthFrame:
        msg = database().get_message_by_name(name)
        names = [s.name for s in msg.signals]
        sig = [i for i, n in enumerate(names) if n in TRUTH_SIGNALS]
        return cls(msg.length, codec(msg).decode_values, names.index("Tick"),
                   names.index("ContactForce") if "ContactForce" in names else None,
                   names.index("LoadAngle") if "LoadAngle" in names else None, tuple(sig),
                   tuple(TRUTH_COLS.index(TRUTH_SIGNALS[names[i]]) for i in sig))


class Axis:
    """One drive of the loop: its client (over the drive profile), feedback guard, state
    check and tick tracking."""

    def __init__(self, bus: can.BusABC, cfg: ControllerConfig, name: str, named: bool) -> None:
        self.cfg = cfg
        self.name = name
        self.label = f"{name}: " if named else ""  # how a fault names it (N > 1)
        self.client = DriveClient(bus, cfg)
        self.profile = self.client.profile
        self.fb = self.profile.fb  # the profile decodes into it in place
        self.telemetry_every = cfg.loop.telemetry_every
        top = self.profile.current_range()
        if cfg.limits.current > top:
            raise ConfigError(f"{self.label}limits.current {cfg.limits.current} A is beyond "
                              f"the {cfg.drive.profile} command frame's range {top:g} A")
        self.guard = FeedbackGuard(cfg, self.client.profile.use_aux)
        self.guard_state = GuardState()
        self.stats = AxisStats()
        self.truth_ids = truth_ids(cfg.loop.node_id)
        self.k = -1  # unwrapped tick of this drive
        self.ready = False  # this tick's feedback is complete
        self.hb_at_hello = 0
        self.errors_at_start = -1  # the drive's error word in its first report since hello
        self.iq_sent = 0.0
        self.t_fb = 0.0  # host clock: when the last feedback came

    def lost_reason(self, seconds: float) -> str:
        prof = self.client.profile
        return (f"{self.label}feedback lost: {prof.name} node {prof.node_id} sent no complete "
                f"feedback for {1e3 * seconds:.0f} ms ({self.client.waiting_for()})")

    def reported_enabled(self) -> bool | None:
        """The drive's state for the current check. A ``disabled`` in the first report since
        hello may have been sent before the enable took effect (a drive that was running):
        None, not known."""
        st = self.client.profile.status
        if st.state == "disabled" and st.heartbeats - self.hb_at_hello < 2:
            return None
        return st.state != "disabled"

    def drive_state(self) -> str:
        """After two reports of its state since hello, the drive must be enabled."""
        st = self.client.profile.status
        if st.heartbeats - self.hb_at_hello < 2 or st.state == "enabled":
            return ""
        errors = f" with errors {st.error_text or st.errors}" if st.errors else ""
        return (f"{self.client.profile.name} drive node {self.client.profile.node_id} is "
                f"{st.state}{errors}: expected enabled (closed-loop torque control)")


def make_group(system: SystemConfig) -> Any:
    """The step over every axis: independent joints (``JointGroup``), or for
    ``kind = "opspace"`` the arm's operational-space controller."""
    if system.opspace_kind:
        from firmware_py.controllers.opspace import ArmController

        return ArmController(system)
    return JointGroup(system.axes)


class ControlLoop:
    """N >= 1 axes on one bus: a DriveClient (over each axis's drive profile) per axis, one
    step over all of them, recording.

    One tick gathers every axis's feedback, steps once and sends every set point; a fault,
    lost feedback or a refused state on any axis takes torque off every axis. ``cfg`` is one
    axis's ``ControllerConfig`` or a ``SystemConfig``. ``scheduler`` paces the set points on
    the host's clock (profiles whose drive answers each command instead of sending feedback on
    its own clock); lockstep runs pass None. ``scratch``: ``out_dir`` is scratch space for a
    caller that reads the signals back (``record.spilled_table``): no CSV, no bus log."""

    def __init__(self, bus: can.BusABC, cfg: ControllerConfig | SystemConfig,
                 scenario: Any, out_dir: Path | None = None, scheduler: Any = None,
                 scratch: bool = False) -> None:
        system = cfg if isinstance(cfg, SystemConfig) else SystemConfig(base=cfg)
        system = replace(system, axes=tuple(for_profile(c) for c in system.axes))
        self.system = system
        self.n = system.n
        self.bus = bus
        self.scenario = scenario
        self.scheduler = scheduler
        self.axes = tuple(Axis(bus, c, name, self.n > 1)
                          for c, name in zip(system.axes, system.names, strict=True))
        # frame ID -> the axes that decode it: one, or several of a profile whose drives share
        # a reply ID and name themselves in the payload (MIT)
        self._rx: dict[int, tuple[Axis, ...]] = {}
        self._truth: dict[int, tuple[Axis, TruthFrame]] = {}
        self._truth_queue: list[tuple[tuple[Axis, TruthFrame], can.Message]] = []
        tx: set[int] = set()
        for a in self.axes:
            shared = {fid for fid in a.client.rx_ids & set(self._rx)
                      if all(b.cfg.drive.profile == a.cfg.drive.profile == "mit"
                             for b in self._rx[fid])}
            ids = a.client.rx_ids - shared | a.client.tx_ids | frozenset(a.truth_ids.values())
            if ids & (set(self._rx) | tx | set(self._truth)) or a.client.rx_ids & tx:
                raise ConfigError(f"axis '{a.name}' shares frame IDs with another axis on the "
                                  "bus: give it another node ID")
            for fid in a.client.rx_ids:
                self._rx[fid] = (*self._rx.get(fid, ()), a)
            tx |= a.client.tx_ids
            self._truth.update({fid: (a, TruthFrame.of(name))
                                for name, fid in a.truth_ids.items()})
        self._tx = frozenset(tx)
        first = self.axes[0]
        self.cfg = first.cfg
        self.client = first.client
        self.guard = first.guard
        self.guard_state = first.guard_state
        self.faults: list[FaultRecord] = []
        self.stopped = ""  # "SIGINT" or "SIGTERM" when the run was stopped from outside
        self.loss_ticks = min(max(2, round(c.loop.feedback_timeout_ms * c.loop.rate_hz / 1e3))
                              for c in system.axes)
        self.group = make_group(system)
        self.fbs = tuple(a.fb for a in self.axes)
        self.cmds = tuple(Command() for _ in self.axes)
        self.cmd = self.cmds[0]
        self._pairs = tuple(zip(self.axes, self.cmds, strict=True))
        self.sps, self.sp, self._sp_of = self._setpoints()
        self._targets = self.sps if self.sps is not None else (self.sp,)  # the scenario's
        self.state = self.group.initial_state()
        # one step on throwaway state before any clock runs: first-call costs (tables, caches)
        # are paid here, not in the drive's first watchdog period
        warm = self._setpoints()[2]
        self.group.step(self.group.initial_state(), tuple(Feedback() for _ in self.axes), warm,
                        tuple(Command() for _ in self.axes))
        self.stats = LoopStats()
        self._waiting = self.n  # axes whose feedback of this tick is not complete yet
        self.k = -1  # unwrapped tick (the first axis's)
        self.dt = self.cfg.dt
        arm = system.opspace_kind
        self.signals = SignalRecorder(
            out_dir / "signals.csv", system.names if self.n > 1 else ("",),
            ARM_COLS if arm else (), ARM_TRUTH_COLS if arm else (),
            csv=not scratch) if out_dir else None
        self.buslog = BusRecorder(out_dir / "bus.log") if out_dir and not scratch else None
        # the records a run killed outright left in out_dir, which the recorders formatted
        self.recovered = [r.recovered for r in (self.signals, self.buslog)
                          if r is not None and r.recovered is not None]
        self._received: list[tuple[can.Message, float]] = []  # to log, (frame, time)
        self._stale_s = 0.0  # the period feedback is judged against (s); 0: not judged
        self._answer_s = 0.0  # running mean of complete feedback to set points sent (s)
        self._t_complete = 0.0  # wall time the tick's feedback was judged complete
        self._wall = time.time  # the clock bus frames are stamped on

    def _setpoints(self) -> tuple[tuple[Setpoint, ...] | None, Any, Any]:
        """(per-joint set points or None, the first one or the arm's Cartesian set point,
        what the step takes)."""
        if self.system.opspace_kind:
            from firmware_py.controllers.opspace import CartesianSetpoint

            sp = CartesianSetpoint()
            return None, sp, sp
        sps = tuple(Setpoint() for _ in self.axes)
        return sps, sps[0], sps

    # -- one axis's names, kept for the single-axis callers -----------------------------------
    @property
    def controller(self) -> Any:
        """The step: the one joint's Controller, else the group."""
        return self.group.controllers[0] if self.sps is not None and self.n == 1 else self.group

    @controller.setter
    def controller(self, c: Any) -> None:
        self.group.controllers[0] = c

    @property
    def x(self) -> Any:
        """The step's state: the one joint's, else the group's."""
        return self.state[0] if self.sps is not None and self.n == 1 else self.state

    @x.setter
    def x(self, value: Any) -> None:
        self.state[0] = value

    @property
    def t(self) -> float:
        return max(self.k, 0) * self.dt

    def _log(self, msg: can.Message) -> None:
        """Log a frame sent now, after the received ones it answers."""
        if self.buslog is not None:
            self._log_received()
            self.buslog(msg, self.t)

    def _log_received(self) -> None:
        """Log the frames received since the last send, with the time they came at: their
        formatting is off the path from feedback to set point."""
        for msg, t in self._received:
            self.buslog(msg, t)  # type: ignore[misc]
        self._received.clear()

    def _log_all(self, frames: list[can.Message]) -> None:
        for msg in frames:
            self._log(msg)

    def set_check_rates(self, on: bool) -> None:
        """Judge the drives' cyclic rates, and the age of their feedback, on the wall clock
        (off in lockstep)."""
        for a in self.axes:
            a.client.profile.check_rates = on
        self._stale_s = self.dt if on and self.scheduler is None else 0.0

    def _stale(self, msg: can.Message) -> bool:
        """Real time, drive's clock: the tick's feedback completed so long before now (this
        process was held up) that its answer would reach the drive after the period: a
        period less ``ANSWER_MARGIN`` times the time this loop takes to answer (a running
        mean, at most half the period off). The drive would refuse a late answer, and three
        refusals in a row fault the run, so it is skipped and counted instead (the drive holds
        its set point; its watchdog judges the gap), and the next tick's feedback answered:
        answering a backlog tick by tick keeps every answer late. Not judged: the first
        ``WARMUP_TICKS`` (cold code; a real-time HIL runs them in lockstep, waiting for every
        answer), and a frame stamp off this host's wall clock (some interfaces stamp in
        hardware time)."""
        self._t_complete = now = self._wall()
        age = now - msg.timestamp
        limit = self._stale_s - min(ANSWER_MARGIN * self._answer_s, 0.5 * self._stale_s)
        if self.stats.ticks < WARMUP_TICKS or not limit <= age < 1.0:
            return False
        for a in self.axes:
            a.ready = False
        self._waiting = self.n
        self.stats.stale += 1
        return True

    def hello(self) -> None:
        """Configure every drive and ask it to enable (with the configured watchdog)."""
        for a in self.axes:
            a.hb_at_hello = a.client.profile.status.heartbeats
            self._log_all(a.client.send_control("start"))
            self._log_all(a.client.send_control("enable"))

    def goodbye(self) -> None:
        """Take torque off every drive (each is tried; the first bus error is raised)."""
        err: can.CanError | None = None
        for a in self.axes:
            try:
                self._log_all(a.client.send_control("disable"))
            except can.CanError as exc:
                err = err or exc
        if err is not None:
            raise err

    def handshake(self, timeout: float, resend: float = 0.05) -> None:
        """Say hello until the first feedback arrives (the HIL may start later). What a
        running drive sent before the hello is logged, not answered: its ticks are over."""
        self._take_queued()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.hello()
            if self.service(resend):
                return
        late = [a for a in self.axes if not a.ready] or list(self.axes)
        raise BusError("no complete feedback from drive node " + ", ".join(
            f"{a.cfg.loop.node_id}" for a in late) + f" within {timeout} s (" + "; ".join(
            a.client.waiting_for() for a in late) + ")")

    def _take_queued(self) -> None:
        """Log the frames queued before this session's hello (``before_hello``)."""
        while True:
            msg, bad = receive(self.bus, 0.0)
            self.stats.undecodable += bad
            if msg is None:
                return
            self.stats.before_hello += 1
            if self.buslog is not None:
                self.buslog(msg, 0.0)

    @property
    def faulted(self) -> bool:
        return bool(self.faults)

    def fault(self, reason: str, late_ticks: int = 0, axis: Axis | None = None) -> None:
        """Record a fault and take torque off every axis at once (only the first one stops
        the drives); ``late_ticks`` are the drive ticks since the last complete feedback."""
        k = self.k + late_ticks
        name = axis.name if axis is not None and self.n > 1 else ""
        if axis is not None and not reason.startswith(axis.label):
            reason = axis.label + reason
        self.faults.append(FaultRecord(k, max(k, 0) * self.dt, reason, name))
        if len(self.faults) == 1:
            self.stats.fault_tick = k
            for cmd in self.cmds:
                cmd.iq_ref = 0.0
            with contextlib.suppress(can.CanError):
                self.goodbye()

    def on_frame(self, msg: can.Message) -> bool:
        """Route one received frame; True when a tick's feedback is complete on every axis.
        Never raises on a frame's content."""
        fid = msg.arbitration_id
        if fid in self._tx:  # our own echo
            return False
        if self.buslog is not None:
            self._received.append((msg, self.t))
        axes = self._rx.get(fid)
        if axes is not None:
            complete = False
            for a in axes:
                try:
                    done = a.client.feed(msg)
                except ProtocolError as exc:  # the profile's own verdict (rates, state)
                    if not self.faulted:  # at the tick arriving
                        self.fault(str(exc), 1 + self.stats.missing_ticks, a)
                    continue
                except (ValueError, KeyError, IndexError, cantools.database.DecodeError):
                    self.stats.undecodable += 1
                    continue
                prof = a.client.profile
                if prof.fault_reason and not self.faulted:
                    self.fault(prof.fault_reason, 1 + self.stats.missing_ticks, a)
                if done:
                    complete = True
                    if not a.ready:
                        a.ready = True
                        self._waiting -= 1
            return complete and not self._waiting
        hit = self._truth.get(fid)
        if hit is None:
            self.stats.foreign += 1  # neither our drives' nor the HIL's: counted, not used
            return False
        self._truth_queue.append((hit, msg))  # decoded once the tick's set points are out
        return False

    def _take_truth(self) -> None:
        """Decode the HIL's truth frames received since the last call."""
        for hit, msg in self._truth_queue:
            self._truth_frame(*hit, msg)
        self._truth_queue.clear()

    def _truth_frame(self, a: Axis, truth: TruthFrame, msg: can.Message) -> None:
        if len(msg.data) != truth.length:
            return
        values = truth.decode_values(bytes(msg.data))
        st = a.stats
        if truth.force is not None:
            force = values[truth.force]
            if force > st.peak_contact_force:
                st.peak_contact_force = force
            if force > self.stats.peak_contact_force:
                self.stats.peak_contact_force = force
        else:
            st.true_load_angle = values[truth.load_angle]
            if a is self.axes[0]:
                self.stats.true_load_angle = st.true_load_angle
        if self.signals is not None:
            self.signals.truth(values[truth.tick], truth.cols,
                               [values[i] for i in truth.signals], self._axis_index(a))

    def _axis_index(self, a: Axis) -> int:
        return 0 if self.n == 1 else self.axes.index(a)

    def service(self, timeout: float) -> bool:
        """Receive until a tick's feedback is complete, then step and reply; False on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            left = max(0.0, deadline - time.monotonic())
            try:
                msg = self.bus.recv(timeout=left)
            except can.CanOperationError:  # e.g. a foreign datagram on the multicast port
                self.stats.undecodable += 1
                continue
            if msg is None:
                return False
            if self.on_frame(msg) and not (self._stale_s and self._stale(msg)):
                break
        with interrupt.atomic():
            self._tick()
        return True

    def missed(self) -> None:
        """A drive tick passed without complete feedback (in-process runner)."""
        self.stats.missing_ticks += 1
        if self.stats.missing_ticks >= self.loss_ticks and not self.faulted:
            self.lost(self.stats.missing_ticks / self.cfg.loop.rate_hz,
                      self.stats.missing_ticks)

    def lost(self, seconds: float, late_ticks: int = 0) -> None:
        """No complete feedback for ``seconds``: a fault naming the axes it is missing on."""
        late = [a for a in self.axes if not a.ready] or list(self.axes)
        self.fault("; ".join(a.lost_reason(seconds) for a in late), late_ticks, late[0])

    def _tick(self) -> None:
        sched = self.scheduler
        now = sched.now() if sched is not None else 0.0
        lost = 0
        for a in self.axes:
            a.ready = False
            st = a.profile.status
            if a.errors_at_start < 0 and st.heartbeats > a.hb_at_hello:
                a.errors_at_start = st.errors  # latched before this run
            fb = a.fb
            if a.k < 0:
                a.k, a.t_fb, fb.gap = fb.tick, now, 1
                continue
            step = (fb.tick - a.k) & 0xFF
            if sched is not None:  # the host's clock: ticks from the time between replies
                step = max(1, round((now - a.t_fb) / self.dt))  # (the drive integrates on
                a.t_fb = now  # its own clock)
            if step > 1:
                a.stats.lost_ticks += step - 1
                lost = max(lost, step - 1)
            fb.gap = step if step else 256  # drive ticks since the last feedback: the step
            a.k += fb.gap  # bridges the lost ones
        self._waiting = self.n
        stats = self.stats
        stats.lost_ticks += lost
        self.k = self.axes[0].k
        stats.missing_ticks = 0
        t = self.t
        for sp in self._targets:
            self.scenario.setpoint(t, sp)
        if not self.faults:
            for a in self.axes:
                fb = a.fb
                prof = a.profile
                why = (a.drive_state()
                       or a.guard.check(a.guard_state, fb, a.iq_sent, a.reported_enabled(),
                                        fb.gap, sched is None))
                if fb.drive_fault and not why:
                    st = prof.status
                    why = f"the drive reports a fault ({st.error_text or st.errors or 'fault bit'})"
                    if stats.ticks == 0:  # in its first feedback: latched before this run
                        why += (" from before this run: clear it with `jointsense drive "
                                "clear-errors`")
                if why:
                    self.fault(why, axis=a)
                    break
        cmds, pairs = self.cmds, self._pairs
        if not self.faults:
            self.group.step(self.state, self.fbs, self._sp_of, cmds)
            for a, cmd in pairs:
                if not math.isfinite(cmd.iq_ref):
                    self.fault("the step's current command is not finite: safe stop", axis=a)
                    break
        if not self.faults:
            if sched is not None:
                sched.wait()
            sent: list[can.Message] = []
            for a, cmd in pairs:
                sent += a.client.send_setpoint(cmd.iq_ref)
                a.iq_sent = cmd.iq_ref
            if self._stale_s:
                self._answer_s += (self._wall() - self._t_complete - self._answer_s) / 64.0
            for a, cmd in pairs:  # logged, and telemetry sent, once every set point is out
                if self.k % a.telemetry_every == 0:
                    sent += a.client.send_telemetry(cmd)
            self._log_all(sent)
        else:
            for cmd in cmds:
                cmd.iq_ref = 0.0
                cmd.mode = FAULT
        self._take_truth()  # the last tick's truth, after this tick's set points
        for a, cmd in pairs:
            if cmd.collision and a.stats.first_collision_tick < 0:
                a.stats.first_collision_tick = self.k
                if stats.first_collision_tick < 0:
                    stats.first_collision_tick = self.k
        stats.ticks += 1
        if self.signals is not None:
            self.signals.tick(self.k, t, self.fbs, self.sps, cmds,
                              None if self.sps is not None else arm_values(self.state, self.sp))

    def drain(self, linger: float = 0.0) -> None:
        """Take the frames still queued (the last tick's truth) without stepping, until none
        has come for ``linger`` s (a HIL in another process may still be sending them), for
        at most ``DRAIN_MOST_S`` in all: a bus that never falls quiet (a HIL ticking on, a
        stranger's frames) does not hold up the run's end and its records."""
        end = time.monotonic() + DRAIN_MOST_S
        while (left := end - time.monotonic()) > 0.0:
            try:
                msg = self.bus.recv(timeout=min(linger, left))
            except can.CanOperationError:
                self.stats.undecodable += 1
                continue
            if msg is None:
                break
            self.on_frame(msg)
        self._take_truth()

    def close(self) -> None:
        """Flush and close every record (safe to call twice). A Ctrl-C or SIGTERM while they
        are written waits until they are complete, then stops the run (``stopped``)."""
        try:
            with interrupt.atomic():
                self._take_truth()
                if self.signals is not None:
                    self.signals.close()
                    self.signals = None
                if self.buslog is not None:
                    self._log_received()
                    self.buslog.close()
                    self.buslog = None
        except KeyboardInterrupt as exc:
            self.stopped = self.stopped or interrupt.stop_name(exc)


def arm_values(x: Any, sp: Any) -> tuple[float, ...]:
    """The arm's own signals of a tick, in ``ARM_COLS`` order."""
    return (sp.x, sp.y, *x.p, *x.p_ref, *x.f_hat, x.sigma_min, float(x.dls_active))

