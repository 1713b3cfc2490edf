"""``jointsense demo``: move to 30 deg, hold, a hand strikes the link, release; report."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from drive.bus import add_bus_arguments, bus_config, describe
from drive.errors import BusError, UsageError
from drive.report import plot_signals, print_report, summarise, write_report
from drive.scenario import demo
from drive.sim import run_controller_on_bus, run_in_process
from firmware_py.config import load_config
from firmware_py.controllers import sensors_missing
from firmware_py.errors import ConfigError
from firmware_py.tomlconf import as_dict, dumps
from hil.params import PlantParams, load_plant
from hil.presets import PRESETS, preset


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the 5 s demo: move, hold, hand impact, release",
                       description=__doc__)
    add_bus_arguments(p)
    p.add_argument("--out", type=Path, default=Path("jointsense-out"),
                   help="output folder (default ./jointsense-out)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--plant", metavar="FILE", help="HIL plant parameters (TOML)")
    src.add_argument("--preset", choices=sorted(PRESETS),
                     help="a seed paper's joint and its controller (see hil/presets.py)")
    p.add_argument("--config", metavar="FILE",
                   help="controller parameters (TOML); default built in or the preset's")
    p.add_argument("--realtime", action="store_true",
                   help="with a named bus: the HIL ticks on the wall clock")
    p.set_defaults(func=main)


def out_dir(path: Path) -> Path:
    """Create the output folder (a clear error when it cannot be)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BusError(f"cannot create output folder {path}: {exc.strerror}") from None
    return path


def main(args: argparse.Namespace) -> int:
    chosen = preset(args.preset) if args.preset else None
    cfg = chosen.controller_config() if chosen and not args.config else load_config(args.config)
    scenario = demo()
    plant = scenario.plant_params(chosen.plant_params() if chosen else load_plant(args.plant))
    missing = sensors_missing(cfg, plant.torque_sensor.present, plant.link.load_encoder)
    if missing:
        raise ConfigError(missing)
    out = out_dir(args.out)
    config = bus_config(args)
    if config is None and args.realtime:
        raise UsageError("--realtime needs a named bus: the in-process demo runs in lockstep")
    if config is None:
        result = run_in_process(plant, cfg, scenario, out)
        loop, wall, missed, clock = result.loop, result.wall_s, result.hil.status.missed, "lockstep"
    else:
        loop, wall, missed, clock = run_with_hil_process(config, plant, cfg, scenario, out,
                                                         args.realtime)
    report = summarise(loop, scenario, wall, missed, describe(config), clock)
    write_report(out, report)
    plot_signals(out / "signals.csv", out / "plot.png", cfg.model.ratio)
    print_report(report)
    print(f"wrote {out}/signals.csv, bus.log, report.json, plot.png")
    return 0


def hil_command(config: dict, plant_file: Path, duration: float, realtime: bool,
                node: int) -> list[str]:
    """The ``jointsense hil`` command line for the same bus."""
    cmd = [sys.executable, "-m", "drive.cli", "hil", "-i", str(config["interface"]),
           "--plant", str(plant_file), "--duration", str(duration), "--node", str(node)]
    if config.get("channel") is not None:
        cmd += ["-c", str(config["channel"])]
    if config.get("bitrate"):
        cmd += ["-b", str(config["bitrate"])]
    return cmd + (["--realtime"] if realtime else [])


def run_with_hil_process(config: dict, plant: PlantParams, cfg, scenario, out: Path,
                         realtime: bool):
    """Start ``jointsense hil`` as a separate process on the bus, then run the controller."""
    with tempfile.TemporaryDirectory() as tmp:
        plant_file = Path(tmp) / "plant.toml"
        plant_file.write_text(dumps(as_dict(plant)))
        cmd = hil_command(config, plant_file, scenario.duration_s, realtime, cfg.loop.node_id)
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        try:
            loop, wall = run_controller_on_bus(config, cfg, scenario, out)
            _, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if proc.returncode != 0:
            last = err.strip().splitlines()[-1] if err.strip() else f"exit {proc.returncode}"
            raise BusError(f"the HIL process failed: {last}")
    import json

    stats = json.loads(err.strip().splitlines()[-1])
    clock = "real time" if realtime else "lockstep"
    return loop, wall, int(stats["missed"]), f"{clock}, HIL in a separate process"
