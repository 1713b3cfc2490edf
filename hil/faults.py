"""Fault injection, built into the HIL: the bus, the sensors and the drive misbehave on cue.

An ``Injection`` names a fault type, when it starts and how long it lasts; ``jointsense hil
--inject TYPE@START[:DURATION][,value=V][,rate=R][,node=N]`` and the plant's ``[[faults]]``
tables give them (``node``: only that drive of a multi-node HIL). ``Injector`` applies them
to the frames the HIL sends, the frames it receives, its sensors and its drive state, and
keeps the truth of what it did (every feedback frame as the drive made it, and the
third-party set points the drive took), so that a benchmark can count what was acted on.
Every decision comes from the tick and a seeded generator: a run is repeatable.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import can

from drive.errors import UsageError
from drive.profiles.base import message

if TYPE_CHECKING:
    from hil.plant import Sensors
    from hil.server import HilDrive

FRAME_FAULTS = ("drop", "burst", "delay", "duplicate", "reorder", "replay", "corrupt", "dlc",
                "forge")  # on the drive's feedback frames
THIRD_PARTY = ("foreign", "flood", "setpoint_forge", "control_garbage")  # frames of a stranger
SENSOR_FAULTS = ("stuck_motor", "stuck_load", "jump", "current_saturation", "current_offset")
DRIVE_FAULTS = ("drive_fault", "drive_reset", "kill_hil", "kill_controller")
KINDS = FRAME_FAULTS + THIRD_PARTY + SENSOR_FAULTS + DRIVE_FAULTS
MAX_TIME_S = 1e6  # s: the latest a scenario's event (a fault, a push) may start, 11.6 days
MAX_VALUE = 1000.0  # of any fault's size (ticks, frames, rad or A)
# the sizes a fault type takes: ticks, frames per tick (a CAN bus carries about 8 in 1 ms)
VALUE_RANGE = {"delay": (0.0, 1000.0), "replay": (0.0, 1000.0), "flood": (0.0, 100.0),
               "current_saturation": (0.0, 1000.0),
               "jump": (-2 * math.pi, 2 * math.pi)}
DEFAULT_VALUE = {"delay": 3.0, "replay": 5.0, "jump": 0.5, "current_saturation": 2.0,
                 "current_offset": 3.0, "flood": 20.0, "setpoint_forge": 30.0}


@dataclass(frozen=True)
class Injection:
    """One fault: ``kind`` from ``start_s`` for ``duration_s`` (0: one tick)."""

    kind: str
    start_s: float
    duration_s: float = 0.0
    value: float = 0.0  # size (0: the type's default): ticks of delay or replay, rad, A, frames
    rate: float = 1.0  # fraction of the frames in the window that are hit
    seed: int = 1
    node: int = 0  # the drive node it hits (0: every node the HIL serves)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise UsageError(f"unknown fault type '{self.kind}' (one of: {', '.join(KINDS)})")
        for name in ("start_s", "duration_s", "rate"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise UsageError(f"fault {self.kind}: {name} must be a finite number >= 0")
        if not 0 < self.rate <= 1:
            raise UsageError(f"fault {self.kind}: rate must be in (0, 1]")
        if max(self.start_s, self.duration_s) > MAX_TIME_S:
            raise UsageError(f"fault {self.kind}: start_s and duration_s must be at most "
                             f"{MAX_TIME_S:g} s")
        lo, hi = VALUE_RANGE.get(self.kind, (-MAX_VALUE, MAX_VALUE))
        if not (math.isfinite(self.value) and lo <= self.value <= hi):
            raise UsageError(f"fault {self.kind}: value must be in {lo:g}..{hi:g} (0: the "
                             "type's default)")
        if not 0 <= self.node <= 127:
            raise UsageError(f"fault {self.kind}: node must be a node ID in 0..127 (0: every "
                             "node)")

    @property
    def size(self) -> float:
        return self.value or DEFAULT_VALUE.get(self.kind, 0.0)


def parse(spec: str) -> Injection:
    """``TYPE@START[:DURATION][,value=V][,rate=R][,seed=S][,node=N]`` as an Injection."""
    head, *opts = spec.split(",")
    kind, _, when = head.partition("@")
    start, _, duration = when.partition(":")
    kw: dict[str, float | int] = {}
    try:
        kw["start_s"] = float(start) if start else 0.0
        kw["duration_s"] = float(duration) if duration else 0.0
        for opt in opts:
            key, _, val = opt.partition("=")
            if key not in ("value", "rate", "seed", "node"):
                raise UsageError(f"--inject {spec}: unknown option '{key}'")
            kw[key] = int(val) if key in ("seed", "node") else float(val)
    except ValueError:
        raise UsageError(f"--inject {spec}: expected TYPE@START[:DURATION][,value=V]"
                         "[,rate=R][,seed=S][,node=N]") from None
    return Injection(kind=kind.strip(), **kw)  # type: ignore[arg-type]


class Injector:
    """The faults of one run, applied by ``HilDrive`` at its tick."""

    def __init__(self, faults: tuple[Injection, ...], loop_hz: float) -> None:
        self.faults = faults
        self.loop_hz = loop_hz
        self.rng = random.Random(faults[0].seed if faults else 1)
        self._held: deque[tuple[int, int, bytes]] = deque()  # (release tick, id, data)
        self._history: deque[tuple[int, int, bytes]] = deque(maxlen=64)  # (tick, id, data)
        self._swap: list[tuple[int, bytes]] = []
        self._stuck: dict[str, float] = {}
        self.pristine: dict[tuple[int, int], bytes] = {}  # (tick, id) -> the frame as made
        self.forged_applied = 0  # third-party set points the drive took
        self.killed = ""  # "hil" or "controller" once a kill has happened

    def active(self, kind: str, tick: int) -> Injection | None:
        for f in self.faults:
            if f.kind != kind:
                continue
            t0 = round(f.start_s * self.loop_hz)
            t1 = t0 + max(1, round(f.duration_s * self.loop_hz))
            if t0 <= tick < t1:
                return f
        return None

    def _hit(self, f: Injection) -> bool:
        return f.rate >= 1.0 or self.rng.random() < f.rate

    # -- the drive's own frames ---------------------------------------------------------------
    def outgoing(self, hil: HilDrive, fid: int, data: bytes, feedback: bool) -> list[tuple[int,
                                                                                        bytes]]:
        """What actually goes on the bus for one frame the drive sends."""
        tick = hil.tick
        if feedback:
            self.pristine.setdefault((tick, fid), data)
            self._history.append((tick, fid, data))
        out: list[tuple[int, bytes]] = []
        while self._held and self._held[0][0] <= tick:
            _, hid, hdata = self._held.popleft()
            out.append((hid, hdata))
        if self.killed == "hil" or (f := self.active("kill_hil", tick)):
            self.killed = "hil"
            return []
        if not feedback:
            return [*out, (fid, data)]
        if (f := self.active("burst", tick)) or ((f := self.active("drop", tick))
                                                  and self._hit(f)):
            return out
        if (f := self.active("delay", tick)) and self._hit(f):
            self._held.append((tick + round(f.size), fid, data))
            return out
        if (f := self.active("corrupt", tick)) and self._hit(f):
            bad = bytearray(data)
            bit = self.rng.randrange(8 * len(bad))
            bad[bit // 8] ^= 1 << (bit % 8)
            return [*out, (fid, bytes(bad))]
        if (f := self.active("dlc", tick)) and self._hit(f):
            return [*out, (fid, data[:self.rng.randrange(len(data))])]
        if (f := self.active("reorder", tick)) and self._hit(f):
            self._swap.append((fid, data))
            return out  # sent after the next tick's frame
        out.append((fid, data))
        if self._swap and not self.active("reorder", tick):
            out.extend(self._swap)
            self._swap.clear()
        if (f := self.active("duplicate", tick)) and self._hit(f):
            out.append((fid, data))
        if (f := self.active("replay", tick)) and self._hit(f):
            old = [h for h in self._history if h[0] == tick - round(f.size) and h[1] == fid]
            if old:
                out.append((fid, old[0][2]))
        return out

    def third_party(self, hil: HilDrive) -> None:
        """Frames a stranger sends this tick: onto the bus, and into the drive as received."""
        tick = hil.tick
        ids, forge = hil.emulation.fault_ids(), hil.emulation.forge
        frames: list[can.Message] = []
        if (f := self.active("foreign", tick)) and self._hit(f):
            for fid in ids["feedback"]:
                n = self.rng.randrange(9)
                frames.append(message(fid, bytes(self.rng.randrange(256) for _ in range(n))))
        if f := self.active("flood", tick):
            frames += [message(0x000, bytes(8)) for _ in range(round(f.size))]
        if (f := self.active("forge", tick)) and self._hit(f):
            frames += [message(fid, data) for fid, data in forge(tick)]
        to_drive: list[can.Message] = []
        if (f := self.active("setpoint_forge", tick)) and self._hit(f):
            to_drive += [message(ids["setpoint"], data) for data in forge_setpoint(hil, f.size)]
        if (f := self.active("control_garbage", tick)) and self._hit(f):
            to_drive.append(message(ids["control"], bytes(self.rng.randrange(256)
                                                       for _ in range(2))))
        for msg in frames + to_drive:
            hil.bus.send(msg)
        for msg in to_drive:
            before = hil.pending
            hil.handle(msg)
            if hil.pending is not None and hil.pending is not before:
                self.forged_applied += 1

    # -- sensors and the drive itself -------------------------------------------------------
    def sensors(self, hil: HilDrive, s: Sensors) -> None:
        tick = hil.tick
        for kind, attr in (("stuck_motor", "motor_angle"), ("stuck_load", "load_angle")):
            if self.active(kind, tick):
                self._stuck.setdefault(kind, getattr(s, attr))
                setattr(s, attr, self._stuck[kind])
                if kind == "stuck_motor":
                    s.motor_speed = 0.0
        if f := self.active("jump", tick):
            s.motor_angle += f.size
        if f := self.active("current_saturation", tick):
            s.iq = max(-f.size, min(f.size, s.iq))
        if f := self.active("current_offset", tick):
            s.iq += f.size

    def drive(self, hil: HilDrive) -> bool:
        """Drive-level faults at this tick; False when the controller is gone (it sends
        nothing from now on)."""
        tick = hil.tick
        from hil.server import FAULT_OVERCURRENT

        if self.active("drive_fault", tick):
            hil.fault(FAULT_OVERCURRENT)  # the drive's own fault
        if self.active("drive_reset", tick):
            hil.reset()
        if self.killed == "controller" or self.active("kill_controller", tick):
            self.killed = "controller"
            return False
        return True


def forge_setpoint(hil: HilDrive, amps: float) -> list[bytes]:
    """A third party's Setpoint for this tick with a valid checksum and the right counter
    (the freshness is no secret: every Sync frame carries it)."""
    em = hil.emulation
    proto = getattr(em, "proto", None)
    if proto is None:
        return []
    return [proto.setpoint(amps, em.fresh)]
