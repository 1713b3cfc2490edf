"""ODrive CAN Simple (``dbc/odrive-0.5.dbc``, ``dbc/odrive-0.6.dbc``), firmware 0.5.6 and 0.6.x.

``can_id = node_id << 5 | cmd_id``. The controller runs on the drive's clock: each
Get_Encoder_Estimates frame is a tick, with the latest Get_Iq as the measured current, so both
must be cyclic at 1 ms (``encoder_msg_rate_ms`` and ``iq_msg_rate_ms``); the observed rate is
checked. The set point goes out as Set_Input_Torque = K_t i_q at the motor, in torque control
with passthrough input. CAN Simple has no counter, no checksum, no load encoder and no phase
current; ODrive's watchdog is off by default and any frame to the node feeds it.
"""

from __future__ import annotations

import math
import statistics
import sys
from collections import deque

import can
from cantools.database.can import Database

from drive.errors import ProtocolError
from drive.profiles.base import Cyclic, DriveProfile, message
from drive.protocol import codec, load_dbc
from firmware_py.config import ControllerConfig

TWO_PI = 2.0 * math.pi
IDLE, CLOSED_LOOP = 1, 8
TORQUE_CONTROL, PASSTHROUGH = 1, 1
FIRMWARES = ("0.5", "0.6")
MIN_RATE_FRAMES = 20  # encoder frames before the observed rate is judged
MAX_PERIOD_MS = 1.5  # the median encoder period the 1 kHz controller accepts
IQ_STALE_TICKS = 3  # ticks without a Get_Iq before the feedback is incomplete

# Error words (cross-checked against odrive.enums in the tests)
ODRIVE_ERRORS_06 = {
    0x1: "INITIALIZING", 0x2: "SYSTEM_LEVEL", 0x4: "TIMING_ERROR", 0x8: "MISSING_ESTIMATE",
    0x10: "BAD_CONFIG", 0x20: "DRV_FAULT", 0x40: "MISSING_INPUT", 0x100: "DC_BUS_OVER_VOLTAGE",
    0x200: "DC_BUS_UNDER_VOLTAGE", 0x400: "DC_BUS_OVER_CURRENT",
    0x800: "DC_BUS_OVER_REGEN_CURRENT", 0x1000: "CURRENT_LIMIT_VIOLATION",
    0x2000: "MOTOR_OVER_TEMP", 0x4000: "INVERTER_OVER_TEMP", 0x8000: "VELOCITY_LIMIT_VIOLATION",
    0x10000: "POSITION_LIMIT_VIOLATION", 0x20000: "REQUESTED_CURRENT_TOO_HIGH",
    0x1000000: "WATCHDOG_TIMER_EXPIRED", 0x2000000: "ESTOP_REQUESTED",
    0x4000000: "SPINOUT_DETECTED", 0x8000000: "BRAKE_RESISTOR_DISARMED",
    0x10000000: "THERMISTOR_DISCONNECTED", 0x40000000: "CALIBRATION_ERROR",
}
AXIS_ERRORS_05 = {
    0x1: "INVALID_STATE", 0x2: "DC_BUS_UNDER_VOLTAGE", 0x4: "DC_BUS_OVER_VOLTAGE",
    0x8: "CURRENT_MEASUREMENT_TIMEOUT", 0x10: "BRAKE_RESISTOR_DISARMED", 0x20: "MOTOR_DISARMED",
    0x40: "MOTOR_FAILED", 0x80: "SENSORLESS_ESTIMATOR_FAILED", 0x100: "ENCODER_FAILED",
    0x200: "CONTROLLER_FAILED", 0x400: "POS_CTRL_DURING_SENSORLESS",
    0x800: "WATCHDOG_TIMER_EXPIRED", 0x1000: "MIN_ENDSTOP_PRESSED", 0x2000: "MAX_ENDSTOP_PRESSED",
    0x4000: "ESTOP_REQUESTED", 0x20000: "HOMING_WITHOUT_ENDSTOP", 0x40000: "OVER_TEMP",
    0x80000: "UNKNOWN_POSITION",
}
ERRORS = {"0.5": AXIS_ERRORS_05, "0.6": ODRIVE_ERRORS_06}
WATCHDOG_ERROR = {"0.5": 0x800, "0.6": 0x1000000}
ESTOP_ERROR = {"0.5": 0x4000, "0.6": 0x2000000}
RANGE_ERROR = {"0.5": 0x200, "0.6": 0x20000}  # CONTROLLER_FAILED, REQUESTED_CURRENT_TOO_HIGH
AXIS_STATES = {0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
               4: "MOTOR_CALIBRATION", 6: "ENCODER_INDEX_SEARCH",
               7: "ENCODER_OFFSET_CALIBRATION", 8: "CLOSED_LOOP_CONTROL", 9: "LOCKIN_SPIN",
               10: "ENCODER_DIR_FIND", 11: "HOMING", 12: "ENCODER_HALL_POLARITY_CALIBRATION",
               13: "ENCODER_HALL_PHASE_CALIBRATION"}  # the DBCs' Axis_State values (a test)
