"""The HIL on a bus: it is the BLDC drive (state machine, command watchdog, current set
point) and the drivetrain. It owns the simulation clock, lockstep or real time.

``HilDrive`` is the profile-neutral drive around the ``Plant``; the frames of each protocol
are in ``hil/drives/`` (one emulation per drive profile, chosen by ``[drive] profile`` of the
plant parameters)."""

from __future__ import annotations

import itertools
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can
import cantools

from drive.bus import LOCKSTEP_SPIN_S, receive, set_spin
from drive.errors import BusError, ConfigError
from drive.interrupt import stop_name
from drive.protocol import database, saturating_encoder, truth_ids
from drive.schedule import WARMUP_TICKS, TickScheduler, collector_paused
from hil.drives import make_emulation
from hil.faults import Injector
from hil.params import PlantParams
from hil.plant import Plant, PlantInput, Sensors

DISABLED, ENABLED, FAULT = 0, 1, 2
FAULT_WATCHDOG, FAULT_CHECKSUM, FAULT_OVERCURRENT = 0x1, 0x2, 0x4
FAULT_COUNTER, FAULT_RANGE = 0x20, 0x40
FAULT_RESET, FAULT_ESTOP = 0x80, 0x100


@dataclass(slots=True)
class DriveStatus:
    """The emulated drive's own state (moteus-style status)."""

    state: int = DISABLED
    faults: int = 0
    watchdog_ticks: int = 20  # configured timeout in ticks
    countdown: int = 20  # ticks left before the watchdog trips
    watchdog_trips: int = 0
    missed: int = 0  # commands that missed their enabled tick or were invalid
    uncommanded: int = 0  # enabled ticks that ended without a valid command of their own
    commanded: int = 0  # enabled ticks that ended with one
    bad_frames: int = 0
    late: int = 0  # set points that came after their tick had ended (dropped, not refused)
    refused_control: int = 0  # control frames refused (checksum, or a counter out of order)
    heartbeat: int = 0
    started: bool = False  # a controller has said hello (lockstep start)
    fed: bool = False  # the watchdog was fed during this tick


class ControllerLost(BusError):
    """A lockstep HIL's controller stopped answering (no set point for the lockstep timeout)."""


