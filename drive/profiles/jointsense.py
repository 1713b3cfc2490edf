"""The jointsense drive protocol (``dbc/jointsense.dbc``): E2E-protected set points at 1 kHz,
feedback with the drive's tick and its freshness, a 20 ms command watchdog in the drive."""

from __future__ import annotations

import math

import can

from drive.errors import ProtocolError
from drive.profiles.base import Cyclic, DriveProfile, message
from drive.protocol import COUNTER_MASK, FRESH_MASK, NodeProtocol
from firmware_py.config import ControllerConfig

REQUESTS = {"none": 0, "enable": 1, "disable": 2, "clear_fault": 3}
STATES = ("disabled", "enabled", "fault")
FAULT_BITS = ("command watchdog", "bad checksum", "over-current", "over-temperature",
              "under-voltage", "counter jump", "command out of range", "drive reset")


class E2EReceiver:
    """The receiving end of one counter + CRC stream: only the next counter is taken.

    ``last`` is the count of the last frame taken (None: none yet), unwrapped from the 4-bit
    counter; a stream of ``FRESH_MESSAGES`` starts from the drive's Sync, and its count is the
    freshness the frame's CRC is checked against (``count``). A repeated counter is a
    duplicate (same bytes) or a conflict (other bytes: a forged or babbling frame); a counter
    up to 8 behind is a replay or a reordered frame; a counter 2 to 8 ahead is taken and
    ``gap`` says how many frames were lost."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.last_data = b""
        self.gap = 0

    def count(self, counter: int) -> int:
        """The count a frame with ``counter`` stands for: 0 to 8 ahead of the last one, or
        1 to 7 behind it."""
        assert self.last is not None
        step = (counter - self.last) & COUNTER_MASK
        return self.last + step - (16 if step > 8 else 0)

    def check(self, counter: int, data: bytes) -> str:
        if self.last is None:
            count, self.gap = counter, 0
        else:
            count = self.count(counter)
            if count == self.last:
                return "duplicate" if data == self.last_data else "conflict"
            if count < self.last:
                return "stale (replayed or reordered)"
            self.gap = count - self.last - 1
        self.last, self.last_data = count, data
        return "ok"


class JointsenseProfile(DriveProfile):
    name = "jointsense"
    nodes = (1, 31)
    has_load_encoder = True
    has_phase_current = True
    has_torque_sensor = True

    def __init__(self, cfg: ControllerConfig) -> None:
        super().__init__(cfg)
        self.proto = NodeProtocol(self.node_id)
        ids = self.proto.ids
        self.id_fb, self.id_aux, self.id_hb = ids["Feedback"], ids["FeedbackAux"], ids["Heartbeat"]
        self.id_sensor, self.id_sync = ids["SensorTorque"], ids["Sync"]
        self._rx = frozenset((self.id_fb, self.id_aux, self.id_hb, self.id_sensor,
                              self.id_sync))
        self._tx = frozenset((ids["DriveControl"], ids["Setpoint"], ids["Telemetry"]))
        self._fb_counter = -1
        self._aux_counter = -2
        self._sensor_counter = -2
        self._done = -1
        self.watchdog_ms = cfg.loop.watchdog_ms
        self.max_rejected = cfg.loop.e2e_max_rejected
        self._streams = {n: E2EReceiver() for n in ("Feedback", "FeedbackAux", "Heartbeat",
                                                     "SensorTorque")}
        self._row = dict.fromkeys((*self._streams, "Sync"), 0)
        # freshness of the last complete feedback (set points answer it); None: none yet
        self._answers: int | None = None
        self.rejections: dict[str, int] = {}
        self.drive_rejections = 0  # feedbacks in which the drive said it refused a command
        self._refused_row = 0
        self.lost = 0  # feedback ticks never received (counter gaps)
        self._ctl_counter = 0
        self._held: list[str] = []  # enable / clear_fault requests waiting for a feedback
        self._missed_last = (-1, 0)  # the last heartbeat's MissedCommands and Counter

    def waiting_for(self) -> str:
        if self._streams["Feedback"].last is None and self.before_sync:
            return "no Sync frame: Feedback without the drive's freshness"
        if self._fb_counter < 0:
            return "no Feedback frame"
        if self._fb_counter == self._done:
            return f"no Feedback frame after counter {self._done}"
        if self.use_sensor and self._sensor_counter != self._fb_counter:
            return ("Feedback without SensorTorque: the drive has no torque sensor "
                    "(the configured controller needs one)")
        if self._aux_counter < 0:
            return ("Feedback without FeedbackAux: the drive has no load encoder "
                    "(set loop.use_load_encoder = false)")
        return f"Feedback {self._fb_counter} without its FeedbackAux"

    def _reject(self, name: str, why: str) -> None:
        """Count a refused frame of ``name``; ``loop.e2e_max_rejected`` in a row are a fault."""
        self.rejected += 1
        key = f"{name}: {why}"
        self.rejections[key] = self.rejections.get(key, 0) + 1
        self._row[name] += 1
        if self._row[name] >= self.max_rejected and not self.fault_reason:
            self.fault_reason = (f"{self._row[name]} {name} frames in a row refused "
                                 f"({', '.join(k for k in self.rejections if k.startswith(name))})")

    def _missed_since(self, count: int, counter: int) -> int:
        """Commands missed since the last heartbeat, from the drive's wrapping 8-bit count of
        this session's (the DBC): the difference modulo 256. A fall of more than half the
        range, heartbeats in a row, is the drive's count restarting (a heartbeat sent before
        the drive took this session's hello carried the last session's): count from 0."""
        last, last_counter = self._missed_last
        self._missed_last = (count, counter)
        if last < 0:
            return count
        rise = (count - last) & 0xFF
        in_a_row = (counter - last_counter) & COUNTER_MASK == 1
        return count if in_a_row and rise > 0x80 else rise

    def _e2e(self, name: str, data: bytes | bytearray) -> dict | None:
        """The signals of a drive frame sealed with its tick's freshness (``FRESH_MESSAGES``),
        or None when it is refused (and counted). A 1 kHz frame is checked against the
        freshness its counter stands for, a heartbeat against the 9 ticks from the last
        Feedback taken: a replay from another tick fails the CRC whatever its counter."""
        stream = self._streams[name]
        if name == "Heartbeat":  # of a tick at most 8 after the last Feedback taken
            last = self._streams["Feedback"].last
            if last is None:
                self.before_sync += 1
                return None
            if not any(self.proto.verify(name, data, f) for f in range(last, last + 9)):
                self._reject(name, "length, or checksum for a tick's freshness (corrupt, or "
                             "from another tick)")
                return None
        else:
            counter = self.proto.counter(name, data)
            if stream.last is None and counter is not None:
                self.before_sync += 1
                return None
            if counter is None:
                self._reject(name, "length or checksum")
                return None
            if not self.proto.verify(name, data, stream.count(counter)):
                self._reject(name, "checksum for its tick's freshness (corrupt, or from "
                             "another tick)")
                return None
        sig = self.proto.decode(name, data)
        verdict = stream.check(int(sig["Counter"]), bytes(data))
        if verdict == "conflict":
            self.fault_reason = (f"{name} of tick {int(sig['Counter'])} came twice with "
                                 "different content (a forged or babbling frame)")
        if verdict != "ok":
            self._reject(name, verdict)
            return None
        self._row[name] = 0
        return sig

    def feed(self, msg: can.Message) -> bool:
        fid = msg.arbitration_id
        if fid == self.id_fb:
            sig = self._e2e("Feedback", msg.data)
            if sig is None:
                return False
            fb = self.fb
            fb.motor_angle = float(sig["MotorAngle"])
            fb.motor_speed = float(sig["MotorSpeed"])
            fb.iq = float(sig["Iq"])
            fb.drive_fault = bool(sig["Fault"])
            counter = int(sig["Counter"])
            if sig["Rejected"]:
                self.drive_rejections += 1
                self._refused_row += 1
                if self._refused_row >= self.max_rejected and not self.fault_reason:
                    self.fault_reason = (f"the drive refused our commands {self._refused_row} "
                                         "ticks in a row (corrupt, forged or replayed set points)")
            else:
                self._refused_row = 0
            self._fb_counter = counter
            self.lost += self._streams["Feedback"].gap
            if not self.use_aux:
                fb.load_angle = math.nan
        elif fid == self.id_aux and self.use_aux:
            sig = self._e2e("FeedbackAux", msg.data)
            if sig is None:
                return False
            self.fb.load_angle = float(sig["LoadAngle"])
            self.fb.phase_current = float(sig["PhaseCurrent"])
            self._aux_counter = int(sig["Counter"])
        elif fid == self.id_sensor and self.use_sensor:
            sig = self._e2e("SensorTorque", msg.data)
            if sig is None:
                return False
            self.fb.sensor_torque = float(sig["Torque"])
            self._sensor_counter = int(sig["Counter"])
        elif fid == self.id_sync:
            self._sync(msg.data)
            return False
        elif fid == self.id_hb:
            sig = self._e2e("Heartbeat", msg.data)
            if sig is None:
                return False
            st = self.status
            st.missed_commands += self._missed_since(int(sig["MissedCommands"]),
                                                     int(sig["Counter"]))
            st.raw = dict(sig)
            st.heartbeats += 1
            state = int(sig["State"])
            st.state = STATES[state] if state < len(STATES) else "unknown"
            st.errors = int(sig["FaultBits"])
            st.error_text = ", ".join(n for i, n in enumerate(FAULT_BITS) if st.errors >> i & 1)
            return False
        else:
            return False
        counter = self._fb_counter
        complete = (counter >= 0 and (not self.use_aux or self._aux_counter == counter)
                    and (not self.use_sensor or self._sensor_counter == counter))
        if complete and self._done != counter:
            self._done = counter
            answers = self._streams["Feedback"].last
            assert answers is not None  # this tick's Feedback was taken
            # an 8-bit tick for the loop: the counter, then on by the drive ticks since the
            # last complete feedback (a tick whose FeedbackAux was refused never completed)
            self.tick = (counter if self._answers is None
                         else (self.tick + answers - self._answers) & 0xFF)
            self.fb.tick = self.tick
            self._answers = answers
            return True
        return False

    def _sync(self, data: bytes | bytearray) -> None:
        """The drive's freshness, of the 1 kHz frames that follow: it starts those streams,
        and must agree with them after (a stale or replayed Sync is refused)."""
        if not self.proto.verify("Sync", data):
            self._reject("Sync", "length or checksum")
            return
        fresh = int(self.proto.decode("Sync", data)["Freshness"])
        streams = [self._streams[n] for n in ("Feedback", "FeedbackAux", "SensorTorque")]
        last = streams[0].last
        if last is None:
            for st in streams:
                st.last = fresh - 1
        elif not 0 <= (fresh - last) & FRESH_MASK <= 8:
            self._reject("Sync", "disagrees with the feedback's freshness (stale or replayed, "
                                 "or the drive restarted)")
            return
        self._row["Sync"] = 0

    def _control(self, request: str) -> list[can.Message]:
        """The DriveControl frames of ``request`` (``docs/faults.md``). A stop goes at once
        and drops what is held. An enable or a clear is held until the next complete
        feedback, whose freshness it carries (``due``); now a ``none`` goes, which opens the
        session (the drive takes a new host's counter from it) or says the host is there."""
        if request == "disable":
            self._held.clear()
            return [self._control_frame(request)]
        if request not in self._held:
            self._held.append(request)
        return [self._control_frame("none")]

    def _control_frame(self, request: str) -> can.Message:
        self._ctl_counter = (self._ctl_counter + 1) & COUNTER_MASK
        return message(self.proto.ids["DriveControl"], self.proto.control(
            REQUESTS[request], self._ctl_counter, self._answers, self.watchdog_ms))

    def due(self) -> list[can.Message]:
        if self._answers is None:
            return []
        frames = [self._control_frame(r) for r in self._held]
        self._held.clear()
        return frames

    def enable(self) -> list[can.Message]:
        return self._control("enable")

    def disable(self) -> list[can.Message]:
        return self._control("disable")

    def clear_errors(self) -> list[can.Message]:
        return self._control("clear_fault")

    def estop(self) -> list[can.Message]:
        return self._control("disable")

    def command(self, iq_ref: float) -> list[can.Message]:
        if not math.isfinite(iq_ref):
            raise ProtocolError("jointsense: non-finite current set point")
        if self._answers is None:
            raise ProtocolError("jointsense: a set point before any complete feedback")
        sp = message(self.proto.ids["Setpoint"], self.proto.setpoint(iq_ref, self._answers))
        return [*self.due(), sp] if self._held else [sp]

    def speed_range(self) -> float:
        lo, hi = self.proto.signal_range("Feedback", "MotorSpeed")
        return min(-lo, hi)

    def current_range(self) -> float:
        lo, hi = self.proto.signal_range("Setpoint", "IqRef")
        return min(-lo, hi)

    def telemetry(self, cmd) -> list[can.Message]:
        """The controller's telemetry frame; a signal the step does not have (nan, e.g. an
        arm's per-joint position error) goes out as 0."""
        data = self.proto.encode_saturated("Telemetry", {
            "TorqueEstimate": _or_zero(cmd.tau_d_hat),
            "ControllerMode": cmd.mode, "Collision": int(cmd.collision),
            "SpeedLimited": int(cmd.speed_limited), "TorqueSaturated": int(cmd.saturated),
            "ReactionActive": int(cmd.reaction != 0), "Reaction": cmd.reaction,
            "PositionError": _or_zero(cmd.position_error), "Tick": self.fb.tick & 0xFF,
        })
        return [message(self.proto.ids["Telemetry"], data)]

    def cyclic(self) -> tuple[Cyclic, ...]:
        db = self.proto
        rows = [Cyclic("Setpoint", db.message("Setpoint").length, 1.0),
                Cyclic("Feedback", db.message("Feedback").length, 1.0)]
        if self.use_aux:
            rows.append(Cyclic("FeedbackAux", db.message("FeedbackAux").length, 1.0))
        if self.use_sensor:
            rows.append(Cyclic("SensorTorque", db.message("SensorTorque").length, 1.0))
        rows += [Cyclic("Telemetry", db.message("Telemetry").length,
                        1.0 / self.cfg.loop.telemetry_every),
                 Cyclic("Heartbeat", db.message("Heartbeat").length, hz=10.0),
                 Cyclic("Sync", db.message("Sync").length, hz=10.0)]
        return tuple(rows)


def _or_zero(v: float) -> float:
    return v if math.isfinite(v) else 0.0
