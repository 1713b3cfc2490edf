"""Opening a python-can bus the python-can way: ``-i/-c/-b`` flags, environment, config files."""

from __future__ import annotations

import argparse
import logging
import socket
import struct
import time
import uuid
from collections import Counter, deque
from queue import Empty, SimpleQueue
from typing import Any

import can
import can.cli
from can.interfaces.udp_multicast import UdpMulticastBus

from drive.errors import BusError

MULTICAST_CHANNEL = "239.74.163.2"
LOCKSTEP_SPIN_S = 5e-4  # a lockstep peer answers within this (its step); a wake-up costs 45-70 us


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """python-can's own bus flags (``-i``, ``-c``, ``-b``, ...)."""
    can.cli.add_bus_arguments(parser)


def bus_config(args: argparse.Namespace) -> dict[str, Any] | None:
    """The bus named by flags, else by python-can's environment or config files, else None."""
    config: dict[str, Any] = {}
    for key in ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing"):
        if key in args:
            config[key] = getattr(args, key)
    config.update(getattr(args, "bus_kwargs", {}) or {})
    if "interface" not in config:
        try:
            loaded = can.util.load_config(config=config)
        except (can.CanInterfaceNotImplementedError, ValueError, KeyError):
            loaded = {}
        if not loaded.get("interface"):
            if "channel" in config:
                raise BusError("a channel was given without an interface (-i)")
            return None
        config = dict(loaded)
    if config["interface"] == "udp_multicast":
        config.setdefault("channel", MULTICAST_CHANNEL)
        config.setdefault("hop_limit", 0)  # keep every datagram on this host
    return config


def bus_argv(config: dict[str, Any]) -> list[str]:
    """The flags (``-i``, ``-c``, ``-b``) that name ``config``'s bus to another jointsense
    command."""
    argv = ["-i", str(config["interface"])]
    if config.get("channel") is not None:
        argv += ["-c", str(config["channel"])]
    if config.get("bitrate"):
        argv += ["-b", str(config["bitrate"])]
    return argv


def open_bus(config: dict[str, Any]) -> can.BusABC:
    """Open the bus; every failure becomes a one-line BusError (python-can's own warnings
    while it opens, such as a backend's missing module, are left to that line)."""
    log = logging.getLogger("can")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        if config.get("interface") == "udp_multicast":  # python-can's config rules, our class
            loaded = can.util.load_config(config=dict(config))
            return MulticastBus(**{k: v for k, v in loaded.items() if k != "interface"})
        return can.Bus(**config)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        name = f"{config.get('interface')}:{config.get('channel')}"
        why = ("it needs a channel (-c)" if isinstance(exc, TypeError)
               and "'channel'" in str(exc) else exc)
        raise BusError(f"cannot open bus {name}: {why}") from None
    finally:
        log.setLevel(level)