class HilDrive:
    """One axis: drive emulation on ``bus`` around a ``Plant``, or around ``plant``, one
    joint's view of a coupled plant (``initial_state``, ``sense``, ``advance``)."""

    def __init__(self, bus: can.BusABC, params: PlantParams, node_id: int = 1,
                 trace: bool = False, plant: Any = None) -> None:
        self.bus = bus
        self.params = params
        self.plant = plant if plant is not None else Plant(params)
        self.node_id = node_id
        self.x = self.plant.initial_state()
        self.tick = self.x.tick  # the drive's tick: its feedback is out, its set point due
        self.u = PlantInput()
        self.sensors = Sensors()
        self.status = DriveStatus()
        self.set_watchdog_ms(params.simulation.watchdog_ms)
        self.pending: float | None = None  # set point received for the current tick
        self.applied = 0.0  # set point acting during the current tick (transport delay)
        self.latching = True  # a watchdog expiry latches a fault (else: limp until fed)
        self.expects_command = True  # lockstep: this tick waits for a set point
        self.enabled_at_feedback = False  # the stage was on when this tick's feedback went out
        self.realtime = False  # the HIL ticks on the wall clock (drives that answer at once)
        self.trace: array | None = array("d") if trace else None
        self._sensed_tick = -1
        truth = truth_ids(node_id)
        self._id_truth, self._id_truth_state = truth["HilTruth"], truth["HilTruthState"]
        self.emulation = make_emulation(self)
        faults = tuple(f for f in params.faults if f.node in (0, node_id))
        self.injector = Injector(faults, params.simulation.loop_hz) if faults else None
        self.deaf = False  # the controller is gone (an injected kill): nothing more is heard
        self.torque_off_tick = -1  # first tick the stage was off after having been on
        self.last_command_tick = -1
        self.last_off_tick = -1  # the last tick the stage went off
        self._truth_msgs = (saturating_encoder(database().get_message_by_name("HilTruth")),
                            saturating_encoder(database().get_message_by_name("HilTruthState")))

    # -- what the emulations call -------------------------------------------------------------
    def set_watchdog_ms(self, ms: float) -> None:
        st = self.status
        st.watchdog_ticks = st.countdown = max(
            1, round(ms * self.params.simulation.loop_hz / 1000.0))

    def send(self, fid: int, data: bytes, feedback: bool = True) -> None:
        """Send one of the drive's frames (through the fault injector, when there is one)."""
        if self.injector is None:
            self._send(fid, data)
            return
        for fid2, data2 in self.injector.outgoing(self, fid, data, feedback):
            self._send(fid2, data2)

    def _send(self, fid: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False,
                                  is_rx=False))

    def reset(self) -> None:
        """The drive reboots: disabled, with the reset bit, its counters from zero."""
        st = self.status
        st.state = DISABLED
        st.faults |= FAULT_RESET
        self.pending = None
        self.applied = 0.0
        self.emulation.reset()

    def enable(self) -> bool:
        """Power the stage; refused (False) while a fault is latched."""
        st = self.status
        if st.state == DISABLED:
            st.state, st.countdown = ENABLED, st.watchdog_ticks
        return st.state == ENABLED

    def disable(self) -> None:
        if self.status.state == ENABLED:
            self.status.state = DISABLED

    def clear(self) -> None:
        """Lift a latched fault and clear the fault bits."""
        st = self.status
        st.faults = 0
        if st.state == FAULT:
            st.state = DISABLED

    def fault(self, bits: int) -> None:
        """Latch a fault: torque off until cleared."""
        self.status.state = FAULT
        self.status.faults |= bits

    def feed_watchdog(self) -> None:
        self.status.fed = True

    def _expire(self) -> None:
        """The command watchdog expires: counted, and a latched fault on a latching drive
        (else it goes limp until fed)."""
        self.status.watchdog_trips += 1
        if self.latching:
            self.fault(FAULT_WATCHDOG)

    def trip_watchdog(self) -> None:
        """The watchdog's expiry now (a lockstep controller that is gone: the period passes
        on the wall clock, no tick does): torque off from this tick."""
        self.status.countdown = 0
        self._expire()
        if self.u.torque_on:
            self.u.torque_on = False
            self.last_off_tick = self.tick
            if self.torque_off_tick < 0:
                self.torque_off_tick = self.tick

    def set_current(self, iq: float) -> None:
        """This tick's q-current set point (A); it also feeds the watchdog."""
        self.pending = iq
        self.status.fed = True
        self.last_command_tick = self.tick

    def sense(self) -> Sensors:
        """This tick's measurement (a re-sent tick repeats the same measurement)."""
        if self._sensed_tick != self.tick:
            self.plant.sense(self.x, self.sensors)
            if self.injector is not None:
                self.injector.sensors(self, self.sensors)
            self._sensed_tick = self.tick
        return self.sensors

    # -- the runner's interface ---------------------------------------------------------------
    def publish(self) -> None:
        """Send this tick's drive frames (the emulation's cyclic messages) and the truth."""
        self.publish_feedback()
        self.publish_truth()

    def publish_feedback(self) -> None:
        """This tick's drive frames (the emulation's cyclic messages)."""
        self.sense()
        if self.injector is not None:
            self.injector.third_party(self)
        self.enabled_at_feedback = self.status.state == ENABLED
        self.expects_command = self.emulation.publish()

    def publish_truth(self) -> None:
        """This tick's ground truth (HilTruth, HilTruthState)."""
        x = self.x
        tick = self.tick & 0xFF
        truth, state = self._truth_msgs
        self._send(self._id_truth, truth({
            "ExternalTorque": x.tau_d, "ExternalTorquePeak": x.tau_d_peak,
            "ContactForce": x.force_peak, "ContactActive": 1 if x.contact else 0, "Tick": tick}))
        self._send(self._id_truth_state, state({
            "LoadAngle": x.th_l, "MotorTorque": self.params.motor.kt * x.iq, "Tick": tick}))

    def handle(self, msg: can.Message) -> None:
        """Apply one received frame; frames not for this drive are ignored. No content of a
        frame raises: what the emulation cannot take is counted."""
        if self.deaf:
            return
        try:
            self.emulation.handle(msg)
        except (ValueError, KeyError, IndexError, cantools.database.DecodeError):
            self.status.bad_frames += 1

    def poll(self, timeout: float) -> bool:
        """Receive frames until this tick's set point has arrived or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        while self.pending is None:
            msg = self.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return False
            self.handle(msg)
        return True

    def recv(self, timeout: float) -> can.Message | None:
        """One frame; a datagram the interface cannot unpack is counted, never raised."""
        msg, bad = receive(self.bus, timeout)
        self.status.bad_frames += bad
        return msg

    def advance(self) -> None:
        """End the tick: integrate it, then take its set point (``integrate``, ``latch``)."""
        self.integrate()
        self.latch()

    def integrate(self) -> None:
        """Integrate this tick with what acts in it: the previous tick's set point, the stage
        as the previous tick left it. It does not wait for this tick's frames, so a real-time
        HIL runs it while the controller steps."""
        self.plant.advance(self.x, self.u, self.trace)

    def latch(self) -> None:
        """This tick's frames are in: run the watchdog, and set what acts during the next
        tick (a set point, a disable or an expiry takes effect at the next tick, as a drive's
        next PWM period)."""
        st = self.status
        if self.injector is not None and not self.injector.drive(self):
            self.deaf = True
            self.pending = None
            st.fed = False
        if st.state == ENABLED:  # a disabled stage expects no set point
            if self.pending is not None:
                st.commanded += 1
            # a tick enabled after its feedback went out (an enable with no set point, as
            # `drive enable` sends) expects none: that feedback was a disabled drive's
            elif self.enabled_at_feedback:
                st.missed += 1
                st.uncommanded += 1
        # the countdown: ticks the stage may still run; a set point of tick c keeps it on
        # through tick c + W - 1 (off at c + W, W ms after it came)
        expired = False
        if st.fed:
            st.countdown = st.watchdog_ticks - 1
            expired = st.countdown == 0
        elif st.state == ENABLED and st.countdown > 0:
            st.countdown -= 1
            expired = st.countdown == 0
        if expired and st.state == ENABLED:
            self._expire()
        st.fed = False
        self.tick += 1
        u = self.u
        was_on = u.torque_on
        u.torque_on = st.state == ENABLED and st.countdown > 0
        if was_on and not u.torque_on:
            self.last_off_tick = self.tick
            if self.torque_off_tick < 0:
                self.torque_off_tick = self.tick
        if self.pending is not None:
            self.applied = self.pending
        elif not u.torque_on:
            self.applied = 0.0
        self.pending = None
        u.iq_ref = self.applied if u.torque_on else 0.0


class HilGroup:
    """N drives on one bus, served as one HIL: one receive path hands each frame to every
    drive (each keeps its own state machine, watchdog and counters). ``coupled`` runs once
    every drive has integrated (a coupled plant whose joint views only store their input);
    without it each drive's plant integrates on its own. The runners' interface of
    ``HilDrive``: publish, poll, advance (integrate, latch), expects_command; ``truth`` gives
    the coupled plant's own truth (an arm's external force) to an in-process recorder."""

    def __init__(self, bus: can.BusABC, drives: Sequence[HilDrive],
                 coupled: Callable[[], None] | None = None,
                 truth: Callable[[], dict[str, float]] | None = None) -> None:
        nodes = [d.node_id for d in drives]
        if not drives or len(set(nodes)) != len(nodes):
            raise ConfigError(f"a HIL serves distinct drive nodes, got {nodes}")
        self.bus = bus
        self.drives = tuple(drives)
        self.coupled = coupled
        self.truth = truth  # the coupled plant's own truth of the last tick (in-process records)
        self.params = drives[0].params
        self.bad_datagrams = 0  # what the interface could not unpack (no drive's)

    @property
    def tick(self) -> int:
        return self.drives[0].tick

    @property
    def expects_command(self) -> bool:
        return any(d.expects_command for d in self.drives)

    @property
    def trace(self) -> tuple[array | None, ...]:
        return tuple(d.trace for d in self.drives)

    @property
    def missed(self) -> int:
        return sum(d.status.missed for d in self.drives)

    @property
    def watchdog_trips(self) -> int:
        return sum(d.status.watchdog_trips for d in self.drives)

    def set_realtime(self, on: bool) -> None:
        for d in self.drives:
            d.realtime = on

    def publish(self) -> None:
        """Every drive's frames, then every drive's truth (the controller's tick is complete
        once the last drive's feedback is in: truth does not delay it)."""
        for d in self.drives:
            d.publish_feedback()
        for d in self.drives:
            d.publish_truth()

    def handle(self, msg: can.Message) -> None:
        for d in self.drives:
            d.handle(msg)

    def recv(self, timeout: float) -> can.Message | None:
        """One frame; a datagram the interface cannot unpack is counted, never raised."""
        msg, bad = receive(self.bus, timeout)
        self.bad_datagrams += bad
        return msg

    @property
    def refused(self) -> int:
        """Frames the drives could not take so far (refused or undecodable)."""
        return sum(d.status.bad_frames for d in self.drives) + self.bad_datagrams

    @property
    def enabled(self) -> bool:
        """Some drive's stage is enabled (it expects set points)."""
        return any(d.status.state == ENABLED for d in self.drives)

    def commanded(self, every: bool = False) -> bool:
        """True once this tick's set point has arrived at every drive waiting for one (at
        every drive, with ``every``)."""
        return all(d.pending is not None for d in self.drives if every or d.expects_command)

    def poll(self, timeout: float) -> bool:
        """Receive frames until every waiting drive has this tick's set point, or ``timeout``."""
        deadline = time.monotonic() + timeout
        while not self.commanded():
            msg = self.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return False
            self.handle(msg)
        return True

    def resend(self) -> None:
        for d in self.drives:
            d.emulation.resend()

    def advance(self) -> None:
        self.integrate()
        self.latch()

    def integrate(self) -> None:
        for d in self.drives:
            d.integrate()
        if self.coupled is not None:
            self.coupled()

    def latch(self) -> None:
        for d in self.drives:
            d.latch()

    @property
    def started(self) -> bool:
        """A controller has said hello to every drive."""
        return all(d.status.started for d in self.drives)

    def await_controller(self) -> None:
        """The session has ended: every drive waits for the next controller's hello."""
        for d in self.drives:
            d.status.started = False

    def wait_for_controller(self, timeout: float) -> bool:
        """Lockstep start: wait until a controller has sent a frame to every drive."""
        deadline = time.monotonic() + timeout
        while not self.started:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            msg = self.recv(min(left, 0.1))
            if msg is not None:
                self.handle(msg)
        return True


def arm_group(bus: can.BusABC, params: Any, nodes: Sequence[int],
              trace: bool = False) -> HilGroup:
    """The HIL of an arm (``hil.arm.ArmParams``): one drive per joint around the arm's joint
    views on node ``nodes[j]``, the arm integrated once every drive has integrated."""
    from hil.arm import ArmPlant

    arm = ArmPlant(params)
    state = arm.initial_state()
    drives = [HilDrive(bus, params.joints[j], node, trace=trace, plant=view)
              for j, (node, view) in enumerate(zip(nodes, arm.views(state), strict=True))]
    return HilGroup(bus, drives, coupled=lambda: arm.advance_stored(state),
                    truth=lambda: {"true_fx": state.f_ext[0], "true_fy": state.f_ext[1]})


def serve(hil: HilDrive | HilGroup, duration_s: float | None, realtime: bool = False,
          start_timeout: float = 30.0, resend_s: float = 0.25) -> dict:
    """Run the HIL (one drive or a group) as its own process until ``duration_s`` of
    simulated time (None: until SIGINT or SIGTERM, as a powered drive runs).

    Lockstep: tick k+1 starts only once the set point for tick k has arrived (feedback is
    re-sent every ``resend_s`` in case a datagram was lost; with no set point for
    ``lockstep_timeout_s`` while a stage is enabled the controller is taken to be gone: every
    enabled drive's watchdog trips and the run ends, ``stopped`` "watchdog"). Once a session
    has enabled a stage, a tick with every stage off and no set point within ``resend_s``
    ends that session: the HIL ticks on the wall
    clock, as a powered drive with no host does, until a new controller has said hello to
    every drive, and is lockstep again from the next tick. Real time: after
    ``WARMUP_TICKS`` lockstep ticks, or from the first one that has a stage on and no set
    point within ``resend_s`` (a host with no loop), ticks follow the wall clock, and a late
    command is counted as missed while the last one is held. A lockstep tick polls for its
    set point before it sleeps (``drive.bus.set_spin``); a wall-clock tick does not."""
    group = hil if isinstance(hil, HilGroup) else HilGroup(hil.bus, [hil])
    sim = group.params.simulation
    n_ticks = None if duration_s is None else round(duration_s * sim.loop_hz)
    stopped = lost = ""
    with collector_paused():  # its collection before the first frame, not after the hello
        try:
            came = group.wait_for_controller(start_timeout)
        except KeyboardInterrupt as exc:  # stopped before any controller: zero counters
            came, stopped = True, stop_name(exc)
        if not came:
            raise BusError(f"no controller on the bus within {start_timeout:g} s")
        t0 = time.perf_counter()
        sched = TickScheduler(1.0 / sim.loop_hz, slip=True)  # the drive's clock
        sched.start()
        warm = (WARMUP_TICKS if n_ticks is None else min(WARMUP_TICKS, n_ticks)) \
            if realtime else 0
        held: list[can.Message] = []
        served = idle = False  # lockstep: a session has enabled a stage; it has ended
        wall_ticks = 0
        spinning = None
        ticks = 0
        try:
            for k in (() if stopped else range(n_ticks) if n_ticks is not None
                      else itertools.count()):
                ticks = k  # the ticks done before this one
                lockstep = not idle and not (realtime and k >= warm)
                if lockstep is not spinning:
                    set_spin(group.bus, LOCKSTEP_SPIN_S if lockstep else 0.0)
                    spinning = lockstep
                group.publish()
                if realtime and k < warm and group.expects_command and \
                        not group.poll(resend_s):
                    # a host that sends no set points (a one-shot ``jointsense drive``) has
                    # no loop to warm up: the wall clock from this tick on, as a drive's
                    warm = k
                    sched.start()
                if realtime and k >= warm:  # real time starts after the warm-up's lockstep ticks
                    _realtime_tick(group, sched, held)
                    continue
                if idle:  # no session: the ticks of a powered drive, until a new hello
                    _realtime_tick(group, sched, held)
                    wall_ticks += 1
                    idle = not group.started  # lockstep again from the next tick
                    continue
                for msg in held:  # what the last wall-clock tick held past its deadline
                    group.handle(msg)
                held.clear()
                idle = not _lockstep_tick(group, sim.lockstep_timeout_s, resend_s, served)
                served = served or group.enabled
                if idle:
                    group.await_controller()
                    sched.start()
                if k == warm - 1:
                    sched.start()
            else:
                ticks = 0 if stopped else n_ticks or 0
        except KeyboardInterrupt as exc:  # SIGINT or SIGTERM: the counters so far still count
            stopped = stop_name(exc)
        except ControllerLost as exc:  # what a drive's watchdog does once its period passes
            stopped, lost = "watchdog", str(exc)
            for d in group.drives:
                if d.status.state == ENABLED:
                    d.trip_watchdog()
        wall = time.perf_counter() - t0
    per = {d.node_id: _drive_stats(d) for d in group.drives}
    out: dict = {"ticks": ticks, "missed": sum(p["missed"] for p in per.values()),
                 "late_setpoints": sum(p["late_setpoints"] for p in per.values()),
                 "refused_control": sum(p["refused_control"] for p in per.values()),
                 "uncommanded": max(p["uncommanded"] for p in per.values()),
                 "commanded": min(p["commanded"] for p in per.values()),
                 "wall_s": wall,
                 "watchdog_trips": sum(p["watchdog_trips"] for p in per.values()),
                 "watchdog_tripped": any(p["watchdog_tripped"] for p in per.values()),
                 "bad_frames": sum(p["bad_frames"] for p in per.values()) + group.bad_datagrams,
                 "torque_off_after_last_command_ms": max(
                     (p["torque_off_after_last_command_ms"] for p in per.values()
                      if p["torque_off_after_last_command_ms"] is not None), default=None)}
    if len(per) > 1:
        out["nodes"] = {str(n): p for n, p in per.items()}
    if realtime:
        out["timing"] = sched.stats()
    else:
        out["wall_clock_ticks"] = wall_ticks  # after a session ended, until the next
    if stopped:
        out["stopped"] = stopped
    if lost:
        out["controller_lost"] = lost
    return out


def _realtime_tick(group: HilGroup, sched: TickScheduler, held: list[can.Message]) -> None:
    """The rest of a tick on the wall clock, once its feedback is out: integrate while the
    controller steps (it needs no frame of this tick), take the frames held from the last
    tick and then the set points until the deadline, latch, and sleep to the deadline."""
    group.integrate()
    for msg in held:  # what came after the last tick's deadline: this tick's
        group.handle(msg)
    held.clear()
    while not group.commanded(every=True) and (left := sched.remaining()) > 0:
        msg = group.recv(left)
        if msg is not None:
            group.handle(msg)
    if group.enabled and not group.commanded(every=True):
        _mailbox(group, time.time() + sched.remaining(), held)
    group.latch()
    sched.wait()  # sleep, then spin to the deadline


def _lockstep_tick(group: HilGroup, timeout_s: float, resend_s: float,
                   served: bool = False) -> bool:
    """The rest of a lockstep tick, once its feedback is out: integrate while the controller
    steps, wait for the set point (feedback re-sent every ``resend_s``; none for
    ``timeout_s`` is a BusError), then latch. A refused frame and then no set point within
    ``resend_s`` ends the tick without one: the controller answers each feedback once, so
    that was its answer, and it waits for the next feedback (which flags the refusal). After
    a ``served`` session, no set point within ``resend_s`` with every stage off ends the
    session: the tick latches without one and False is returned."""
    group.integrate()
    if group.expects_command:
        waited, refused = 0.0, group.refused
        while not group.poll(resend_s):
            if served and not group.enabled:
                group.latch()
                return False
            if group.refused > refused:
                break
            waited += resend_s
            if waited >= timeout_s:
                raise ControllerLost(f"no set point for {timeout_s:g} s at tick {group.tick}: "
                                     "the controller has stopped")
            group.resend()
    else:
        while (msg := group.recv(0.0)) is not None:
            group.handle(msg)
    group.latch()
    return True


def _mailbox(group: HilGroup, due: float, held: list[can.Message]) -> None:
    """This process was held up past the tick's deadline (wall time ``due``): the frames
    queued that arrived before it are the tick's, as a drive's mailbox has them at its period
    however late its firmware reads them. The first that came after it goes to ``held``."""
    while (msg := group.recv(0.0)) is not None:
        if not msg.timestamp <= due < msg.timestamp + 1.0:  # later, or not this host's clock
            held.append(msg)
            return
        group.handle(msg)
        if group.commanded(every=True):
            return


def _drive_stats(d: HilDrive) -> dict:
    """One drive's counters at the end of a served run."""
    # the controller's last set point to the stage off (None while the stage is on)
    after = None
    if d.last_command_tick >= 0 and not d.u.torque_on:
        after = 1e3 * max(0, d.last_off_tick - d.last_command_tick) / d.params.simulation.loop_hz
    return {"missed": d.status.missed, "late_setpoints": d.status.late,
            "refused_control": d.status.refused_control,
            "uncommanded": d.status.uncommanded,
            "commanded": d.status.commanded,
            "watchdog_trips": d.status.watchdog_trips,
            "watchdog_tripped": d.status.watchdog_trips > 0, "bad_frames": d.status.bad_frames,
            "torque_off_after_last_command_ms": after, "torque_off_tick": d.torque_off_tick,
            "last_command_tick": d.last_command_tick}
