"""An ODrive axis on CAN Simple (firmware 0.5.6 or 0.6.x), the test double of the real one.

IDLE <-> CLOSED_LOOP_CONTROL; torque only in closed loop and in torque control; errors latch
until Clear_Errors; Estop and watchdog expiry go to IDLE with their error; cyclic messages at
their configured rates (``[drive]`` of the plant, in ms, 0 = off); RTR and DLC-0 requests of a
Get_ message are answered at once; torque = K_t i_q. A torque beyond Set_Limits' current is
refused with an error (the project's rule for every drive; a real ODrive clamps it)."""

from __future__ import annotations

import math

import can

from drive.profiles.odrive import (
    CLOSED_LOOP,
    CMD,
    ESTOP_ERROR,
    IDLE,
    RANGE_ERROR,
    TORQUE_CONTROL,
    WATCHDOG_ERROR,
    dbc_name,
    odrive_dbc,
)
from drive.protocol import codec, saturating_encoder
from hil.drives.base import Emulation
from hil.server import ENABLED, FAULT_ESTOP, FAULT_RANGE, FAULT_WATCHDOG

TWO_PI = 2.0 * math.pi
TRUTH_BASE = 0x700  # the HIL's truth frames sit at 0x700 and up
VERSION = {"Protocol_Version": 2, "Hw_Version_Major": 3, "Hw_Version_Minor": 6,
           "Hw_Version_Variant": 0, "Fw_Version_Major": 0, "Fw_Version_Minor": 6,
           "Fw_Version_Revision": 11, "Fw_Version_Unreleased": 0}


