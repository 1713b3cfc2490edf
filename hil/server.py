"""The HIL on a bus: it is the BLDC drive (state machine, command watchdog, current set
point) and the drivetrain. It owns the simulation clock, lockstep or real time."""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass

import can

from drive.errors import BusError
from drive.protocol import NodeProtocol
from hil.params import PlantParams
from hil.plant import Plant, PlantInput, Sensors

DISABLED, ENABLED, FAULT = 0, 1, 2
FAULT_WATCHDOG, FAULT_CHECKSUM = 0x1, 0x2
REQ_ENABLE, REQ_DISABLE, REQ_CLEAR = 1, 2, 3


@dataclass(slots=True)
class DriveStatus:
    """The emulated drive's own state (moteus-style status)."""

    state: int = DISABLED
    faults: int = 0
    watchdog_ticks: int = 20  # configured timeout in ticks
    countdown: int = 20  # ticks left before the watchdog trips
    missed: int = 0  # commands that missed their tick or were invalid
    bad_frames: int = 0
    heartbeat: int = 0
    started: bool = False  # a controller has said hello (lockstep start)


class HilDrive:
    """One axis: drive emulation on ``bus`` around a ``Plant``."""

    def __init__(self, bus: can.BusABC, params: PlantParams, node_id: int = 1,
                 trace: bool = False) -> None:
        self.bus = bus
        self.params = params
        self.plant = Plant(params)
        self.proto = NodeProtocol(node_id)
        self.x = self.plant.initial_state()
        self.u = PlantInput()
        self.sensors = Sensors()
        self.status = DriveStatus()
        wd = max(1, round(params.simulation.watchdog_ms * params.simulation.loop_hz / 1000.0))
        self.status.watchdog_ticks = self.status.countdown = wd
        self.pending: float | None = None  # set point received for the current tick
        self.applied = 0.0  # set point acting during the current tick (transport delay)
        self.trace: array | None = array("d") if trace else None
        self._sensed_tick = -1
        ids = self.proto.ids
        self._id_ctrl, self._id_sp = ids["DriveControl"], ids["Setpoint"]
        self._ids = ids

    @property
    def tick(self) -> int:
        return self.x.tick

    def _send(self, name: str, signals: dict[str, float | int]) -> None:
        data = self.proto.encode_saturated(name, signals)
        self.bus.send(can.Message(arbitration_id=self._ids[name], data=data,
                                  is_extended_id=False, is_rx=False))

    def publish(self) -> None:
        """Send this tick's feedback (and aux, truth, heartbeat)."""
        s, x, st = self.sensors, self.x, self.status
        if self._sensed_tick != x.tick:  # a re-sent tick repeats the same measurement
            self.plant.sense(x, s)
            self._sensed_tick = x.tick
        tick = x.tick & 0xFF
        self._send("Feedback", {"MotorAngle": s.motor_angle, "MotorSpeed": s.motor_speed,
                                "Iq": s.iq, "Fault": 1 if st.state == FAULT else 0,
                                "Tick": tick})
        if self.params.link.load_encoder:
            self._send("FeedbackAux", {"LoadAngle": s.load_angle,
                                       "PhaseCurrent": s.phase_current, "Tick": tick})
        if self.params.torque_sensor.present:
            self._send("SensorTorque", {"Torque": s.sensor_torque, "Tick": tick})
        self._send("HilTruth", {"ExternalTorque": x.tau_d, "ExternalTorquePeak": x.tau_d_peak,
                                "ContactForce": x.force_peak,
                                "ContactActive": 1 if x.contact else 0, "Tick": tick})
        self._send("HilTruthState", {"LoadAngle": x.th_l,
                                     "MotorTorque": self.params.motor.kt * x.iq, "Tick": tick})
        if x.tick % 100 == 0:
            st.heartbeat = (st.heartbeat + 1) & 0xFF
            self._send("Heartbeat", {"State": st.state, "FaultBits": st.faults,
                                     "BusVoltage": 24.0, "Temperature": 35,
                                     "MissedCommands": st.missed & 0xFFFF,
                                     "Counter": st.heartbeat})

    def handle(self, msg: can.Message) -> None:
        """Apply one received frame (control or set point); everything else is ignored."""
        st = self.status
        fid = msg.arbitration_id
        if fid == self._id_ctrl:
            sig = self.proto.decode("DriveControl", msg.data)
            st.started = True
            req = int(sig["Request"])
            if int(sig["WatchdogMs"]):
                wd = round(int(sig["WatchdogMs"]) * self.params.simulation.loop_hz / 1000.0)
                st.watchdog_ticks = max(1, wd)
            if req == REQ_ENABLE and st.state == DISABLED:
                st.state, st.countdown = ENABLED, st.watchdog_ticks
            elif req == REQ_DISABLE and st.state == ENABLED:
                st.state = DISABLED
            elif req == REQ_CLEAR:  # lifts a latched fault and clears the fault bits
                st.faults = 0
                if st.state == FAULT:
                    st.state = DISABLED
        elif fid == self._id_sp:
            checked = self.proto.check_setpoint(msg.data)
            if checked is None:
                st.bad_frames += 1
                st.faults |= FAULT_CHECKSUM if st.state == ENABLED else 0
                return
            iq, counter = checked
            if counter == (self.x.tick & 0xFF):
                self.pending = iq

    def poll(self, timeout: float) -> bool:
        """Receive frames until this tick's set point has arrived or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        while self.pending is None:
            left = deadline - time.monotonic()
            msg = self.bus.recv(timeout=max(0.0, left))
            if msg is None:
                return False
            self.handle(msg)
        return True

    def advance(self) -> None:
        """Run the watchdog, then integrate one tick with the set point of the previous tick."""
        st = self.status
        if self.pending is None:
            st.missed += 1
            if st.state == ENABLED:
                st.countdown -= 1
                if st.countdown <= 0:
                    st.state = FAULT
                    st.faults |= FAULT_WATCHDOG
        else:
            st.countdown = st.watchdog_ticks
        u = self.u
        u.torque_on = st.state == ENABLED
        u.iq_ref = self.applied if u.torque_on else 0.0
        self.plant.advance(self.x, u, self.trace)
        if self.pending is not None:
            self.applied = self.pending
        elif st.state != ENABLED:
            self.applied = 0.0
        self.pending = None

    def wait_for_controller(self, timeout: float) -> bool:
        """Lockstep start: wait until a controller has sent a DriveControl frame."""
        deadline = time.monotonic() + timeout
        while not self.status.started:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            msg = self.bus.recv(timeout=min(left, 0.1))
            if msg is not None:
                self.handle(msg)
        return True


def serve(hil: HilDrive, duration_s: float, realtime: bool = False,
          start_timeout: float = 30.0, resend_s: float = 0.02) -> dict[str, float]:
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
    period = 1.0 / sim.loop_hz
    for k in range(n_ticks):
        hil.publish()
        if realtime:
            deadline = t0 + (k + 1) * period
            while hil.pending is None and time.perf_counter() < deadline:
                msg = hil.bus.recv(timeout=max(0.0, deadline - time.perf_counter()))
                if msg is not None:
                    hil.handle(msg)
            spare = deadline - time.perf_counter() - 2e-4
            if spare > 0:
                time.sleep(spare)
            while time.perf_counter() < deadline:  # the last 0.2 ms by spinning
                pass
        else:
            waited = 0.0
            while not hil.poll(resend_s):
                waited += resend_s
                if waited >= sim.lockstep_timeout_s:
                    raise BusError(f"no set point for {sim.lockstep_timeout_s:g} s at tick "
                                   f"{hil.tick}: the controller has stopped")
                hil.publish()
        hil.advance()
    wall = time.perf_counter() - t0
    return {"ticks": n_ticks, "missed": hil.status.missed, "wall_s": wall}
