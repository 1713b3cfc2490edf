"""The jointsense drive (``dbc/jointsense.dbc``): E2E-checked set points, feedback every tick,
a heartbeat every 100 ticks, and a latching command watchdog."""

from __future__ import annotations

import can

from drive.errors import ProtocolError
from drive.protocol import NodeProtocol
from hil.drives.base import Emulation
from hil.server import ENABLED, FAULT, FAULT_CHECKSUM

REQ_ENABLE, REQ_DISABLE, REQ_CLEAR = 1, 2, 3


class JointsenseDrive(Emulation):
    def __init__(self, hil) -> None:
        super().__init__(hil)
        self.proto = NodeProtocol(hil.node_id)
        ids = self.proto.ids
        self._id_ctrl, self._id_sp = ids["DriveControl"], ids["Setpoint"]
        self._id_fb, self._id_aux, self._id_hb = ids["Feedback"], ids["FeedbackAux"], ids[
            "Heartbeat"]

    def publish(self) -> bool:
        hil, enc = self.hil, self.proto.encode_saturated
        s, x, st = hil.sensors, hil.x, hil.status
        tick = x.tick & 0xFF
        hil.send(self._id_fb, enc("Feedback", {
            "MotorAngle": s.motor_angle, "MotorSpeed": s.motor_speed, "Iq": s.iq,
            "Fault": 1 if st.state == FAULT else 0, "Tick": tick}))
        if hil.params.link.load_encoder:
            hil.send(self._id_aux, enc("FeedbackAux", {
                "LoadAngle": s.load_angle, "PhaseCurrent": s.phase_current, "Tick": tick}))
        if x.tick % 100 == 0:
            st.heartbeat = (st.heartbeat + 1) & 0xFF
            hil.send(self._id_hb, enc("Heartbeat", {
                "State": st.state, "FaultBits": st.faults,
                "BusVoltage": hil.params.drive.bus_voltage, "Temperature": 35,
                "MissedCommands": st.missed & 0xFFFF, "Counter": st.heartbeat}))
        return True

    def resend(self) -> None:
        self.publish()

    def handle(self, msg: can.Message) -> None:
        hil, st = self.hil, self.hil.status
        fid = msg.arbitration_id
        if fid == self._id_ctrl:
            try:
                sig = self.proto.decode("DriveControl", msg.data)
            except ProtocolError:
                st.bad_frames += 1
                return
            st.started = True
            req = int(sig["Request"])
            if int(sig["WatchdogMs"]):
                hil.set_watchdog_ms(int(sig["WatchdogMs"]))
            if req == REQ_ENABLE:
                hil.enable()
            elif req == REQ_DISABLE:
                hil.disable()
            elif req == REQ_CLEAR:
                hil.clear()
        elif fid == self._id_sp:
            checked = self.proto.check_setpoint(msg.data)
            if checked is None:
                st.bad_frames += 1
                st.faults |= FAULT_CHECKSUM if st.state == ENABLED else 0
                return
            iq, counter = checked
            if counter == (hil.x.tick & 0xFF):
                hil.set_current(iq)
