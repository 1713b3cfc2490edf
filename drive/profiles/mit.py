"""The mini-cheetah / CubeMars AK "MIT mode" packed frame (``dbc/mit.dbc``).

One command, one reply: the drive has no clock of its own on the bus, so the host owns the
tick (``clock = "host"``: a real bus needs the loop's tick scheduler). The controller sends
kp = kd = 0 and the whole torque in t_ff. The actuator's frames refer to its output shaft;
``[drive] gear`` is its internal ratio, and the profile reports rotor quantities, so
``model.ratio`` is gear x the external gearbox and ``model.kt`` is the rotor's. A drive-side
timeout makes the actuator limp (zero gains and torque) until the next command.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import can

from drive.errors import ConfigError, ProtocolError
from drive.profiles.base import Cyclic, DriveProfile, message
from drive.protocol import codec, load_dbc
from firmware_py.config import ControllerConfig
from firmware_py.tomlconf import from_mapping, load_toml

ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")
ZERO = bytes.fromhex("FFFFFFFFFFFFFFFE")
BITS = {"Position": 16, "Velocity": 12, "Kp": 12, "Kd": 12, "Torque": 12, "Current": 12}


RANGES = ("p_max", "v_max", "t_max", "kp_max", "kd_max", "i_max")


@dataclass(frozen=True)
class Actuator:
    """Ranges of one actuator model's packed frame."""

    name: str
    p_max: float
    v_max: float
    t_max: float
    kp_max: float
    kd_max: float
    i_max: float
    reply: str = "cheetah"
    wraps: bool = False

    def range(self, field: str) -> tuple[float, float]:
        top = {"Position": self.p_max, "Velocity": self.v_max, "Torque": self.t_max,
               "Kp": self.kp_max, "Kd": self.kd_max, "Current": self.i_max}[field]
        return (0.0, top) if field in ("Kp", "Kd") else (-top, top)


def actuators(extra: str | Path | None = None) -> dict[str, Actuator]:
    """The shipped actuator table, extended or overridden by ``extra`` (a TOML file)."""
    tables = tomllib.loads(resources.files("drive.profiles").joinpath(
        "actuators.toml").read_text())
    if extra:
        try:
            tables.update(load_toml(extra))
        except ConfigError as exc:
            raise ConfigError(f"drive.actuators_file {exc}") from None
    out = {}
    for name, t in tables.items():
        if not isinstance(t, dict):
            raise ConfigError(f"actuator '{name}' must be a table of its ranges")
        missing = [k for k in RANGES if k not in t]
        if missing:
            raise ConfigError(f"actuator '{name}' lacks {', '.join(missing)}")
        act = from_mapping(Actuator, {**t, "name": name}, f"actuator {name}")
        for key in RANGES:
            v = getattr(act, key)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"actuator '{name}': {key} must be a number > 0")
        if act.reply not in ("cheetah", "ak"):
            raise ConfigError(f"actuator '{name}': reply must be 'cheetah' or 'ak'")
        out[name] = act
    return out


def to_uint(x: float, lo: float, hi: float, bits: int, inward: bool = False) -> int:
    """u = (x - min)(2^n - 1)/(max - min), x clamped into [min, max] first. ``inward``:
    rounded toward the middle of the range (not across it) where the nearest code lies
    beyond x, so that a torque at the drive's limit does not arrive above it."""
    if not math.isfinite(x):
        raise ProtocolError(f"cannot pack the non-finite value {x}")
    x = lo if x < lo else hi if x > hi else x
    u = round((x - lo) * ((1 << bits) - 1) / (hi - lo))
    if inward:
        mid = 0.5 * (lo + hi)
        v = to_float(u, lo, hi, bits)
        w = u + (1 if v < mid else -1)
        if abs(v - mid) > abs(x - mid) and (to_float(w, lo, hi, bits) - mid) * (v - mid) > 0:
            u = w
    return u


def to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """The inverse of ``to_uint``."""
    return lo + u * (hi - lo) / ((1 << bits) - 1)


class MitCodec:
    """Packing and unpacking of one actuator model's frames."""

    def __init__(self, act: Actuator) -> None:
        db = load_dbc("mit.dbc")
        self.act = act
        self.cmd = codec(db.get_message_by_name("Command"))
        self.reply = codec(db.get_message_by_name("Reply"))

    def pack_command(self, p: float, v: float, kp: float, kd: float, t: float) -> bytes:
        a = self.act
        vals = dict(zip(("Position", "Velocity", "Kp", "Kd", "Torque"), (p, v, kp, kd, t),
                        strict=True))
        return self.cmd.encode({k: to_uint(x, *a.range(k), BITS[k], inward=k == "Torque")
                                for k, x in vals.items()})

    def unpack_command(self, data: bytes | bytearray) -> dict[str, float]:
        raw = self.cmd.decode(bytes(data))
        return {k: to_float(int(raw[k]), *self.act.range(k), BITS[k]) for k in
                ("Position", "Velocity", "Kp", "Kd", "Torque")}

    def pack_reply(self, node: int, p: float, v: float, i: float, aux: int = 0,
                   error: int = 0) -> bytes:
        a = self.act
        data = self.reply.encode({
            "Node": node, "Position": to_uint(p, *a.range("Position"), 16),
            "Velocity": to_uint(v, *a.range("Velocity"), 12),
            "Current": to_uint(i, *a.range("Current"), 12), "Aux": aux, "Error": error})
        return data[:7] if a.reply == "cheetah" else data

    def unpack_reply(self, data: bytes | bytearray) -> dict[str, float] | None:
        """The reply's fields, or None when its length is not the model's."""
        want = 7 if self.act.reply == "cheetah" else 8
        if len(data) != want:
            return None
        raw = self.reply.decode(bytes(data) + bytes(8 - want))
        a = self.act
        return {"Node": int(raw["Node"]),
                "Position": to_float(int(raw["Position"]), *a.range("Position"), 16),
                "Velocity": to_float(int(raw["Velocity"]), *a.range("Velocity"), 12),
                "Current": to_float(int(raw["Current"]), *a.range("Current"), 12),
                "Aux": int(raw["Aux"]), "Error": int(raw["Error"])}


