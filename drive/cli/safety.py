"""``jointsense safety``: ISO/TS 15066 transient-contact limits of the configured link.

Sub-subcommands: ``limits`` here; other modules add theirs with :func:`add_action`.
"""

from __future__ import annotations

import argparse
import json

from drive.report import dash
from firmware_py.config import ControllerConfig, load_config
from firmware_py.iso15066 import (
    NO_TRANSIENT,
    LinkGeometry,
    RegionLimits,
    all_region_limits,
    body_region,
    effective_mass,
    region_limits,
)
from firmware_py.safety import clamping_config, speed_margin
from firmware_py.tomlconf import replace

_actions: argparse._SubParsersAction | None = None


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``safety`` and its ``limits`` action to the top-level subparsers."""
    global _actions
    parser = subparsers.add_parser("safety", help="ISO/TS 15066 speed and force limits")
    _actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    limits = add_action("limits", "maximum contact speed and energy per body region")
    limits.add_argument("--region", help="one body region (default: all)")
    limits.add_argument("--payload", type=float, help="payload in kg (overrides the config)")
    limits.add_argument("--config", metavar="FILE", help="controller TOML file")
    limits.add_argument("--json", action="store_true", help="print JSON instead of a table")
    limits.add_argument("--clamped", action="store_true",
                        help="body part backed by a fixed surface (quasi-static workspace)")
    limits.set_defaults(func=run_limits)
    from drive.cli import safety_campaign  # adds 'safety campaign' through add_action

    safety_campaign.register()


def add_action(name: str, help: str) -> argparse.ArgumentParser:
    """A new ``jointsense safety NAME`` parser; the caller adds arguments and ``func``."""
    if _actions is None:
        raise RuntimeError("drive.cli.safety.register() must run before add_action()")
    return _actions.add_parser(name, help=help, description=help)


def _config(args: argparse.Namespace) -> ControllerConfig:
    cfg = load_config(args.config)
    if args.payload is not None:  # checked as the config file's value is (finite, >= 0)
        cfg = replace(cfg, {"safety": {"payload": args.payload}})
    return cfg


def _table(rows: dict[str, RegionLimits], geom: LinkGeometry) -> str:
    head = ("region", "K N/mm", "m_H kg", "mu kg", "v_force m/s", "v_pressure m/s",
            "v_rel_max m/s", "E J", "zeta_eff", "peak x", "v_allowed m/s", "w_link rad/s")
    lines: list[tuple[str, ...]] = [head]
    for name, lim in rows.items():
        first = (name, dash(lim.k / 1000, "g"), dash(lim.m_h, "g"), dash(lim.mu, ".3f"))
        if not lim.transient_permitted:
            lines.append(first)
            continue
        mark = " (F)" if lim.binding == "force" else " (p)"
        damped = " (d)" if lim.v_allowed < lim.v_rel_max else ""
        lines.append((*first, dash(lim.v_force, ".3f"), dash(lim.v_pressure, ".3f"),
                      dash(lim.v_rel_max, ".3f") + mark, dash(lim.energy, ".3f"),
                      dash(lim.zeta_eff, ".3f"),
                      dash(lim.peak_factor, ".3f"), dash(lim.v_allowed, ".3f") + damped,
                      dash(lim.v_allowed / geom.contact_radius, ".3f")))
    widths = [max(len(r[c]) for r in lines if c < len(r)) for c in range(len(head))]
    out = []
    for r in lines:
        cells = "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False))
        out.append(cells + ("  " + NO_TRANSIENT if len(r) < len(head) else "").rstrip())
    return "\n".join(line.rstrip() for line in out)


def run_limits(args: argparse.Namespace) -> int:
    """Print the limits of one region or all regions, as a table or as JSON."""
    cfg = _config(args)
    geom = LinkGeometry.from_config(cfg)
    mass = effective_mass(geom)
    zeta, clamped = cfg.safety.human_zeta, args.clamped
    margin = speed_margin(clamping_config(cfg) if clamped else cfg)
    if args.region is not None:
        rows = {args.region: region_limits(body_region(args.region), geom, zeta, clamped)}
    else:
        rows = all_region_limits(geom, zeta, clamped)
    if args.json:
        print(json.dumps({
            "inputs": {**geom.as_dict(), "human_zeta": zeta, "clamped": clamped,
                       "speed_margin": margin},
            "effective_mass": mass.as_dict(),
            "regions": {name: lim.as_dict() for name, lim in rows.items()},
        }, indent=2))
        return 0
    print(f"link: M {geom.moving_mass:g} kg, payload {geom.payload:g} kg, "
          f"r {geom.contact_radius:g} m, A {geom.contact_area_cm2:g} cm^2, "
          f"J {geom.reflected_inertia:.4g} kg m^2")
    print(f"effective mass m_R: M/2 + m_L (eq. 3.3) = {mass.iso_eq_3_3:.3f} kg, "
          f"J/r^2 = {mass.reflected:.3f} kg; used: {mass.used} ({mass.value:.3f} kg, the larger)")
    print(f"contact: {'clamped against a fixed surface (mu = m_R)' if clamped else 'free'}; "
          f"human damping zeta {zeta:g} (C = 2 zeta sqrt(K m_H))")
    print(_table(rows, geom))
    print("(F) force, (p) pressure limit binds in eq. 3.1; (d) the damped contact's peak "
          "binds: v_allowed = v_rel_max / peak x")
    which = "safety.speed_margin" if margin == cfg.safety.speed_margin else \
        "safety.speed_margin_without_stall: clamped, no stall channel"
    print(f"w_link = v_allowed / r; the controller shapes at {margin:g} x w_link ({which})")
    return 0
