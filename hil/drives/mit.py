"""A MIT-mode actuator (mini-cheetah / CubeMars AK), the test double of the real one.

Motor mode on (``FF..FC``) and off (``FF..FD``), ``FF..FE`` zeroes the position. Each command
applies tau = kp (p_des - p) + kd (v_des - v) + t_ff at the output and is answered by one
reply; with no command for the timeout the actuator goes limp until the next one."""

from __future__ import annotations

import math

import can

from drive.profiles.mit import ENTER, EXIT, ZERO, MitCodec, actuators
from hil.drives.base import Emulation


class MitDrive(Emulation):
    def __init__(self, hil) -> None:
        super().__init__(hil)
        from drive.errors import ConfigError

        d = hil.params.drive
        table = actuators()
        if d.actuator not in table:
            raise ConfigError(f"unknown MIT actuator model '{d.actuator}'")
        self.codec = MitCodec(table[d.actuator])
        self.gear = d.gear
        self.host_id = d.host_id
        self.kt = hil.params.motor.kt
        self.zero = 0.0  # output position of the last set-zero
        self.due = False  # a command is waiting for its reply
        hil.latching = False  # the MIT timeout limps, it latches nothing

    def _reply(self) -> None:
        s, act = self.hil.sensors, self.codec.act
        p = s.motor_angle / self.gear - self.zero
        if act.wraps:
            span = 2.0 * act.p_max
            p = (p + act.p_max) % span - act.p_max
        aux = round(self.hil.params.drive.bus_voltage) if act.reply == "cheetah" else 75
        self.hil.send(self.host_id, self.codec.pack_reply(
            self.hil.node_id, p, s.motor_speed / self.gear, s.iq, aux, 0))

    def publish(self) -> bool:
        if self.due:
            self._reply()
            self.due = False
            return True
        return False

    def reset(self) -> None:
        self.zero = 0.0
        self.due = False

    def fault_ids(self) -> dict:
        return {"feedback": [self.host_id], "setpoint": self.hil.node_id,
                "control": self.hil.node_id}

    def handle(self, msg: can.Message) -> None:
        hil = self.hil
        if msg.arbitration_id != hil.node_id or msg.is_extended_id:
            return
        data = bytes(msg.data)
        if len(data) != 8:
            hil.status.bad_frames += 1
            return
        hil.status.started = True
        if data == ENTER:
            hil.clear()
            hil.enable()
            self.due = True
        elif data == EXIT:
            hil.disable()
            self.due = True
        elif data == ZERO:
            self.zero = hil.sensors.motor_angle / self.gear
            self.due = True
        else:
            c = self.codec.unpack_command(data)
            s = hil.sensors
            p = s.motor_angle / self.gear - self.zero
            tau = (c["Kp"] * (c["Position"] - p) + c["Kd"] * (c["Velocity"] - s.motor_speed
                                                                / self.gear) + c["Torque"])
            iq = tau / (self.kt * self.gear)
            if math.isfinite(iq) and abs(iq) <= hil.params.motor.current_limit:
                hil.set_current(iq)
            else:  # refused, never clamped into use; the timeout then makes it limp
                hil.status.bad_frames += 1
            self.due = True
        if hil.realtime:  # on the wall clock a real actuator answers at once
            self._reply()
            self.due = False
