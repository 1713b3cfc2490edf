"""Drive profiles: one module and one DBC per protocol the host can speak.

``jointsense`` (``dbc/jointsense.dbc``), ``odrive`` (ODrive CAN Simple, ``dbc/odrive-0.5.dbc``
and ``dbc/odrive-0.6.dbc``) and ``mit`` (the mini-cheetah / CubeMars "MIT mode" frame,
``dbc/mit.dbc``). The step and the observers never see which one is in use.
"""

from __future__ import annotations

import argparse
import importlib
from dataclasses import replace
from typing import Any

from drive.errors import ConfigError
from drive.profiles.base import DriveProfile, needs_torque_sensor
from firmware_py.config import ControllerConfig

PROFILES = {"jointsense": "drive.profiles.jointsense:JointsenseProfile",
            "odrive": "drive.profiles.odrive:ODriveProfile",
            "mit": "drive.profiles.mit:MitProfile"}


def profile_class(name: str) -> type[DriveProfile]:
    """The profile class of ``name``; an unknown name is a ConfigError."""
    try:
        module, cls = PROFILES[name].split(":")
    except KeyError:
        raise ConfigError(f"unknown drive profile '{name}' (choose from "
                          f"{', '.join(PROFILES)})") from None
    return getattr(importlib.import_module(module), cls)


def for_profile(cfg: ControllerConfig, name: str | None = None) -> ControllerConfig:
    """``cfg`` with the drive profile ``name`` (default: its own) and that profile's sensor set:
    a profile without a load encoder runs the motor-encoder-only configuration."""
    if name is not None:
        cfg = replace(cfg, drive=replace(cfg.drive, profile=name))
    cls = profile_class(cfg.drive.profile)
    if cfg.loop.use_load_encoder and not cls.has_load_encoder:
        cfg = replace(cfg, loop=replace(cfg.loop, use_load_encoder=False))
    if needs_torque_sensor(cfg) and not cls.has_torque_sensor:
        raise ConfigError(f"controller '{cfg.controller.kind}' closes its loop on a torque "
                          f"sensor, which the {cls.name} profile does not carry")
    if cfg.observer.phase_current_n and not cls.has_phase_current:
        raise ConfigError(f"observer.phase_current_n needs the phase current, which the "
                          f"{cls.name} profile does not carry")
    return cfg


def make_profile(cfg: ControllerConfig) -> DriveProfile:
    """The configured profile for ``cfg.loop.node_id``."""
    return profile_class(cfg.drive.profile)(cfg)


def add_drive_arguments(parser: argparse.ArgumentParser, hil: bool = False) -> None:
    """``--drive``, ``--firmware``, ``--actuator`` (checked when applied, one line on error)."""
    where = "the HIL emulates" if hil else "the controller speaks"
    parser.add_argument("--drive", metavar="PROFILE",
                        help=f"the drive protocol {where}: {', '.join(PROFILES)} "
                             "(default: the config's [drive] profile, else jointsense)")
    parser.add_argument("--firmware", metavar="V", help="odrive: CAN Simple of firmware 0.5 "
                        "(0.5.6) or 0.6" + ("" if hil else "; default: detected"))
    parser.add_argument("--actuator", metavar="MODEL",
                        help="mit: the actuator model (drive/profiles/actuators.toml)")


def drive_overrides(args: argparse.Namespace, current: Any, firmwares: tuple[str, ...]) -> Any:
    """``current`` (a controller or HIL ``[drive]`` table) with the command line's choices."""
    changes: dict[str, Any] = {}
    if args.drive is not None:
        profile_class(args.drive)  # an unknown name is one line
        changes["profile"] = args.drive
    if args.firmware is not None:
        if args.firmware not in firmwares:
            raise ConfigError(f"unknown firmware '{args.firmware}' (choose from "
                              f"{', '.join(firmwares)})")
        changes["firmware"] = args.firmware
    if args.actuator is not None:
        changes["actuator"] = args.actuator
    profile = changes.get("profile", current.profile)
    for flag, value, owner in (("--firmware", args.firmware, "odrive"),
                               ("--actuator", args.actuator, "mit")):
        if value is not None and profile != owner:
            raise ConfigError(f"{flag} applies to the {owner} profile only, and this drive "
                              f"is {profile} (name it with --drive {owner})")
    return replace(current, **changes) if changes else current
