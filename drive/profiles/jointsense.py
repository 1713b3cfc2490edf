"""The jointsense drive protocol (``dbc/jointsense.dbc``): E2E-protected set points at 1 kHz,
feedback with the drive's tick, a 20 ms command watchdog in the drive."""

from __future__ import annotations

import math

import can

from drive.profiles.base import Cyclic, DriveProfile, message
from drive.protocol import NodeProtocol
from firmware_py.config import ControllerConfig

REQUESTS = {"none": 0, "enable": 1, "disable": 2, "clear_fault": 3}
STATES = ("disabled", "enabled", "fault")
FAULT_BITS = ("command watchdog", "bad checksum", "over-current", "over-temperature",
              "under-voltage", "counter jump")


class JointsenseProfile(DriveProfile):
    name = "jointsense"
    nodes = (1, 31)
    has_load_encoder = True
    has_phase_current = True

    def __init__(self, cfg: ControllerConfig) -> None:
        super().__init__(cfg)
        self.proto = NodeProtocol(self.node_id)
        ids = self.proto.ids
        self.id_fb, self.id_aux, self.id_hb = ids["Feedback"], ids["FeedbackAux"], ids["Heartbeat"]
        self._rx = frozenset((self.id_fb, self.id_aux, self.id_hb))
        self._tx = frozenset((ids["DriveControl"], ids["Setpoint"], ids["Telemetry"]))
        self._m_fb = self.proto.message("Feedback")
        self._m_aux = self.proto.message("FeedbackAux")
        self._fb_tick = -1
        self._aux_tick = -2
        self.watchdog_ms = cfg.loop.watchdog_ms

    @property
    def rx_ids(self) -> frozenset[int]:
        return self._rx

    @property
    def tx_ids(self) -> frozenset[int]:
        return self._tx

    def waiting_for(self) -> str:
        if self._fb_tick < 0:
            return "no Feedback frame"
        return ("Feedback without FeedbackAux: the drive has no load encoder "
                "(set loop.use_load_encoder = false)")

    def feed(self, msg: can.Message) -> bool:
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
        elif fid == self.id_hb:
            sig = self.proto.decode("Heartbeat", msg.data)
            st = self.status
            st.raw = dict(sig)
            st.heartbeats += 1
            state = int(sig["State"])
            st.state = STATES[state] if state < len(STATES) else "unknown"
            st.errors = int(sig["FaultBits"])
            st.error_text = ", ".join(n for i, n in enumerate(FAULT_BITS) if st.errors >> i & 1)
            return False
        else:
            return False
        tick = self._fb_tick
        complete = tick >= 0 and (not self.use_aux or self._aux_tick == tick)
        if complete and tick != self.tick:
            self.tick = tick
            self.fb.tick = tick
            return True
        return False

    def _control(self, request: str) -> list[can.Message]:
        data = self.proto.encode("DriveControl", {"Request": REQUESTS[request], "Mode": 0,
                                                  "WatchdogMs": self.watchdog_ms}, strict=True)
        return [message(self.proto.ids["DriveControl"], data)]

    def enable(self) -> list[can.Message]:
        return self._control("enable")

    def disable(self) -> list[can.Message]:
        return self._control("disable")

    def clear_errors(self) -> list[can.Message]:
        return self._control("clear_fault")

    def estop(self) -> list[can.Message]:
        return self._control("disable")

    def command(self, iq_ref: float) -> list[can.Message]:
        return [message(self.proto.ids["Setpoint"], self.proto.setpoint(iq_ref, self.fb.tick))]

    def current_range(self) -> float:
        lo, hi = self.proto.signal_range("Setpoint", "IqRef")
        return min(-lo, hi)

    def telemetry(self, cmd) -> list[can.Message]:
        data = self.proto.encode_saturated("Telemetry", {
            "TorqueEstimate": cmd.tau_d_hat,
            "ControllerMode": cmd.mode, "Collision": int(cmd.collision),
            "SpeedLimited": int(cmd.speed_limited), "TorqueSaturated": int(cmd.saturated),
            "ReactionActive": int(cmd.reaction != 0), "Reaction": cmd.reaction,
            "PositionError": cmd.position_error, "Tick": self.fb.tick & 0xFF,
        })
        return [message(self.proto.ids["Telemetry"], data)]

    def cyclic(self) -> tuple[Cyclic, ...]:
        db = self.proto
        rows = [Cyclic("Setpoint", db.message("Setpoint").length, 1.0),
                Cyclic("Feedback", db.message("Feedback").length, 1.0)]
        if self.use_aux:
            rows.append(Cyclic("FeedbackAux", db.message("FeedbackAux").length, 1.0))
        rows += [Cyclic("Telemetry", db.message("Telemetry").length,
                        1.0 / self.cfg.loop.telemetry_every),
                 Cyclic("Heartbeat", db.message("Heartbeat").length, hz=10.0)]
        return tuple(rows)
