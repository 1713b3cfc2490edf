"""``jointsense drive``: probe, monitor (live and from a bus.log) and the switch commands,
against HIL drives running on the wall clock in a thread on a shared virtual bus."""

from __future__ import annotations

import json
import threading
import time
import uuid
from dataclasses import replace

import can
import pytest

from drive.cli import main
from hil.params import PlantParams
from hil.server import HilDrive


class FreeRunningDrive(threading.Thread):
    """A HIL drive ticking at 1 kHz on the wall clock until stopped (no controller needed)."""

    def __init__(self, channel: str, profile: str, node: int, **drive) -> None:
        super().__init__(daemon=True)
        p = PlantParams()
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.hil = HilDrive(self.bus, replace(p, drive=replace(p.drive, profile=profile,
                                                               **drive)), node)
        self.hil.realtime = True
        self.stop = threading.Event()
        self.ticked = threading.Condition()  # notified after every tick

    def run(self) -> None:
        t0 = time.perf_counter()
        k = 0
        while not self.stop.is_set():
            self.hil.publish()
            while (msg := self.bus.recv(timeout=0.0)) is not None:
                self.hil.handle(msg)
            self.hil.advance()
            with self.ticked:
                self.ticked.notify_all()
            k += 1
            time.sleep(max(0.0, t0 + k * 1e-3 - time.perf_counter()))  # its 1 kHz clock

    def __enter__(self) -> FreeRunningDrive:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.join()
        self.bus.shutdown()


def _channel() -> str:
    return f"drive-tools-{uuid.uuid4().hex}"


def test_probe_lists_every_drive_without_moving_it(capsys) -> None:
    ch = _channel()
    with FreeRunningDrive(ch, "odrive", 3, firmware="0.6") as a, \
            FreeRunningDrive(ch, "odrive", 4, firmware="0.5") as b, \
            FreeRunningDrive(ch, "jointsense", 2) as c:
        assert main(["drive", "probe", "-i", "virtual", "-c", ch, "--json"]) == 0
        moved = [d.hil.status.state for d in (a, b, c)]
    nodes = {(n["profile"], n["node"]): n for n in json.loads(capsys.readouterr().out)["nodes"]}
    assert set(nodes) == {("odrive", 3), ("odrive", 4), ("jointsense", 2)}
    assert nodes[("odrive", 3)]["firmware"] == "0.6.11"  # from Get_Version
    assert nodes[("odrive", 4)]["firmware"] == "0.5"  # from the heartbeat layout
    assert all(n["state"] == "disabled" for n in nodes.values())
    assert moved == [0, 0, 0]  # every drive still disabled: the probe enabled nothing


def _ticks(d: FreeRunningDrive, n: int) -> None:
    """Wait until the free-running drive has ticked ``n`` more times."""
    until = d.hil.tick + n
    with d.ticked:
        assert d.ticked.wait_for(lambda: d.hil.tick >= until, timeout=10.0)


@pytest.mark.parametrize("profile", ["odrive", "mit"])
def test_enable_disable_estop_clear_read_back(profile, capsys) -> None:
    ch = _channel()
    with FreeRunningDrive(ch, profile, 1, watchdog=False) as d:
        base = ["-i", "virtual", "-c", ch, "--drive", profile, "--node", "1"]
        assert main(["drive", "enable", *base]) == 0
        assert "node 1: enabled" in capsys.readouterr().out
        assert d.hil.status.state == 1
        assert main(["drive", "disable", *base]) == 0
        assert "node 1: disabled" in capsys.readouterr().out
        assert main(["drive", "estop", *base]) == 0
        out = capsys.readouterr().out
        if profile == "odrive":
            assert "fault, errors ESTOP_REQUESTED" in out
            assert main(["drive", "enable", *base]) == 2  # refused while latched
            assert "expected" not in capsys.readouterr().out
            assert main(["drive", "disable", *base]) == 0  # in fault, the stage is off
            assert "node 1: fault, errors ESTOP_REQUESTED" in capsys.readouterr().out
            assert main(["drive", "clear-errors", *base]) == 0
            assert "node 1: disabled" in capsys.readouterr().out


