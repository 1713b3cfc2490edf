"""Opening a python-can bus the python-can way: ``-i/-c/-b`` flags, environment, config files."""

from __future__ import annotations

import argparse
import uuid
from typing import Any

import can
import can.cli

from drive.errors import BusError

MULTICAST_CHANNEL = "239.74.163.2"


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


def open_bus(config: dict[str, Any]) -> can.BusABC:
    """Open the bus; every failure becomes a one-line BusError."""
    try:
        return can.Bus(**config)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        name = f"{config.get('interface')}:{config.get('channel')}"
        raise BusError(f"cannot open bus {name}: {exc}") from None


def virtual_pair() -> tuple[can.BusABC, can.BusABC]:
    """Two ends of a fresh in-process virtual bus (controller, HIL)."""
    channel = f"jointsense-{uuid.uuid4().hex}"
    return (can.Bus(interface="virtual", channel=channel),
            can.Bus(interface="virtual", channel=channel))


def describe(config: dict[str, Any] | None) -> str:
    """A short human name of the bus."""
    if config is None:
        return "virtual (in-process)"
    return f"{config.get('interface')}:{config.get('channel', '')}"