class MitProfile(DriveProfile):
    name = "mit"
    clock = "host"
    nodes = (1, 127)

    def __init__(self, cfg: ControllerConfig) -> None:
        super().__init__(cfg)
        d = cfg.drive
        table = actuators(d.actuators_file or None)
        if d.actuator not in table:
            raise ConfigError(f"unknown MIT actuator model '{d.actuator}' (known: "
                              f"{', '.join(table)}; add one with drive.actuators_file)")
        if d.host_id == self.node_id:
            raise ConfigError(f"drive.host_id {d.host_id} is the actuator's own ID")
        self.act = table[d.actuator]
        self.codec = MitCodec(self.act)
        self.gear = d.gear
        self.kt = cfg.model.kt
        self.id_cmd, self.id_reply = self.node_id, d.host_id
        self._rx, self._tx = frozenset((self.id_reply,)), frozenset((self.id_cmd,))
        self.foreign = 0  # replies from other actuators on the shared reply ID
        self._p_last = math.nan
        self._turns = 0
        self._mode = "disabled"  # motor mode as last requested (the reply does not carry it)
        m = cfg.model
        travel = max(abs(cfg.limits.position_min_deg), abs(cfg.limits.position_max_deg))
        need = math.radians(travel) * m.ratio / self.gear
        if not self.act.wraps and need > self.act.p_max:
            raise ConfigError(
                f"the link's travel of +-{travel:g} deg is +-{need:.1f} rad at the "
                f"{self.act.name} output, beyond its +-{self.act.p_max:g} rad position range "
                "(narrow limits.position_*_deg, or use a model that wraps)")

    def waiting_for(self) -> str:
        return (f"no reply from MIT actuator {self.node_id} on ID {self.id_reply:#x} "
                "(it answers every command, and the enter-motor-mode frame)")

    def feed(self, msg: can.Message) -> bool:
        r = self.codec.unpack_reply(msg.data)
        if r is None:
            self.rejected += 1
            return False
        if r["Node"] != self.node_id:
            self.foreign += 1
            return False
        p = r["Position"]
        if self.act.wraps and self._p_last == self._p_last:  # unwrap a wrapping position
            span = 2.0 * self.act.p_max
            step = p - self._p_last
            if step > 0.5 * span:
                self._turns -= 1
            elif step < -0.5 * span:
                self._turns += 1
        self._p_last = p
        g = self.gear
        fb = self.fb
        fb.motor_angle = (p + 2.0 * self.act.p_max * self._turns) * g
        fb.motor_speed = r["Velocity"] * g
        fb.iq = r["Current"]
        fb.load_angle = math.nan
        st = self.status
        st.heartbeats += 1
        if self.act.reply == "ak":
            st.errors = r["Error"]
            st.raw = {"temperature_c": r["Aux"] - 40, "error": r["Error"]}
        else:
            st.raw = {"bus_voltage": r["Aux"]}
        st.state = "fault" if st.errors else self._mode
        fb.drive_fault = bool(st.errors)
        self.tick = (self.tick + 1) & 0xFF
        fb.tick = self.tick
        return True

    def enable(self) -> list[can.Message]:
        self._mode = "enabled"
        return [message(self.id_cmd, ENTER)]

    def disable(self) -> list[can.Message]:
        self._mode = "disabled"
        return [message(self.id_cmd, EXIT)]

    def clear_errors(self) -> list[can.Message]:
        return []  # the MIT frame has no error state to clear: exit and enter motor mode

    def estop(self) -> list[can.Message]:
        return self.disable()

    def command(self, iq_ref: float) -> list[can.Message]:
        t = self.kt * self.gear * iq_ref  # torque at the actuator output
        return [message(self.id_cmd, self.codec.pack_command(0.0, 0.0, 0.0, 0.0, t))]

    def speed_range(self) -> float:
        return self.act.v_max * self.gear

    def current_range(self) -> float:
        return self.act.t_max / (self.kt * self.gear)

    def cyclic(self) -> tuple[Cyclic, ...]:
        return (Cyclic("Command", 8, 1.0), Cyclic("Reply", 7 if self.act.reply == "cheetah"
                                                   else 8, 1.0))
