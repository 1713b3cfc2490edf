"""The HIL on a bus: it is the BLDC drive (state machine, command watchdog, current set
point) and the drivetrain. It owns the simulation clock, lockstep or real time.

``HilDrive`` is the profile-neutral drive around the ``Plant``; the frames of each protocol
are in ``hil/drives/`` (one emulation per drive profile, chosen by ``[drive] profile`` of the
plant parameters)."""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass

import can
import cantools

from drive.errors import BusError
from drive.protocol import database, saturating_encoder, truth_ids
from drive.schedule import TickScheduler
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
    missed: int = 0  # commands that missed their tick or were invalid
    bad_frames: int = 0
    heartbeat: int = 0
    started: bool = False  # a controller has said hello (lockstep start)
    fed: bool = False  # the watchdog was fed during this tick


class HilDrive:
    """One axis: drive emulation on ``bus`` around a ``Plant``."""

    def __init__(self, bus: can.BusABC, params: PlantParams, node_id: int = 1,
                 trace: bool = False) -> None:
        self.bus = bus
        self.params = params
        self.plant = Plant(params)
        self.node_id = node_id
        self.x = self.plant.initial_state()
        self.u = PlantInput()
        self.sensors = Sensors()
        self.status = DriveStatus()
        self.set_watchdog_ms(params.simulation.watchdog_ms)
        self.pending: float | None = None  # set point received for the current tick
        self.applied = 0.0  # set point acting during the current tick (transport delay)
        self.latching = True  # a watchdog expiry latches a fault (else: limp until fed)
        self.expects_command = True  # lockstep: this tick waits for a set point
        self.realtime = False  # the HIL ticks on the wall clock (drives that answer at once)
        self.trace: array | None = array("d") if trace else None
        self._sensed_tick = -1
        truth = truth_ids(node_id)
        self._id_truth, self._id_truth_state = truth["HilTruth"], truth["HilTruthState"]
        self.emulation = make_emulation(self)
        faults = params.faults
        self.injector = Injector(faults, params.simulation.loop_hz) if faults else None
        self.deaf = False  # the controller is gone (an injected kill): nothing more is heard
        self.torque_off_tick = -1  # first tick the stage was off after having been on
        self.last_command_tick = -1
        self.last_off_tick = -1  # the last tick the stage went off
        self._truth_msgs = (saturating_encoder(database().get_message_by_name("HilTruth")),
                            saturating_encoder(database().get_message_by_name("HilTruthState")))

    @property
    def tick(self) -> int:
        return self.x.tick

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

    def set_current(self, iq: float) -> None:
        """This tick's q-current set point (A); it also feeds the watchdog."""
        self.pending = iq
        self.status.fed = True
        self.last_command_tick = self.x.tick

    def sense(self) -> Sensors:
        """This tick's measurement (a re-sent tick repeats the same measurement)."""
        if self._sensed_tick != self.x.tick:
            self.plant.sense(self.x, self.sensors)
            if self.injector is not None:
                self.injector.sensors(self, self.sensors)
            self._sensed_tick = self.x.tick
        return self.sensors

    # -- the runner's interface ---------------------------------------------------------------
    def publish(self) -> None:
        """Send this tick's drive frames (the emulation's cyclic messages) and the truth."""
        self.sense()
        if self.injector is not None:
            self.injector.third_party(self)
        self.expects_command = self.emulation.publish()
        x = self.x
        tick = x.tick & 0xFF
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
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            except can.CanOperationError:
                self.status.bad_frames += 1

    def advance(self) -> None:
        """Run the watchdog, then integrate one tick with the set point of the previous tick."""
        st = self.status
        if self.injector is not None and not self.injector.drive(self):
            self.deaf = True
            self.pending = None
            st.fed = False
        if self.pending is None:
            st.missed += 1
        if st.fed:
            st.countdown = st.watchdog_ticks
        elif st.state == ENABLED and st.countdown > 0:
            st.countdown -= 1
            if st.countdown == 0:
                st.watchdog_trips += 1
                if self.latching:
                    self.fault(FAULT_WATCHDOG)
        st.fed = False
        u = self.u
        was_on = u.torque_on
        u.torque_on = st.state == ENABLED and st.countdown > 0
        if was_on and not u.torque_on:
            self.last_off_tick = self.x.tick
            if self.torque_off_tick < 0:
                self.torque_off_tick = self.x.tick
        u.iq_ref = self.applied if u.torque_on else 0.0
        self.plant.advance(self.x, u, self.trace)
        if self.pending is not None:
            self.applied = self.pending
        elif not u.torque_on:
            self.applied = 0.0
        self.pending = None

    def wait_for_controller(self, timeout: float) -> bool:
        """Lockstep start: wait until a controller has sent a frame to this drive."""
        deadline = time.monotonic() + timeout
        while not self.status.started:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            msg = self.recv(min(left, 0.1))
            if msg is not None:
                self.handle(msg)
        return True


def serve(hil: HilDrive, duration_s: float, realtime: bool = False,
          start_timeout: float = 30.0, resend_s: float = 0.25) -> dict:
    """Run the HIL as its own process until ``duration_s`` of simulated time.

    Lockstep: tick k+1 starts only once the set point for tick k has arrived (feedback is
    re-sent every ``resend_s`` in case a datagram was lost; with no set point for
    ``lockstep_timeout_s`` the controller is taken to be gone and the run ends with a
    BusError). Real time: ticks follow the wall clock and a late command is counted as missed
    while the last one is held."""
    sim = hil.params.simulation
    n_ticks = round(duration_s * sim.loop_hz)
    if not hil.wait_for_controller(start_timeout):
        raise BusError(f"no controller on the bus within {start_timeout:g} s")
    t0 = time.perf_counter()
    sched = TickScheduler(1.0 / sim.loop_hz)
    sched.start()
    for _ in range(n_ticks):
        hil.publish()
        if realtime:
            while hil.pending is None and (left := sched.remaining()) > 0:
                msg = hil.recv(left)
                if msg is not None:
                    hil.handle(msg)
            sched.wait()  # sleep, then spin to the deadline
        elif hil.expects_command:
            waited = 0.0
            while not hil.poll(resend_s):
                waited += resend_s
                if waited >= sim.lockstep_timeout_s:
                    raise BusError(f"no set point for {sim.lockstep_timeout_s:g} s at tick "
                                   f"{hil.tick}: the controller has stopped")
                hil.emulation.resend()
        else:
            while (msg := hil.recv(0.0)) is not None:
                hil.handle(msg)
        hil.advance()
    wall = time.perf_counter() - t0
    # the controller's last set point to the stage off (0 when it was off already)
    after = None
    if hil.last_command_tick >= 0 and not hil.u.torque_on:
        after = 1e3 * max(0, hil.last_off_tick - hil.last_command_tick) / sim.loop_hz
    out: dict = {"ticks": n_ticks, "missed": hil.status.missed, "wall_s": wall,
                 "watchdog_trips": hil.status.watchdog_trips,
                 "watchdog_tripped": hil.status.watchdog_trips > 0,
                 "bad_frames": hil.status.bad_frames, "torque_off_after_last_command_ms": after}
    if realtime:
        out["timing"] = sched.stats()
    return out
