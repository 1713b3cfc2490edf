"""The jointsense drive (``dbc/jointsense.dbc``): E2E-checked set points, feedback every tick,
a heartbeat and a freshness sync every 100 ticks, and a latching command watchdog."""

from __future__ import annotations

import math

import can

from drive.protocol import COUNTER_MASK, NodeProtocol
from hil.drives.base import Emulation
from hil.server import ENABLED, FAULT, FAULT_CHECKSUM, FAULT_COUNTER, FAULT_RANGE

REQ_NONE, REQ_ENABLE, REQ_DISABLE, REQ_CLEAR = 0, 1, 2, 3


class JointsenseDrive(Emulation):
    repeats_safely = True

    def __init__(self, hil) -> None:
        super().__init__(hil)
        self.proto = NodeProtocol(hil.node_id)
        ids = self.proto.ids
        self._id_ctrl, self._id_sp = ids["DriveControl"], ids["Setpoint"]
        self._id_fb, self._id_aux, self._id_hb = ids["Feedback"], ids["FeedbackAux"], ids[
            "Heartbeat"]
        self._id_sensor, self._id_sync = ids["SensorTorque"], ids["Sync"]
        self._sync_due = True  # a Sync leads every tick's frames until a set point is taken
        self._ctl_counter = -1  # the last DriveControl counter taken
        self._ctl_tick = -1  # the tick it was taken in
        self._ctl_seen = -1  # the freshness of the session's last request whose age checked
        self.tick0 = 0  # the tick the drive (re)started at: its counters count from there
        # the freshness it (re)started from: a restart moves it on to the next multiple of
        # 2^24 (AUTOSAR's trip counter, which a drive keeps in NVM), so no count repeats
        self.epoch = 0
        self.rejected = False  # a command was refused since the last feedback
        self._missed0 = 0  # status.missed when the host's session began (MissedCommands' zero)
        self._late_tick = -1  # the last tick whose set point came after it had ended

    @property
    def fresh(self) -> int:
        """This tick's freshness: the epoch, plus the ticks since the drive (re)started."""
        return self.at(self.hil.tick)

    def at(self, tick: int) -> int:
        """The freshness of ``tick`` (this start's)."""
        return self.epoch + tick - self.tick0

    def _send(self, fid: int, name: str, signals: dict, fresh: int | None = None,
              feedback: bool = True) -> None:
        signals["Checksum"] = 0
        self.hil.send(fid, self.proto.seal(name, self.proto.encode_saturated(name, signals),
                                           fresh), feedback=feedback)

    def fault_ids(self) -> dict:
        return {"feedback": [self._id_fb, self._id_aux, self._id_sensor], "setpoint": self._id_sp,
                "control": self._id_ctrl}

    def forge(self, tick: int) -> list[tuple[int, bytes]]:
        """Feedback + FeedbackAux for ``tick``, sealed, with the link 2 deg off."""
        s, enc = self.hil.sensors, self.proto.encode_saturated
        shift = math.radians(2.0)
        fresh = self.at(tick)
        counter = fresh & COUNTER_MASK
        fb = enc("Feedback", {"MotorAngle": s.motor_angle + shift * self.hil.plant.ratio,
                              "MotorSpeed": s.motor_speed, "Iq": s.iq, "Fault": 0,
                              "Rejected": 0, "Counter": counter, "Checksum": 0})
        aux = enc("FeedbackAux", {"LoadAngle": s.load_angle + shift,
                                  "PhaseCurrent": s.phase_current, "Counter": counter,
                                  "Checksum": 0})
        return [(self._id_fb, self.proto.seal("Feedback", fb, fresh)),
                (self._id_aux, self.proto.seal("FeedbackAux", aux, fresh))]

    def reset(self) -> None:
        self.epoch = ((self.fresh >> 24) + 1) << 24
        self.tick0 = self.hil.tick
        self._sync_due = True
        self._ctl_counter = self._ctl_seen = -1
        self.hil.status.heartbeat = 0

    def publish(self) -> bool:
        hil = self.hil
        s, st = hil.sensors, hil.status
        fresh = self.fresh
        counter = fresh & COUNTER_MASK
        if self._sync_due or hil.tick % 100 == 0:  # ahead of the frames it is the freshness of
            self.hil.send(self._id_sync, self.proto.sync(fresh), feedback=False)
        self._send(self._id_fb, "Feedback", {
            "MotorAngle": s.motor_angle, "MotorSpeed": s.motor_speed, "Iq": s.iq,
            "Fault": 1 if st.state == FAULT else 0, "Rejected": 1 if self.rejected else 0,
            "Counter": counter}, fresh)
        self.rejected = False
        if hil.params.link.load_encoder:
            self._send(self._id_aux, "FeedbackAux", {
                "LoadAngle": s.load_angle, "PhaseCurrent": s.phase_current, "Counter": counter},
                fresh)
        if hil.params.torque_sensor.present:
            self._send(self._id_sensor, "SensorTorque", {"Torque": s.sensor_torque,
                                                         "Counter": counter}, fresh)
        if hil.tick % 100 == 0:
            st.heartbeat = (st.heartbeat + 1) & COUNTER_MASK
            self._send(self._id_hb, "Heartbeat", {
                "State": st.state, "FaultBits": st.faults,
                "BusVoltage": hil.params.drive.bus_voltage, "Temperature": 35,
                "MissedCommands": (st.missed - self._missed0) & 0xFF, "Counter": st.heartbeat},
                fresh, feedback=False)
        return True

    def _refuse(self, bits: int = 0, control: bool = False) -> None:
        """Count a refused frame (``control``: a DriveControl) and flag it in the next
        feedback; an enabled stage also gets the fault bits."""
        st = self.hil.status
        st.bad_frames += 1
        if control:
            st.refused_control += 1
        st.missed += 1
        self.rejected = True
        if st.state == ENABLED:
            st.faults |= bits

    def _late(self, counter: int) -> bool:
        """A set point with ``counter`` may be the last tick's, late as a held-up
        controller's or bus's would be: that tick ended without one and none came late for
        it, so it is no replay. Its CRC decides."""
        hil, last = self.hil, self.hil.tick - 1
        return (last >= self.tick0 and counter == (self.fresh - 1) & COUNTER_MASK
                and hil.last_command_tick != last and self._late_tick != last)

    def _fresh_enough(self, seen: int | None) -> int | None:
        """``seen``, the count of the Feedback a DriveControl's host had taken, when it is of
        a tick at most a watchdog period ago and no older than the last such request taken;
        else None (a replay, or a frame sealed before any feedback)."""
        if seen is None or self.fresh - seen > self.hil.status.watchdog_ticks:
            return None
        return seen if seen >= max(self._ctl_seen, 0) else None

    def _new_host(self) -> bool:
        """A ``none`` request outside the counter window opens a new host's session when the
        stage drives no torque and no host frame was taken for a watchdog period (the last
        session has ended; within one, it is a replay)."""
        hil = self.hil
        quiet = hil.tick - max(self._ctl_tick, hil.last_command_tick)
        return not hil.u.torque_on and quiet >= hil.status.watchdog_ticks

    def handle(self, msg: can.Message) -> None:
        hil, st = self.hil, self.hil.status
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame:
            return
        if fid == self._id_ctrl:
            checked = self.proto.check_control(msg.data, self.fresh)
            if checked is None:
                self._refuse(FAULT_CHECKSUM, control=True)
                return
            sig, seen = checked
            seen = self._fresh_enough(seen)
            counter, req = int(sig["Counter"]), int(sig["Request"])
            opens = self._ctl_counter < 0  # the first host's session
            if not opens and not 1 <= ((counter - self._ctl_counter) & COUNTER_MASK) <= 3:
                if req == REQ_DISABLE:  # a stop is never refused (another host's estop)
                    hil.disable()
                    return
                if req != REQ_NONE or not self._new_host():
                    self._refuse(FAULT_COUNTER, control=True)  # a replayed or stale frame
                    return
                opens = True  # a new host's session counts from zero
            if req in (REQ_ENABLE, REQ_CLEAR) and seen is None:
                self._refuse(FAULT_COUNTER, control=True)  # replayed from another time
                return
            if opens:
                self._missed0 = st.missed
                self._sync_due = True
            self._ctl_counter, self._ctl_tick = counter, hil.tick
            st.started = True  # a lockstep HIL starts on the session's opening none
            if seen is not None:
                self._ctl_seen = seen
                if int(sig["WatchdogMs"]):
                    hil.set_watchdog_ms(int(sig["WatchdogMs"]))
            if req == REQ_ENABLE:
                hil.enable()
            elif req == REQ_DISABLE:
                hil.disable()
            elif req == REQ_CLEAR:
                hil.clear()
        elif fid == self._id_sp:
            counter = self.proto.counter("Setpoint", msg.data)
            if counter is None:
                self._refuse(FAULT_CHECKSUM)
                return
            late = counter != self.fresh & COUNTER_MASK
            if late and not self._late(counter):
                self._refuse(FAULT_COUNTER)  # a stale, replayed or early set point
                return
            # the CRC covers the tick's whole freshness: a replay from another tick fails it
            iq = self.proto.check_setpoint(msg.data, self.fresh - late)
            if iq is None:
                self._refuse(FAULT_CHECKSUM)
                return
            if late:
                self._late_tick = hil.tick - 1
                st.late += 1  # dropped: its tick is latched and counted missed
                return
            self._sync_due = False
            if abs(iq) > hil.params.motor.current_limit:
                self._refuse()
                hil.fault(FAULT_RANGE)  # refused and latched, never clamped into use
                return
            hil.set_current(iq)