CMD = {"Get_Version": 0x00, "Heartbeat": 0x01, "Estop": 0x02, "Get_Error": 0x03,
       "Set_Axis_State": 0x07, "Get_Encoder_Estimates": 0x09, "Set_Controller_Mode": 0x0B,
       "Set_Input_Torque": 0x0E, "Set_Limits": 0x0F, "Get_Iq": 0x14,
       "Get_Bus_Voltage_Current": 0x17, "Clear_Errors": 0x18, "Get_Torques": 0x1C}


def odrive_dbc(firmware: str) -> Database:
    """The CAN Simple DBC of a firmware line."""
    if firmware not in FIRMWARES:
        raise ProtocolError(f"unknown ODrive firmware '{firmware}' (choose 0.5 or 0.6)")
    return load_dbc(f"odrive-{firmware}.dbc")


def dbc_name(name: str, firmware: str) -> str:
    """The DBC name of a command: 0x03 is Get_Motor_Error on 0.5.6, Get_Error on 0.6."""
    return "Get_Motor_Error" if name == "Get_Error" and firmware == "0.5" else name


def error_text(firmware: str, word: int) -> str:
    """The names of the bits set in an axis error word."""
    names = ERRORS[firmware]
    return ", ".join(names.get(1 << b, f"bit{b}") for b in range(32) if word >> b & 1)


def heartbeat_layout(data: bytes | bytearray) -> str | None:
    """The firmware line a heartbeat's bytes 5 to 7 can only come from, else None."""
    if len(data) != 8:
        return None
    if data[5] > 1 or data[6] > 1 or data[7] not in (0, 0x80):
        return "0.6"  # a Procedure_Result above 1, or bits 0.5.6 never sets
    if data[7] == 0x80:
        return "0.5"  # Trajectory_Done at bit 63 exists only in 0.5.6
    return None


