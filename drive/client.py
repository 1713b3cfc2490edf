"""Host-side client of one drive: decodes feedback, sends control, set points and telemetry.

It listens only to its drive's Heartbeat, Feedback and FeedbackAux IDs: the HIL's
ground-truth frames and its own echoed frames (``udp_multicast`` echoes every frame) are
ignored.
"""

from __future__ import annotations

import math

import can

from drive.protocol import NodeProtocol
from firmware_py.step import Command, Feedback

REQUESTS = {"none": 0, "enable": 1, "disable": 2, "clear_fault": 3}


class DriveClient:
    """Codec and frame filter for the drive ``node_id`` on ``bus``."""

    def __init__(self, bus: can.BusABC, node_id: int = 1, use_aux: bool = True,
                 use_sensor: bool = False) -> None:
        self.bus = bus
        self.proto = NodeProtocol(node_id)
        ids = self.proto.ids
        self.use_aux = use_aux
        self.id_fb, self.id_aux, self.id_hb = ids["Feedback"], ids["FeedbackAux"], ids["Heartbeat"]
        self.use_sensor = use_sensor  # a torque loop needs the SensorTorque frame too
        self.id_sensor = ids["SensorTorque"]
        self.rx_ids = frozenset((self.id_fb, self.id_aux, self.id_hb, self.id_sensor))
        self.tx_ids = frozenset((ids["DriveControl"], ids["Setpoint"], ids["Telemetry"]))
        self._m_fb = self.proto.message("Feedback")
        self._m_aux = self.proto.message("FeedbackAux")
        self._m_sensor = self.proto.message("SensorTorque")
        self.fb = Feedback()
        self.heartbeat: dict[str, float] = {}
        self._fb_tick = -1
        self._aux_tick = -2
        self._sensor_tick = -2
        self.ready_tick = -1  # tick of the last complete feedback handed out

    def waiting_for(self) -> str:
        """What an incomplete tick lacks, for error messages."""
        if self._fb_tick < 0:
            return "no Feedback frame"
        if self.use_sensor and self._sensor_tick != self._fb_tick:
            return ("Feedback without SensorTorque: the drive has no torque sensor "
                    "(the configured controller needs one)")
        return ("Feedback without FeedbackAux: the drive has no load encoder "
                "(set loop.use_load_encoder = false)")

    def accepts(self, frame_id: int) -> bool:
        """True for the frames this client decodes (never truth, never its own)."""
        return frame_id in self.rx_ids

    def feed(self, msg: can.Message) -> bool:
        """Take one received frame; True once a new tick's feedback is complete in ``fb``."""
        fid = msg.arbitration_id
        if fid == self.id_fb:
            sig = self._m_fb.decode(msg.data, decode_choices=False)
            fb = self.fb
            fb.motor_angle = float(sig["MotorAngle"])
            fb.motor_speed = float(sig["MotorSpeed"])
            fb.iq = float(sig["Iq"])
            fb.drive_fault = bool(sig["Fault"])
            self._fb_tick = int(sig["Tick"])
            if not self.use_aux:
                fb.load_angle = math.nan
        elif fid == self.id_aux and self.use_aux:
            sig = self._m_aux.decode(msg.data, decode_choices=False)
            self.fb.load_angle = float(sig["LoadAngle"])
            self.fb.phase_current = float(sig["PhaseCurrent"])
            self._aux_tick = int(sig["Tick"])
        elif fid == self.id_sensor and self.use_sensor:
            sig = self._m_sensor.decode(msg.data, decode_choices=False)
            self.fb.sensor_torque = float(sig["Torque"])
            self._sensor_tick = int(sig["Tick"])
        elif fid == self.id_hb:
            self.heartbeat = dict(self.proto.decode("Heartbeat", msg.data))
            return False
        else:
            return False
        tick = self._fb_tick
        complete = (tick >= 0 and (not self.use_aux or self._aux_tick == tick)
                    and (not self.use_sensor or self._sensor_tick == tick))
        if complete and tick != self.ready_tick:
            self.ready_tick = tick
            self.fb.tick = tick
            return True
        return False

    def _send(self, fid: int, data: bytes) -> can.Message:
        msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_rx=False)
        self.bus.send(msg)
        return msg

    def send_control(self, request: str, watchdog_ms: int = 0) -> can.Message:
        data = self.proto.encode("DriveControl", {"Request": REQUESTS[request], "Mode": 0,
                                                  "WatchdogMs": watchdog_ms}, strict=True)
        return self._send(self.proto.ids["DriveControl"], data)

    def send_setpoint(self, iq_ref: float, counter: int) -> can.Message:
        return self._send(self.proto.ids["Setpoint"], self.proto.setpoint(iq_ref, counter))

    def send_telemetry(self, cmd: Command, tick: int) -> can.Message:
        data = self.proto.encode_saturated("Telemetry", {
            "TorqueEstimate": cmd.tau_d_hat,
            "ControllerMode": cmd.mode, "Collision": int(cmd.collision),
            "SpeedLimited": int(cmd.speed_limited), "TorqueSaturated": int(cmd.saturated),
            "ReactionActive": int(cmd.reaction != 0), "Reaction": cmd.reaction,
            "PositionError": cmd.position_error, "Tick": tick & 0xFF,
        })
        return self._send(self.proto.ids["Telemetry"], data)