def test_jointsense_hosts_one_after_another_are_taken(capsys) -> None:
    """Each command is its own host process, counting from 1: the drive takes a stop from
    any host, and a new host's opening once the last has been quiet for a watchdog period."""
    ch = _channel()
    with FreeRunningDrive(ch, "jointsense", 1) as d:
        base = ["-i", "virtual", "-c", ch, "--drive", "jointsense", "--node", "1"]
        assert main(["drive", "clear-errors", *base]) == 0
        assert main(["drive", "estop", *base]) == 0
        _ticks(d, d.hil.status.watchdog_ticks)
        assert main(["drive", "clear-errors", *base]) == 0
        assert d.hil.status.bad_frames == 0
    assert capsys.readouterr().out.count("jointsense node 1: disabled") == 3


def test_a_drive_that_never_answers_is_named_within_the_timeout(capsys) -> None:
    ch = _channel()
    t0 = time.monotonic()
    assert main(["drive", "enable", "-i", "virtual", "-c", ch, "--drive", "odrive",
                 "--node", "7", "--timeout", "0.5"]) == 2
    assert time.monotonic() - t0 < 1.0
    err = capsys.readouterr().err
    assert "odrive node 7 sent no state report within 0.5 s after enable" in err


def test_monitor_finds_a_jointsense_drive_by_its_sync(tmp_path, capsys) -> None:
    """A jointsense drive's frames are checked against the tick count its Sync gives: a log
    with its Sync frames lists it with its state; one without them lists no drive, and
    counts every frame as of no known drive, never reading one as the drive's state."""
    assert main(["demo", "--out", str(tmp_path)]) == 0
    log = tmp_path / "bus.log"
    capsys.readouterr()
    assert main(["drive", "monitor", "--log", str(log), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    row = out["nodes"][0]
    assert row["profile"] == "jointsense" and row["rejected"] == 0
    assert row["state"] == "enabled" and row["motor_angle_rad"] != 0.0  # its last heartbeat
    lines = log.read_text().splitlines(True)
    log.write_text("".join(f for f in lines if " 027#" not in f))
    assert main(["drive", "monitor", "--log", str(log), "--json"]) == 0
    cut = json.loads(capsys.readouterr().out)
    assert cut["nodes"] == [] and cut["unknown_frames"] == row["frames"] + out[
        "unknown_frames"] - sum(" 027#" in f for f in lines)


def test_monitor_decodes_a_bus_log(tmp_path, capsys) -> None:
    assert main(["demo", "--drive", "odrive", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert main(["drive", "monitor", "--log", str(tmp_path / "bus.log"), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["nodes"]
    assert len(rows) == 1 and rows[0]["profile"] == "odrive" and rows[0]["node"] == 1
    assert rows[0]["rates_hz"]["0x029"] == pytest.approx(1000.0, rel=0.01)  # sim-time stamps
    assert rows[0]["state"] == "enabled" and rows[0]["errors"] == 0
    # frames no bus carries (a nan or negative time, 9 data bytes) are counted, never read
    log = tmp_path / "bus.log"
    clean = log.read_text()
    log.write_text(clean + "(nan) can0 029#0000803F00000000 R\n(-1.0) can0 029#00 R\n"
                   "(1.0) can0 029#001122334455667788 R\n"
                   + next(f for f in reversed(clean.splitlines(True)) if " 029#" in f))
    assert main(["drive", "monitor", "--log", str(log), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["malformed_frames"] == 3
    assert out["nodes"][0]["frames"] == rows[0]["frames"] + 1  # the clean frame appended


@pytest.mark.parametrize("argv", [["drive", "probe", "--seconds", "nan"],
                                  ["drive", "monitor", "--log", "/nonexistent/bus.log"],
                                  ["drive", "enable", "--drive", "odrive"]])
def test_drive_tools_bad_input(argv, capsys) -> None:
    assert main(argv) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("extra, expect", [
    (["--node", "999"], "--node 999: jointsense node IDs are 1..31"),
    (["--node", "40"], "--node 40: jointsense node IDs are 1..31"),
    (["--drive", "odrive", "--node", "64"], "--node 64: odrive node IDs are 0..63"),
    (["--drive", "mit", "--node", "0"], "--node 0: mit node IDs are 1..127")])
def test_a_node_flag_is_judged_by_the_profiles_range(extra, expect, capsys) -> None:
    assert main(["drive", "enable", "-i", "virtual", "-c", "nodes", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0]  # was the config's 0..127, "loop.node_id"


def test_a_damaged_bus_log_names_where_it_broke(tmp_path, capsys) -> None:
    log = tmp_path / "bus.log"
    log.write_text("(1.000000) can0 181#0102\n(1.001000) can0 181#ZZ\n")
    assert main(["drive", "monitor", "--log", str(log)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "after frame 1: not a frame python-can's log readers take" in err[0]
    log.write_bytes(bytes(range(128, 256)))
    assert main(["drive", "monitor", "--log", str(log)]) == 2  # was a UnicodeDecodeError
    assert "not a frame" in capsys.readouterr().err


class Garbled:
    """A bus whose interface cannot unpack its first ``bad`` datagrams (a foreign sender on
    the multicast port: python-can raises CanOperationError), then reads the drives' frames."""

    def __init__(self, bus: can.BusABC, bad: int) -> None:
        self.bus, self.bad = bus, bad

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.bad:
            self.bad -= 1
            raise can.CanOperationError("could not unpack received message")
        return self.bus.recv(timeout)

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def shutdown(self) -> None:
        self.bus.shutdown()


def test_unreadable_datagrams_are_counted_by_probe_and_skipped_by_enable(monkeypatch,
                                                                        capsys) -> None:
    """They had ended probe and monitor in a traceback, and enable and estop (whose frames
    were already out) in "cannot send on the bus"."""
    import drive.cli.drive as drive_cli

    ch = _channel()
    monkeypatch.setattr(drive_cli, "open_bus",
                        lambda config: Garbled(can.Bus(interface="virtual", channel=ch), 2))
    with FreeRunningDrive(ch, "odrive", 3, watchdog=False) as d:
        assert main(["drive", "probe", "-i", "virtual", "-c", ch, "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["unreadable_datagrams"] == 2 and out["nodes"][0]["node"] == 3
        base = ["-i", "virtual", "-c", ch, "--drive", "odrive", "--node", "3"]
        assert main(["drive", "enable", *base]) == 0
        assert "node 3: enabled" in capsys.readouterr().out and d.hil.status.state == 1


class StaleFirst:
    """A bus on which, once the request is out, the first frame read is a state report the
    drive sent before it took the request (on the bus already, or in its send queue)."""

    def __init__(self, bus: can.BusABC, stale: can.Message) -> None:
        self.bus, self.stale, self.sent = bus, stale, False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.sent and self.stale is not None:
            msg, self.stale = self.stale, None
            return msg
        return self.bus.recv(timeout)

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)
        self.sent = True

    def shutdown(self) -> None:
        self.bus.shutdown()


def test_a_state_report_from_before_the_request_is_not_its_answer(monkeypatch, capsys) -> None:
    """`drive enable` had read the first heartbeat after its frames went out as the answer;
    one the drive sent before it took them says "disabled", and enable failed ("disabled
    after enable") on a drive that was enabled a tick later. It now reads the reports until
    one shows the requested state, within --timeout."""
    import drive.cli.drive as drive_cli

    ch = _channel()
    with FreeRunningDrive(ch, "odrive", 3, watchdog=False) as d:
        with can.Bus(interface="virtual", channel=ch) as bus:
            stale = None
            while stale is None:  # the drive's own heartbeat, disabled (within 1 s)
                msg = bus.recv(1.0)
                assert msg is not None, "no heartbeat from the drive"
                if msg.arbitration_id == (3 << 5 | 0x01):
                    stale = msg
        monkeypatch.setattr(drive_cli, "open_bus", lambda config: StaleFirst(
            can.Bus(interface="virtual", channel=ch), stale))
        base = ["-i", "virtual", "-c", ch, "--drive", "odrive", "--node", "3"]
        assert main(["drive", "enable", *base]) == 0
        assert "node 3: enabled" in capsys.readouterr().out and d.hil.status.state == 1


def test_a_monitor_stopped_by_sigterm_prints_what_it_saw_and_exits_143(monkeypatch,
                                                                       capsys) -> None:
    import drive.cli.drive as drive_cli
    from drive.errors import Terminated

    listen = drive_cli._listen

    def stopped(bus: can.BusABC, view: object, duration: float) -> None:
        for _ in range(200):  # until the drive's first heartbeat is in (at most 10 s)
            listen(bus, view, 0.05)
            if view.nodes:
                break
        raise Terminated()

    monkeypatch.setattr(drive_cli, "_listen", stopped)
    ch = _channel()
    with FreeRunningDrive(ch, "jointsense", 2):
        assert main(["drive", "monitor", "-i", "virtual", "-c", ch, "--json"]) == 143
    out = json.loads(capsys.readouterr().out)
    assert out["stopped"] == "SIGTERM" and [n["node"] for n in out["nodes"]] == [2]


def test_a_strangers_heartbeat_shaped_frame_lists_no_drive() -> None:
    """One random 8-byte frame on an ODrive heartbeat ID had been listed as an ODrive node;
    a jointsense Sync must pass its CRC and an ODrive heartbeat carry a known axis state."""
    from drive.protocol import NodeProtocol
    from drive.tools.inspect import BusView

    view = BusView()
    for fid, data in (((46 << 5) | 0x01, bytes([7, 1, 2, 3, 200, 9, 9, 9])),  # state 200
                      ((3 << 5) | 0x07, bytes(5))):  # a jointsense node 3 Sync, checksum wrong
        view.feed(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    assert view.nodes == {} and view.unknown == 2
    proto = NodeProtocol(3)
    good = proto.sync(7)
    view.feed(can.Message(arbitration_id=proto.ids["Sync"], data=good, is_extended_id=False))
    for node, state in ((46, 1), (47, 11)):  # idle, and homing (every state the DBC names)
        view.feed(can.Message(arbitration_id=(node << 5) | 0x01,
                              data=bytes([0, 0, 0, 0, state, 0, 0, 0]), is_extended_id=False))
    assert set(view.nodes) == {("jointsense", 3), ("odrive", 46), ("odrive", 47)}


def test_a_flood_of_requests_on_strangers_ids_is_counted_and_holds_no_memory() -> None:
    """A remote frame marks its ID's next frame as an answer. Requests on 29-bit IDs (no drive
    here uses one) had each been kept, so a flood of them on distinct IDs grew without bound;
    they are now strangers' frames, counted. Requests on 11-bit IDs are counted as requests
    (they had been counted nowhere)."""
    from drive.tools.inspect import BusView

    view = BusView()
    for fid in range(0x1000, 0x1000 + 5000):
        view.feed(can.Message(arbitration_id=fid, is_extended_id=True, is_remote_frame=True))
    for fid in range(5000):  # on 11-bit IDs: at most one mark per ID
        view.feed(can.Message(arbitration_id=fid & 0x7FF, is_extended_id=False,
                              is_remote_frame=True))
    assert view.unknown == 5000 and view.nodes == {}
    assert view.requests + view.truth == 5000  # the HIL's truth IDs (0x700 up) are its own
    assert len(view._requested) <= 0x800
