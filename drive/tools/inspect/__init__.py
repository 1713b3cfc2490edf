"""What a user does first on a real bus: find the drives, watch them, switch them.

``BusView`` decodes a stream of frames (a live bus or a ``bus.log``) with the drive profiles'
own code: nodes are recognised by their heartbeats (ODrive), their Sync (jointsense) or, for
the MIT profile, by the replies on the host ID. Probing sends nothing that
could move a joint.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import can

from drive.bus import receive
from drive.profiles import make_profile
from drive.profiles.base import DriveProfile
from drive.profiles.odrive import AXIS_STATES, heartbeat_layout
from drive.protocol import NodeProtocol
from firmware_py.config import ControllerConfig

JS_TELEMETRY, JS_SYNC, OD_HEARTBEAT, OD_TORQUES = 0x05, 0x07, 0x01, 0x1C
TRUTH_BASE = 0x700  # HIL truth frames (drive.protocol.truth_ids)


@dataclass
class NodeView:
    """One drive seen on the bus."""

    profile: DriveProfile
    frames: int = 0
    first_s: float = math.nan
    last_s: float = math.nan
    per_id: dict[int, int] = field(default_factory=dict)
    torque_estimate: float = math.nan  # N m at the link (jointsense telemetry) or motor

    @property
    def key(self) -> tuple[str, int]:
        return self.profile.name, self.profile.node_id

    def rate_hz(self, fid: int) -> float:
        span = self.last_s - self.first_s
        return self.per_id.get(fid, 0) / span if span > 0 else math.nan

    def row(self) -> dict:
        p, fb, st = self.profile, self.profile.fb, self.profile.status
        rates = {f"{fid:#05x}": round(self.rate_hz(fid), 1) for fid in sorted(self.per_id)}
        return {"profile": p.name, "node": p.node_id, "firmware": st.firmware,
                "state": st.state, "errors": st.errors, "error_text": st.error_text,
                "motor_angle_rad": fb.motor_angle, "motor_speed_rad_s": fb.motor_speed,
                "iq_a": fb.iq, "torque_estimate_nm": self.torque_estimate,
                "frames": self.frames, "rates_hz": rates, "rejected": p.rejected}


def _profile(name: str, node: int, base: ControllerConfig, **drive) -> DriveProfile:
    cfg = replace(base, loop=replace(base.loop, node_id=node, use_load_encoder=True),
                  drive=replace(base.drive, profile=name, watchdog_confirmed=True, **drive))
    prof = make_profile(cfg)
    prof.check_rates = False  # a view judges nothing
    return prof


class BusView:
    """Per-node state from frames; ``profile`` restricts it to one drive protocol."""

    def __init__(self, cfg: ControllerConfig | None = None, profile: str | None = None) -> None:
        self.cfg = cfg or ControllerConfig()
        self.only = profile
        self.nodes: dict[tuple[str, int], NodeView] = {}
        self.unknown = 0  # frames no known drive explains
        self.truth = 0  # HIL truth frames seen
        self.malformed = 0  # frames no CAN bus carries (a log's garbage): counted, not read
        self.unreadable = 0  # datagrams the interface could not unpack: counted, not read
        self.requests = 0  # remote frames on 11-bit IDs: each marks its ID's next frame
        self._requested: set[int] = set()
        self._owner: dict[int, NodeView] = {}

    def _discover(self, msg: can.Message) -> NodeView | None:
        fid, dlc = msg.arbitration_id, len(msg.data)
        node, cmd = fid >> 5, fid & 0x1F
        if msg.is_remote_frame or msg.is_extended_id:
            return None
        found: DriveProfile | None = None
        # a frame that no drive of the profile sends (a stranger's) finds nothing; a
        # jointsense drive is found by its Sync (its heartbeat's CRC needs the Sync's count)
        if cmd == JS_SYNC and 1 <= node <= 31 and self.only in (None, "jointsense") \
                and NodeProtocol(node).verify("Sync", msg.data):
            found = _profile("jointsense", node, self.cfg)
        elif cmd == OD_HEARTBEAT and dlc == 8 and self.only in (None, "odrive") \
                and msg.data[4] in AXIS_STATES:
            found = _profile("odrive", node, self.cfg,
                             firmware=heartbeat_layout(msg.data) or "auto")
        elif self.only == "mit" and fid == self.cfg.drive.host_id and dlc in (7, 8):
            mit = msg.data[0]
            if 1 <= mit <= 127 and ("mit", mit) not in self.nodes:
                found = _profile("mit", mit, self.cfg)
        if found is None:
            return None
        view = self.nodes.setdefault((found.name, found.node_id), NodeView(found))
        if found.name != "mit":
            ids = set(found.rx_ids)
            if found.name == "jointsense":
                ids.add(found.node_id << 5 | JS_TELEMETRY)  # the controller's estimate
            for rx in ids:
                self._owner.setdefault(rx, view)
        return view

    def feed(self, msg: can.Message) -> None:
        """Take one frame; never raises on any content."""
        if not possible(msg):
            self.malformed += 1
            return
        fid = msg.arbitration_id
        if fid >= TRUTH_BASE and not msg.is_extended_id:
            self.truth += 1  # the HIL's ground truth: test instrumentation, no drive
            return
        if msg.is_remote_frame:
            if msg.is_extended_id:  # no drive here requests on a 29-bit ID: a stranger's
                self.unknown += 1
            else:  # a request: the next frame on fid is its answer (at most 2048 IDs)
                self.requests += 1
                self._requested.add(fid)
            return
        answer = fid in self._requested
        self._requested.discard(fid)
        view = self._owner.get(msg.arbitration_id)
        if view is None and self.only == "mit" and len(msg.data) >= 1:
            view = self.nodes.get(("mit", msg.data[0]))
        if view is None and not answer:
            view = self._discover(msg)
        if view is None:
            self.unknown += 1
            return
        t = float(msg.timestamp)
        if view.frames == 0:
            view.first_s = t
        view.last_s = t
        view.frames += 1
        view.per_id[msg.arbitration_id] = view.per_id.get(msg.arbitration_id, 0) + 1
        try:
            view.profile.feed(msg)
        except Exception:  # a view shows what it cannot decode, it never stops on it
            view.profile.rejected += 1
        p, cmd = view.profile, msg.arbitration_id & 0x1F
        if p.name == "odrive" and cmd == OD_TORQUES:
            view.torque_estimate = getattr(p, "torque_estimate", math.nan)
        elif p.name == "jointsense" and cmd == JS_TELEMETRY and len(msg.data) == 8:
            sig = p.proto.decode("Telemetry", msg.data)  # type: ignore[attr-defined]
            view.torque_estimate = float(sig["TorqueEstimate"])

    def feed_all(self, frames: Iterable[can.Message]) -> BusView:
        for msg in frames:
            self.feed(msg)
        return self

    def rows(self) -> list[dict]:
        return [self.nodes[k].row() for k in sorted(self.nodes)]


def possible(msg: can.Message) -> bool:
    """A frame a CAN bus can carry: an 11- or 29-bit ID, at most 8 data bytes (64 on CAN FD)
    and a finite time at or after 0."""
    t = msg.timestamp
    return (0 <= msg.arbitration_id < (1 << (29 if msg.is_extended_id else 11))
            and len(msg.data) <= (64 if msg.is_fd else 8)
            and isinstance(t, int | float) and math.isfinite(t) and t >= 0)


def switch(bus: can.BusABC, profile: DriveProfile, request: str, timeout: float) -> str:
    """Send ``request`` (enable, disable, clear_errors, estop) and read the drive's state back
    from its state reports until one shows the requested state, within ``timeout``: a report
    the drive sent before it took the request (already on the bus, or in the drive's send
    queue) says the old state, and a drive may take a few reports to switch. A request the
    profile holds for a feedback (``DriveProfile.due``) goes once one is complete. Returns a
    one-line confirmation; a drive that does not answer, or still reports another state at
    the timeout, is a DriveStateError."""
    from drive.errors import DriveStateError

    frames = getattr(profile, request)()
    if not frames:
        return f"{profile.name} node {profile.node_id}: nothing to send for {request}"
    seen = profile.status.heartbeats  # a later report (heartbeat, or MIT reply) answers
    for msg in frames:
        bus.send(msg)
    deadline = time.monotonic() + timeout
    st = profile.status
    while True:
        if st.heartbeats != seen:
            # a drive in fault has its stage off, which is what a disable asks for
            ok = {"enable": st.state == "enabled", "disable": st.state in ("disabled", "fault"),
                  "estop": st.state != "enabled", "clear_errors": st.errors == 0}[request]
            line = (f"{profile.name} node {profile.node_id}: {st.state}"
                    + (f", errors {st.error_text or st.errors}" if st.errors else ""))
            if ok:
                return line
        left = deadline - time.monotonic()
        msg, bad = receive(bus, left) if left > 0 else (None, 0)
        profile.rejected += bad
        if msg is None:
            if st.heartbeats != seen:
                raise DriveStateError(f"{line} {timeout:g} s after "
                                      f"{request.replace('_', '-')}")
            raise DriveStateError(f"{profile.name} node {profile.node_id} sent no state report "
                                  f"within {timeout:g} s after {request} ({profile.waiting_for()})")
        if msg.arbitration_id in profile.rx_ids:
            try:
                complete = profile.feed(msg)
            except Exception:
                profile.rejected += 1
                continue
            if complete:
                for out in profile.due():  # a request held for the drive's freshness
                    bus.send(out)


def table(rows: list[dict], title: str = "") -> object:
    """A rich Table of ``rows``."""
    from rich.table import Table

    t = Table(title=title or None)
    for col in ("profile", "node", "firmware", "state", "errors", "angle rad", "speed rad/s",
                "iq A", "frames", "rates Hz"):
        t.add_column(col)
    for r in rows:
        errors = r["error_text"] or (str(r["errors"]) if r["errors"] else "-")
        t.add_row(r["profile"], str(r["node"]), r["firmware"] or "-", r["state"], errors,
                  f"{r['motor_angle_rad']:.3f}", f"{r['motor_speed_rad_s']:.2f}",
                  f"{r['iq_a']:.2f}", str(r["frames"]),
                  " ".join(f"{k}:{v:g}" for k, v in r["rates_hz"].items()))
    return t
