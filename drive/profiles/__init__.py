"""Drive profiles: one module and one DBC per protocol the host can speak.

``jointsense`` (``dbc/jointsense.dbc``), ``odrive`` (ODrive CAN Simple, ``dbc/odrive-0.5.dbc``
and ``dbc/odrive-0.6.dbc``) and ``mit`` (the mini-cheetah / CubeMars "MIT mode" frame,
``dbc/mit.dbc``). The step and the observers never see which one is in use.
"""

from __future__ import annotations

import importlib
from dataclasses import replace

from drive.errors import ConfigError
from drive.profiles.base import DriveProfile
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
    if cfg.observer.phase_current_n and not cls.has_phase_current:
        raise ConfigError(f"observer.phase_current_n needs the phase current, which the "
                          f"{cls.name} profile does not carry")
    return cfg


def make_profile(cfg: ControllerConfig) -> DriveProfile:
    """The configured profile for ``cfg.loop.node_id``."""
    return profile_class(cfg.drive.profile)(cfg)