class ODriveProfile(DriveProfile):
    name = "odrive"
    nodes = (0, 63)

    def __init__(self, cfg: ControllerConfig) -> None:
        super().__init__(cfg)
        fw = cfg.drive.firmware
        self.firmware = "" if fw == "auto" else fw
        self.version_answered = False
        n = self.node_id << 5
        self.ids = {name: n | cmd for name, cmd in CMD.items()}
        rx = ("Get_Version", "Heartbeat", "Get_Error", "Get_Encoder_Estimates", "Get_Iq",
              "Get_Bus_Voltage_Current", "Get_Torques")
        tx = ("Estop", "Set_Axis_State", "Set_Controller_Mode", "Set_Input_Torque", "Set_Limits",
              "Clear_Errors")
        self._rx = frozenset(self.ids[k] for k in rx)
        self._tx = frozenset(self.ids[k] for k in tx)
        self.kt = cfg.model.kt
        self.current_limit = cfg.limits.current
        # the drive may run a little beyond the step's own 1.5x overspeed fault
        self.vel_limit_rev_s = 2.0 * cfg.limits.load_speed * cfg.model.ratio / TWO_PI
        self._iq_age = IQ_STALE_TICKS + 1
        self._enc_frames = 0
        self._stamps: deque[float] = deque(maxlen=MIN_RATE_FRAMES)
        self.bus_voltage = math.nan
        self.torque_estimate = math.nan
        self.warned_watchdog = cfg.drive.watchdog_confirmed

    @property
    def fw(self) -> str:
        """The firmware line in use (0.6 until the drive shows otherwise)."""
        return self.firmware or "0.6"

    def _decode(self, name: str, data: bytes | bytearray) -> dict | None:
        msg = odrive_dbc(self.fw).get_message_by_name(name)
        if len(data) != msg.length:
            self.rejected += 1
            return None
        return codec(msg).decode(bytes(data))

    def waiting_for(self) -> str:
        if self._enc_frames == 0:
            return ("no Get_Encoder_Estimates frame (set axis.config.can.encoder_msg_rate_ms "
                    "= 1 on the drive)")
        return "Get_Encoder_Estimates without Get_Iq (set axis.config.can.iq_msg_rate_ms = 1)"

    def feed(self, msg: can.Message) -> bool:
        if msg.is_remote_frame:
            return False  # our own requests, echoed
        fid, data = msg.arbitration_id, msg.data
        if fid == self.ids["Heartbeat"]:
            self._heartbeat(data)
        elif fid == self.ids["Get_Version"]:
            sig = odrive_dbc("0.6").get_message_by_name("Get_Version")
            if len(data) == sig.length:
                v = sig.decode(bytes(data))
                self.version_answered = True
                self.firmware = self.firmware or "0.6"
                self.status.firmware = (f"{v['Fw_Version_Major']}.{v['Fw_Version_Minor']}."
                                        f"{v['Fw_Version_Revision']}")
        elif fid == self.ids["Get_Error"]:
            sig = self._decode(dbc_name("Get_Error", self.fw), data)
            if sig is not None:
                self.status.raw.update(sig)
        elif fid == self.ids["Get_Iq"]:
            sig = self._decode("Get_Iq", data)
            if sig is not None:
                self.fb.iq = float(sig["Iq_Measured"])
                self._iq_age = 0
        elif fid == self.ids["Get_Bus_Voltage_Current"]:
            sig = self._decode("Get_Bus_Voltage_Current", data)
            if sig is not None:
                self.bus_voltage = float(sig["Bus_Voltage"])
        elif fid == self.ids["Get_Torques"] and self.fw == "0.6":
            sig = self._decode("Get_Torques", data)
            if sig is not None:
                self.torque_estimate = float(sig["Torque_Estimate"])
        elif fid == self.ids["Get_Encoder_Estimates"]:
            return self._encoder(msg)
        return False

    def _heartbeat(self, data: bytes | bytearray) -> None:
        if not self.firmware:
            self.firmware = heartbeat_layout(data) or ""
        sig = self._decode("Heartbeat", data)
        if sig is None:
            return
        st = self.status
        st.raw.update(sig)
        st.heartbeats += 1
        st.errors = int(sig["Axis_Error"])
        state = int(sig["Axis_State"])
        st.error_text = error_text(self.fw, st.errors)
        if st.errors:
            st.state = "fault"
        elif state == CLOSED_LOOP:
            st.state = "enabled"
        elif state == IDLE:
            st.state = "disabled"
        else:
            st.state = AXIS_STATES.get(state, f"state {state}").lower()
        self.fb.drive_fault = bool(st.errors)
        if not st.firmware and self.firmware:
            st.firmware = self.firmware

    def _encoder(self, msg: can.Message) -> bool:
        sig = self._decode("Get_Encoder_Estimates", msg.data)
        if sig is None:
            return False
        pos, vel = float(sig["Pos_Estimate"]), float(sig["Vel_Estimate"])
        self._enc_frames += 1
        self._stamps.append(msg.timestamp)
        if self.check_rates and len(self._stamps) == MIN_RATE_FRAMES:
            period_ms = 1e3 * statistics.median(
                b - a for a, b in zip(self._stamps, list(self._stamps)[1:], strict=False))
            if period_ms > MAX_PERIOD_MS:
                raise ProtocolError(
                    f"odrive node {self.node_id}: Get_Encoder_Estimates every {period_ms:.1f} "
                    f"ms; the 1 kHz controller needs 1 ms (set axis.config.can."
                    f"encoder_msg_rate_ms = 1 and iq_msg_rate_ms = 1 on the drive)")
        self._iq_age += 1
        if self._iq_age > IQ_STALE_TICKS:
            if self._enc_frames > 10 * IQ_STALE_TICKS:
                raise ProtocolError(
                    f"odrive node {self.node_id}: no Get_Iq for {self._iq_age - 1} encoder "
                    f"frames; set axis.config.can.iq_msg_rate_ms = 1 on the drive")
            return False
        fb = self.fb
        fb.motor_angle = TWO_PI * pos
        fb.motor_speed = TWO_PI * vel
        fb.load_angle = math.nan
        self.tick = (self.tick + 1) & 0xFF
        fb.tick = self.tick
        return True

    # -- commands ---------------------------------------------------------------------------
    def _frame(self, name: str, signals: dict | None = None) -> can.Message:
        msg = odrive_dbc(self.fw).get_message_by_name(dbc_name(name, self.fw))
        data = msg.encode(signals or {}, strict=True) if msg.signals else b""
        return message(self.ids[name], data)

    def request(self, name: str) -> can.Message:
        """An RTR request for a Get_ message (answered once by the drive)."""
        return message(self.ids[name], rtr=True, dlc=8)

    def start(self) -> list[can.Message]:
        if not self.warned_watchdog:
            print(f"warning: odrive node {self.node_id}: CAN Simple cannot show whether the "
                  "drive's watchdog is on (ODrive's default is off): set "
                  "axis.config.enable_watchdog and watchdog_timeout on the drive, then "
                  "[drive] watchdog_confirmed = true", file=sys.stderr)
            self.warned_watchdog = True
        return [self.request("Get_Version"),
                self._frame("Set_Controller_Mode", {"Control_Mode": TORQUE_CONTROL,
                                                    "Input_Mode": PASSTHROUGH}),
                self._frame("Set_Limits", {"Velocity_Limit": self.vel_limit_rev_s,
                                           "Current_Limit": self.current_limit})]

    def enable(self) -> list[can.Message]:
        return [self._frame("Set_Axis_State", {"Axis_Requested_State": CLOSED_LOOP})]

    def disable(self) -> list[can.Message]:
        return [self._frame("Set_Axis_State", {"Axis_Requested_State": IDLE})]

    def clear_errors(self) -> list[can.Message]:
        return [self._frame("Clear_Errors", {"Identify": 0} if self.fw == "0.6" else None)]

    def estop(self) -> list[can.Message]:
        return [self._frame("Estop")]

    def command(self, iq_ref: float) -> list[can.Message]:
        torque = self.kt * iq_ref
        if not math.isfinite(torque):
            raise ProtocolError(f"odrive node {self.node_id}: non-finite torque set point")
        return [self._frame("Set_Input_Torque", {"Input_Torque": torque})]

    def speed_range(self) -> float:
        sig = odrive_dbc(self.fw).get_message_by_name("Get_Encoder_Estimates").signals[1]
        return TWO_PI * min(-sig.minimum, sig.maximum)

    def current_range(self) -> float:
        sig = odrive_dbc(self.fw).get_message_by_name("Set_Input_Torque").signals[0]
        return min(-sig.minimum, sig.maximum) / self.kt

    def cyclic(self) -> tuple[Cyclic, ...]:
        rows = [Cyclic("Set_Input_Torque", 4, 1.0), Cyclic("Get_Encoder_Estimates", 8, 1.0),
                Cyclic("Get_Iq", 8, 1.0), Cyclic("Heartbeat", 8, hz=10.0)]
        return tuple(rows)
