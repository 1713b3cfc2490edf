"""The udp_multicast bus without its own frames (``drive.bus.MulticastBus``)."""

from __future__ import annotations

from collections import deque

from drive.bus import _EchoFilter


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
        return (self.queue.popleft(), ("127.0.0.1", 43113), 0.0) if self.queue else None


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