class _EchoFilter:
    """The datagram socket of a udp_multicast bus (python-can's), less the datagrams it sent
    itself; a datagram already queued is read without a ``select`` first. With ``spin_s``, a
    wait polls the queue for up to that long before it sleeps in the ``select``: a lockstep
    peer's answer is due within its step, and each wake-up from a sleep costs 45 to 70 us."""

    def __init__(self, group: Any, depth: int = 256) -> None:
        self.spin_s = 0.0
        self._socket = group
        self._sent: deque[bytes] = deque()
        self._pending: Counter[bytes] = Counter()
        self._depth = depth  # echoes lost (no back-pressure) are forgotten after this many
        # the queued-datagram read needs the kernel's receive stamp in the message
        self._raw = group._socket if getattr(group, "timestamp_nanosecond", False) else None

    def send(self, data: bytes, timeout: float | None = None) -> None:
        if len(self._sent) >= self._depth:
            self._forget(self._sent.popleft())
        self._sent.append(data)
        self._pending[data] += 1
        self._socket.send(data, timeout)

    def _forget(self, data: bytes) -> None:
        self._pending[data] -= 1
        if self._pending[data] <= 0:
            del self._pending[data]

    def _queued(self) -> tuple[bytes, Any, float] | None:
        """A datagram already in the socket's queue (data, sender, receive time), else None."""
        if self._raw is None:
            return None
        try:
            data, anc, _, sender = self._raw.recvmsg(self._socket.max_buffer,
                                                     self._socket.received_ancillary_buffer_size,
                                                     socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            raise can.CanOperationError(f"failed to read the multicast socket: {exc}") from exc
        if len(anc) != 1:
            raise can.CanOperationError("a datagram without its receive timestamp")
        sec, nsec = struct.unpack(self._socket.received_timestamp_struct, anc[0][2])
        return data, sender, sec + nsec * 1e-9

    def recv(self, timeout: float | None = None) -> Any:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            got = self._queued()
            if got is None and self.spin_s > 0.0 and timeout != 0.0 and self._raw is not None:
                spin = time.monotonic() + self.spin_s
                if deadline is not None:
                    spin = min(spin, deadline)
                while got is None and time.monotonic() < spin:
                    got = self._queued()
            if got is None:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                got = self._socket.recv(left)  # wait for one (python-can's select, recvmsg)
            if not got or got[0] not in self._pending:
                return got
            self._forget(got[0])  # our own frame, looped back by the group
            self._sent.remove(got[0])

    def fileno(self) -> int:
        return self._socket.fileno()

    def shutdown(self) -> None:
        self._socket.shutdown()


class MulticastBus(UdpMulticastBus):
    """python-can's ``udp_multicast`` bus (its wire format and sockets) that does not receive
    its own frames, as ``receive_own_messages=False`` says (python-can 4.6 loops them back to
    the sender): they are dropped by their bytes before they are unpacked, which halves the
    datagrams a HIL and a controller each unpack per tick. A frame already queued is read at
    once, without a ``select``. python-can's own receive unpacks what the filter returns (a
    datagram it cannot unpack is one ``CanOperationError``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._multicast = _EchoFilter(self._multicast)


def set_spin(bus: can.BusABC, seconds: float) -> None:
    """Poll for up to ``seconds`` before each blocking receive (a multicast bus; others
    ignore it). For lockstep waits only: in real time the peer's frame is up to a period
    away, and a spin under SCHED_FIFO spends the kernel's real-time budget."""
    if isinstance(bus, MulticastBus):
        bus._multicast.spin_s = seconds


class PairBus(can.BusABC):
    """One end of an in-process pair of buses, as python-can's ``virtual`` bus behaves for
    two ends (the receiver gets is_rx, the channel and the arrival time; no echo) but without
    its deep copy: the receiver gets a new header over the sender's payload. A frame is not
    to be changed once sent."""

    def __init__(self, channel: str, inbox: SimpleQueue, outbox: SimpleQueue,
                 **kwargs: Any) -> None:
        self.channel_info = f"in-process pair {channel}"
        self._channel = channel
        self._inbox = inbox
        self._outbox = outbox
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("Cannot operate on a closed bus")
        self._outbox.put(can.Message(  # positional: Message's own order, for speed
            time.time(), msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
            msg.is_error_frame, self._channel, msg.dlc, msg.data, msg.is_fd, True,
            msg.bitrate_switch, msg.error_state_indicator))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """``BusABC.recv``; with no filter set, without its per-frame debug log call."""
        if self._filters:
            return super().recv(timeout)
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            if timeout is not None and timeout <= 0:
                return self._inbox.get_nowait(), False
            return self._inbox.get(timeout=timeout), False
        except Empty:
            return None, False


def virtual_pair() -> tuple[can.BusABC, can.BusABC]:
    """Two ends of a fresh in-process bus (controller, HIL)."""
    channel = f"jointsense-{uuid.uuid4().hex}"
    a, b = SimpleQueue(), SimpleQueue()
    return PairBus(channel, a, b), PairBus(channel, b, a)


def describe(config: dict[str, Any] | None) -> str:
    """A short human name of the bus."""
    if config is None:
        return "virtual (in-process)"
    return f"{config.get('interface')}:{config.get('channel', '')}"


def receive(bus: can.BusABC, timeout: float) -> tuple[can.Message | None, int]:
    """One frame within ``timeout`` (None: none came), and the datagrams the interface could
    not unpack on the way (counted by the caller, never raised)."""
    deadline = time.monotonic() + timeout
    bad = 0
    while True:
        try:
            return bus.recv(timeout=max(0.0, deadline - time.monotonic())), bad
        except can.CanOperationError:
            bad += 1