class ODriveDrive(Emulation):
    def __init__(self, hil) -> None:
        super().__init__(hil)
        from drive.errors import ConfigError

        if (hil.node_id << 5) + 0x1F >= TRUTH_BASE or not 0 <= hil.node_id <= 63:
            raise ConfigError(f"odrive node {hil.node_id}: the HIL takes nodes 0..55 (higher "
                              "IDs overlap its truth frames at 0x700)")
        d = hil.params.drive
        self.fw = d.firmware
        self.db = odrive_dbc(self.fw)
        base = hil.node_id << 5
        self.ids = {name: base | cmd for name, cmd in CMD.items()}
        self.by_id = {v: k for k, v in self.ids.items()}
        self.enc = {m.name: saturating_encoder(m) for m in self.db.messages}
        loop_hz = hil.params.simulation.loop_hz
        self.every = {name: round(ms * loop_hz / 1000.0) for name, ms in (
            ("Heartbeat", d.heartbeat_ms), ("Get_Iq", d.iq_ms),
            ("Get_Torques", d.torques_ms if self.fw == "0.6" else 0), ("Get_Error", d.error_ms),
            ("Get_Bus_Voltage_Current", d.bus_voltage_ms),
            ("Get_Encoder_Estimates", d.encoder_ms))}  # the clocking frame goes last
        self.watchdog = d.watchdog
        self.kt = hil.params.motor.kt
        self.control_mode = 3  # ODrive boots in position control
        self.current_limit = hil.params.motor.current_limit
        self.own_errors = 0  # errors of ours beyond the profile-neutral fault bits

    # -- what the drive reports -------------------------------------------------------------
    def axis_error(self) -> int:
        faults = self.hil.status.faults
        word = self.own_errors
        if faults & FAULT_WATCHDOG:
            word |= WATCHDOG_ERROR[self.fw]
        if faults & FAULT_ESTOP:
            word |= ESTOP_ERROR[self.fw]
        if faults & FAULT_RANGE:
            word |= RANGE_ERROR[self.fw]
        return word

    def _signals(self, name: str) -> dict:
        hil = self.hil
        s, st = hil.sensors, hil.status
        if name == "Heartbeat":
            state = CLOSED_LOOP if st.state == ENABLED else IDLE
            if self.fw == "0.6":
                return {"Axis_Error": self.axis_error(), "Axis_State": state,
                        "Procedure_Result": 0, "Trajectory_Done_Flag": 1}
            return {"Axis_Error": self.axis_error(), "Axis_State": state,
                    "Motor_Error_Flag": 0, "Encoder_Error_Flag": 0, "Controller_Error_Flag": 0,
                    "Trajectory_Done_Flag": 1}
        if name == "Get_Encoder_Estimates":
            return {"Pos_Estimate": s.motor_angle / TWO_PI, "Vel_Estimate": s.motor_speed / TWO_PI}
        if name == "Get_Iq":
            return {"Iq_Setpoint": hil.applied, "Iq_Measured": s.iq}
        if name == "Get_Torques":
            return {"Torque_Target": self.kt * hil.applied, "Torque_Estimate": self.kt * s.iq}
        if name == "Get_Bus_Voltage_Current":
            return {"Bus_Voltage": hil.params.drive.bus_voltage,
                    "Bus_Current": self.kt * s.iq * s.motor_speed / hil.params.drive.bus_voltage}
        if name == "Get_Error":
            if self.fw == "0.6":
                return {"Active_Errors": self.axis_error(), "Disarm_Reason": self.axis_error()}
            return {"Motor_Error": 0}
        if name == "Get_Version":
            return dict(VERSION)
        raise KeyError(name)

    def _send(self, name: str) -> None:
        self.hil.send(self.ids[name], self.enc[dbc_name(name, self.fw)](self._signals(name)))

    def publish(self) -> bool:
        tick = self.hil.tick
        if not self.watchdog:
            self.hil.feed_watchdog()
        clocked = False
        for name, n in self.every.items():
            if n and tick % n == 0:
                self._send(name)
                clocked |= name == "Get_Encoder_Estimates"
        return clocked

    # -- what the drive takes ---------------------------------------------------------------
    def reset(self) -> None:
        self.own_errors = 0
        self.control_mode = 3  # it boots in position control again
        self.current_limit = self.hil.params.motor.current_limit

    def fault_ids(self) -> dict:
        return {"feedback": [self.ids["Get_Encoder_Estimates"], self.ids["Get_Iq"]],
                "setpoint": self.ids["Set_Input_Torque"], "control": self.ids["Set_Axis_State"]}

    def handle(self, msg: can.Message) -> None:
        name = self.by_id.get(msg.arbitration_id)
        if name is None or msg.is_extended_id:
            return
        hil, st = self.hil, self.hil.status
        st.started = True
        hil.feed_watchdog()  # any frame to the node feeds ODrive's watchdog
        if msg.is_remote_frame or (msg.dlc == 0 and name.startswith("Get_")):
            answers = name in self.every or (name == "Get_Version" and self.fw == "0.6")
            if answers:  # a request: answered once, whatever its cyclic rate
                self._send(name)
            return
        try:
            sig = self._decode(name, msg.data)
        except ValueError:
            st.bad_frames += 1
            return
        if name == "Set_Axis_State":
            req = int(sig["Axis_Requested_State"])
            if req == CLOSED_LOOP:
                if not hil.enable():
                    self.own_errors |= 0x1 if self.fw == "0.5" else 0  # INVALID_STATE
            elif req == IDLE:
                hil.disable()
        elif name == "Estop":
            hil.fault(FAULT_ESTOP)
        elif name == "Clear_Errors":
            self.own_errors = 0
            hil.clear()
        elif name == "Set_Controller_Mode":
            self.control_mode = int(sig["Control_Mode"])
        elif name == "Set_Limits":
            limit = float(sig["Current_Limit"])
            if not (math.isfinite(limit) and limit >= 0.0):  # nan would pass every torque
                st.bad_frames += 1
                return
            self.current_limit = min(limit, hil.params.motor.current_limit)
        elif name == "Set_Input_Torque":
            iq = float(sig["Input_Torque"]) / self.kt
            if not math.isfinite(iq) or abs(iq) > self.current_limit:
                st.bad_frames += 1
                hil.fault(FAULT_RANGE)  # refused and latched, never clamped into use
                return
            if not (st.state == ENABLED and self.control_mode == TORQUE_CONTROL):
                iq = 0.0  # torque only in closed-loop torque control
            hil.set_current(iq)

    def _decode(self, name: str, data: bytes | bytearray) -> dict:
        m = self.db.get_message_by_name(dbc_name(name, self.fw))
        if len(data) != m.length:
            raise ValueError(f"{name}: DLC {len(data)}")
        return codec(m).decode(bytes(data)) if m.signals else {}
