"""The udp_multicast bus without its own frames (``drive.bus.MulticastBus``)."""

from __future__ import annotations

import struct
import time
from collections import deque

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from drive.bus import MulticastBus, _EchoFilter


class LoopbackGroup:
    """A multicast socket as the kernel gives it: every datagram sent comes back to the
    sender too, in order; a peer's datagrams are queued with ``peer``."""

    def __init__(self) -> None:
        self.queue: deque[bytes] = deque()
        self.lose = False  # drop the next echo (a full receive buffer)

    def send(self, data: bytes, timeout: float | None = None) -> None:
        if self.lose:
            self.lose = False
            return
        self.queue.append(data)

    def peer(self, data: bytes) -> None:
        self.queue.append(data)

    def recv(self, timeout: float | None = None):
        self.waits += 1
        return (self.queue.popleft(), ("127.0.0.1", 43113), 0.0) if self.queue else None

    waits = 0  # reads that went through python-can's select


class StampedGroup(LoopbackGroup):
    """The same group with the kernel's receive stamps: its queue is also readable at once."""

    timestamp_nanosecond = True
    max_buffer = 4096
    received_ancillary_buffer_size = 32
    received_timestamp_struct = "@ll"

    def __init__(self) -> None:
        super().__init__()
        self._socket = self

    def recvmsg(self, bufsize: int, ancbufsize: int, flags: int = 0):
        if not self.queue:
            raise BlockingIOError
        stamp = struct.pack("@ll", 1700000000, 250_000_000)
        return self.queue.popleft(), [(1, 35, stamp)], 0, ("127.0.0.1", 43113)


def test_own_frames_are_dropped_and_the_peers_kept_in_order() -> None:
    sock = LoopbackGroup()
    bus = _EchoFilter(sock)
    bus.send(b"mine-1")
    sock.peer(b"peer-1")
    bus.send(b"mine-2")
    bus.send(b"mine-2")  # the same frame twice: both echoes go
    sock.peer(b"peer-2")
    got = []
    while (r := bus.recv(0.0)) is not None:
        got.append(r[0])
    assert got == [b"peer-1", b"peer-2"]
    sock.peer(b"mine-1")  # a peer's frame equal to one of ours already echoed is kept
    assert bus.recv(0.0)[0] == b"mine-1"


def test_a_lost_echo_is_forgotten_after_the_depth() -> None:
    sock = LoopbackGroup()
    bus = _EchoFilter(sock, depth=4)
    sock.lose = True
    bus.send(b"lost")
    for k in range(4):
        bus.send(b"x%d" % k)
    while bus.recv(0.0) is not None:
        pass
    sock.peer(b"lost")  # four frames later the filter no longer waits for that echo
    assert bus.recv(0.0)[0] == b"lost"


def test_a_queued_datagram_is_read_at_once_with_its_kernel_stamp() -> None:
    sock = StampedGroup()
    bus = _EchoFilter(sock)
    bus.send(b"mine")
    sock.peer(b"peer")
    data, _, stamp = bus.recv(0.01)
    assert data == b"peer" and stamp == pytest.approx(1700000000.25)
    assert sock.waits == 0  # no select for a datagram already there
    assert bus.recv(0.0) is None and sock.waits == 1  # an empty queue waits python-can's way


def _bus_on(group: LoopbackGroup) -> MulticastBus:
    bus = MulticastBus.__new__(MulticastBus)  # the receive path alone, on a fake group
    bus._multicast = _EchoFilter(group)
    bus._can_protocol = can.CanProtocol.CAN_20
    return bus


def test_the_bus_unpacks_the_python_can_wire_format_and_refuses_garbage() -> None:
    sock = StampedGroup()
    bus = _bus_on(sock)
    sent = can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)
    sock.peer(pack_message(sent))
    msg, filtered = bus._recv_internal(0.0)
    assert not filtered and msg.equals(sent, timestamp_delta=None)
    assert msg.timestamp == pytest.approx(1700000000.25)
    for junk in (b"\xff\x00garbage", pack_message(sent)[:-3], b""):
        sock.peer(junk)
        with pytest.raises(can.CanOperationError, match="could not unpack"):
            bus._recv_internal(0.0)
    fd = can.Message(arbitration_id=0x181, data=bytes(12), is_fd=True, is_extended_id=False)
    sock.peer(pack_message(fd))
    assert bus._recv_internal(0.0) == (None, False)  # an FD frame on a classic bus is dropped


class LateGroup(StampedGroup):
    """A stamped group whose peer's datagram is queued only after ``polls`` empty reads."""

    def __init__(self, polls: int) -> None:
        super().__init__()
        self.polls = polls

    def recvmsg(self, bufsize: int, ancbufsize: int, flags: int = 0):
        if self.polls > 0:
            self.polls -= 1
            if self.polls == 0:
                self.peer(b"late")
        return super().recvmsg(bufsize, ancbufsize, flags)


def test_a_spinning_wait_takes_a_late_datagram_without_a_select() -> None:
    still = _EchoFilter(LateGroup(polls=50))
    assert still.recv(0.01) is None and still._socket.waits == 1  # no spin: the select
    spun = _EchoFilter(LateGroup(polls=50))
    spun.spin_s = 10.0
    data, _, _ = spun.recv(10.0)
    assert data == b"late" and spun._socket.waits == 0


def test_a_spin_ends_at_the_wait_s_timeout_and_never_on_a_poll() -> None:
    bus = _EchoFilter(LateGroup(polls=10**9))
    bus.spin_s = 60.0
    t0 = time.monotonic()
    assert bus.recv(0.02) is None
    assert time.monotonic() - t0 < 5.0 and bus._socket.waits == 1
    bus.recv(0.0)  # a poll (timeout 0) reads the queue once and does not spin
    assert bus._socket.waits == 2 and bus._socket.polls > 10**9 - 10**6


def test_set_spin_reaches_a_multicast_bus_and_leaves_other_buses_alone() -> None:
    from drive.bus import set_spin

    bus = _bus_on(StampedGroup())
    set_spin(bus, 5e-4)
    assert bus._multicast.spin_s == 5e-4
    other = can.Bus(interface="virtual", channel="spin-test")
    try:
        set_spin(other, 5e-4)
        assert not hasattr(other, "_multicast")
    finally:
        other.shutdown()
