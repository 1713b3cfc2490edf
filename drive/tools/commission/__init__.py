"""``jointsense commission``: identify an unknown joint step by step and write ``model.toml``.

Steps, in order, each run as its ``jointsense characterise`` subcommand with the model the
earlier steps found as its ``--config`` (so no step depends on the nominal model's gravity,
friction or inertia):

1. ``gravity``: m g l_c, offset and sign by a slow bidirectional sweep (friction-free fit);
2. ``cogging``: early, so that the later steps feed it forward and subtract it;
3. ``friction``: Coulomb and viscous from the odd part of bidirectional plateaus;
4. ``stiction``: ramps from both directions near vertical, where gravity is small;
5. ``inertia``: torque steps (J at the motor and damping);
6. ``backlash``: output held, reversal torque scaled to the identified stiction;
7. ``link``: the link's own inertia from the twist under a swing (load encoder only; without
   one, ``model.j_l`` stays the uniform rod at ``link_length``);
8. ``floors``: collision-detection floors from a free motion (``floors.calibrate_floors``).

Each step's result goes to ``OUT/<step>/result.json``; a step with a result is not run again
(resume), an interrupted step resumes from its CSV. A step that refuses (implausible result)
stops the run with a one-line reason; ``model.toml`` is only written when every step passed.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drive.bus import bus_argv
from drive.cli import out_dir
from drive.errors import ConfigError
from drive.tools.characterise import accel_most
from firmware_py.config import ControllerConfig, load_config
from firmware_py.errors import JointsenseError
from firmware_py.tomlconf import as_dict, dumps, from_mapping
from hil.params import PlantParams, load_plant

STEPS = ("gravity", "cogging", "friction", "stiction", "inertia", "backlash", "link",
         "floors")
# the backlash step's reversal torque: 3x the identified stiction (at least 0.1 N m at the
# motor), then BACKLASH_ESCALATE times more while its flanks span too few motor counts (a gearbox
# stiff at the motor), at most BACKLASH_CURRENT_SHARE of the current limit
BACKLASH_ESCALATE = 3.0
BACKLASH_TRIES = 3
BACKLASH_CURRENT_SHARE = 0.5
COGGING_SNR = 5.0  # a harmonic below this many standard errors is noise, not cogging
MOTION = {"link": "swing", "floors": "free motion"}  # the steps that move the output
NO_LOAD_ENCODER = ("no load encoder: the twist cannot be seen, so model.j_l is the uniform rod "
                   "at link_length")


class StepRefused(JointsenseError):
    """A commissioning step refused its result; nothing was written to model.toml."""


@dataclass
class Commissioning:
    """Inputs of one commissioning run and what the steps found so far."""

    out: Path
    base: ControllerConfig
    plant_file: str | None = None
    bus: dict[str, Any] | None = None  # the drive's bus (drive.bus.bus_config); None: the HIL
    lockstep: bool = False  # the bus's peer is a lockstep HIL (the floors' free motion)
    no_plot: bool = False
    output_clamped: bool = False  # on a real drive: the output is clamped for the backlash step
    floors_s: float = 4.5
    model: dict[str, Any] = field(default_factory=dict)  # the config being built, as a dict
    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    stderr: dict[str, float | None] = field(default_factory=dict)  # standard error per written key
    wall: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.model = as_dict(self.base)

    def config(self) -> ControllerConfig:
        return from_mapping(ControllerConfig, self.model, "")

    @property
    def bus_argv(self) -> list[str]:
        """The bus flags of a characterise subcommand."""
        return [] if self.bus is None else bus_argv(self.bus)

    def config_file(self) -> Path:
        """The model so far, as a config file for the next step."""
        path = out_dir(self.out / "work") / "model_so_far.toml"
        path.write_text(dumps(self.model), encoding="utf-8")
        return path


def _sub_argv(c: Commissioning, step: str, escalation: int = 0) -> list[str]:
    """The characterise command line of one step (``escalation``: the backlash step's retry)."""
    cfg = c.config()
    folder = c.out / step
    argv = ["characterise", step, "--config", str(c.config_file()), "--out", str(folder),
            "--json", *c.bus_argv]
    if c.plant_file:
        argv += ["--plant", c.plant_file]
    if c.no_plot:
        argv.append("--no-plot")
    csv = folder / f"{step}.csv"
    if csv.is_file():
        argv += ["--resume", str(csv)]
    fr = cfg.friction
    if step == "friction":
        # half the default acceleration: a heavy, high-friction joint stays within its current
        accel = min(4.0, accel_most(cfg.model, cfg.limits.current))
        argv += ["--verify", "0", "--accel", repr(accel)]
    elif step == "stiction":
        # a ramp reaches 1.8x Coulomb within about 3 s; near vertical gravity is small
        rate = min(0.5, max(0.01, 1.8 * fr.coulomb / 3.0))
        argv += ["--angle", "80", "--reps", "2", "--rate", repr(rate)]
    elif step == "backlash":
        argv += ["--torque", repr(backlash_torque(cfg, escalation))]
        if c.output_clamped:
            argv.append("--output-clamped")
    return argv


def backlash_torque(cfg: ControllerConfig, escalation: int) -> float:
    """The backlash step's reversal torque (N m at the motor) after ``escalation`` retries."""
    top = BACKLASH_CURRENT_SHARE * cfg.model.kt * cfg.limits.current
    return min(max(0.1, 3.0 * cfg.friction.stiction) * BACKLASH_ESCALATE ** escalation, top)


def _run_backlash(c: Commissioning) -> dict[str, Any]:
    """The backlash step, swept again at a higher reversal torque while its flanks have too
    few samples; each earlier sweep's CSV is kept as ``backlash.tryN.csv`` and named in the
    result's notes (a resumed run counts the kept ones)."""
    from drive.tools.characterise.backlash import SparseFlanks

    folder = c.out / "backlash"
    k = len(list(folder.glob("backlash.try*.csv")))
    notes = [f"{k} earlier sweep(s) with too few flank samples kept as backlash.try*.csv"
             ] if k else []
    while True:
        try:
            out = _run_sub(_sub_argv(c, "backlash", k))
        except SparseFlanks as exc:
            cfg = c.config()
            if k + 1 >= BACKLASH_TRIES or backlash_torque(cfg, k + 1) <= backlash_torque(cfg, k):
                raise
            kept = folder / f"backlash.try{k + 1}.csv"
            (folder / "backlash.csv").rename(kept)
            notes.append(f"{exc} at {backlash_torque(cfg, k):.3g} N m: swept again at "
                         f"{backlash_torque(cfg, k + 1):.3g} N m ({kept.name} kept)")
            k += 1
            continue
        res = out["results"]
        res["notes"] = notes + res.get("notes", [])
        return out


def _run_sub(argv: list[str]) -> dict[str, Any]:
    """Run one characterise subcommand in process; its JSON output."""
    from drive.cli import build_parser

    args = build_parser().parse_args(argv)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        args.func(args)
    return json.loads(buf.getvalue())


def _apply(c: Commissioning, step: str, out: dict[str, Any]) -> None:
    """Fold one step's result into the model being built."""
    r = out["results"]
    m, fr = c.model["model"], c.model["friction"]
    if step == "gravity":
        m["link_mass"] = r["link_mass"]
        m["gravity_offset"] = math.radians(r["offset_deg"])
        if r["link_mass"] > 0:  # else no gravity, and an offset that acts on nothing
            se = r.get("offset_deg_stderr")  # None: stored by a version that gave none
            c.stderr["model.gravity_offset"] = None if se is None else math.radians(se)
        if m["gravity"] * m["link_com"] > 0:  # else no gravity, and no lever to carry it
            c.stderr["model.link_mass"] = r["gravity_gain_stderr"] / (m["gravity"]
                                                                       * m["link_com"])
    elif step == "cogging":
        se = r["rms_beyond_harmonic"] * math.sqrt(2.0 / r["bins"])  # of one harmonic's fit
        if r["cogging_amplitude"] > COGGING_SNR * se:
            c.model["cogging"] = {"amplitude": r["cogging_amplitude"],
                                  "periods": int(r["cogging_periods"]),
                                  "phase": r["cogging_phase"], "table": []}
            c.stderr["cogging.amplitude"] = se
            c.stderr["cogging.phase"] = se / r["cogging_amplitude"]  # rad, of the harmonic
    elif step == "friction":
        fr["file"] = ""
        for key in ("coulomb", "viscous"):
            fr[key] = r[key]
            c.stderr[f"friction.{key}"] = r["stderr"][key]
        if r["model"] == "stribeck":
            fr["stribeck_speed"] = r["stribeck_speed"]
            c.stderr["friction.stribeck_speed"] = r["stderr"]["stribeck_speed"]
    elif step == "stiction":
        fr["stiction"] = r["stiction"]
        c.stderr["friction.stiction"] = r["stiction_std"] / math.sqrt(max(r["ramps"], 1))
    elif step == "inertia":
        j_l = m["link_mass"] * m["link_length"] ** 2 / 3.0  # uniform rod about its end
        m["j_l"] = max(j_l, m["link_mass"] * m["link_com"] ** 2)
        m["j_m"] = r["j"] - m["j_l"] / m["ratio"] ** 2
        c.stderr["model.j_m"] = r["j_std"] / math.sqrt(max(r["steps"], 1))
    elif step == "backlash":
        m["backlash"], m["k_s"] = r["backlash"], r["k_s"]
        c.stderr["model.backlash"] = r["backlash_std"]  # of the mean of the two directions
        c.stderr["model.k_s"] = r.get("k_s_std")  # of the mean over the four flanks
    elif step == "link" and "j_l" in r:  # J at the motor stays the inertia step's
        j = m["j_m"] + m["j_l"] / m["ratio"] ** 2
        m["j_l"], m["j_m"] = r["j_l"], j - r["j_l"] / m["ratio"] ** 2
        c.stderr["model.j_l"] = r["j_l_std"] / math.sqrt(max(r["segments"], 1))


def _finite(text: str) -> float:
    """A number of a stored result (written with allow_nan=False: never nan nor inf)."""
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"{text} is not a finite number")
    return v


def stored_result(path: Path) -> dict[str, Any] | None:
    """A step's stored result, None if the step has none; one that cannot be read or is not a
    result is a ConfigError naming the file (never used, never overwritten)."""
    if not (path.exists() or path.is_symlink()):
        return None
    try:
        out = json.loads(path.read_text(encoding="utf-8"), parse_float=_finite,
                         parse_constant=_finite)
    except (OSError, ValueError) as exc:  # a JSON or UTF-8 error is a ValueError
        raise damaged(path, getattr(exc, "strerror", None) or str(exc)) from None
    if not (isinstance(out, dict) and isinstance(out.get("results"), dict)
            and type(out.get("wall_s", 0.0)) in (int, float)):
        raise damaged(path, "not a step result")
    return out


def damaged(path: Path, why: str) -> ConfigError:
    """The one-line error of a stored step result that cannot be used."""
    return ConfigError(f"{path}: damaged step result ({why}); delete it to rerun the step")


def run_step(c: Commissioning, step: str, plant: PlantParams) -> dict[str, Any]:
    """One step (or its stored result); raises StepRefused with the step's one-line reason."""
    stored = c.out / step / "result.json"
    out = stored_result(stored)
    from_store = out is not None
    if out is None:
        t0 = time.perf_counter()
        try:
            if step in MOTION and c.bus is not None and c.output_clamped:
                raise StepRefused(f"the {MOTION[step]} needs the output free: "
                                  "unclamp it and rerun without --output-clamped (the stored "
                                  "steps are kept)")
            if step == "floors":
                from drive.tools.commission.floors import calibrate_floors, floors_on_bus

                out_dir(stored.parent)  # before the free motion, not once it is measured
                if c.bus is not None:
                    out = {"results": floors_on_bus(c.config(), c.bus, c.floors_s,
                                                    c.out / step, lockstep=c.lockstep)}
                else:
                    out = {"results": calibrate_floors(c.config(), plant, seconds=c.floors_s)}
            elif step == "backlash":
                out = _run_backlash(c)
            elif step == "link" and not c.config().loop.use_load_encoder:
                out = {"results": {"notes": [NO_LOAD_ENCODER]}}
            else:
                out = _run_sub(_sub_argv(c, step))
        except JointsenseError as exc:
            raise StepRefused(f"step {step}: {exc}") from None
        out["wall_s"] = time.perf_counter() - t0
    before = copy.deepcopy((c.model, c.stderr))
    try:
        if step == "floors":
            c.model["collision"]["floors"] = dict(out["results"])
        else:
            _apply(c, step, out)
        c.config()  # the model so far must still be a valid controller config
        if from_store and not all(v is None or type(v) in (int, float)
                                  for v in c.stderr.values()):
            raise TypeError("a standard error is not a number")
    except (JointsenseError, KeyError, TypeError, ValueError, OverflowError) as exc:
        c.model, c.stderr = before
        if from_store:  # a stored result that lacks what the step needs
            why = f"no {exc}" if isinstance(exc, KeyError) else str(exc)
            raise damaged(stored, why) from None
        if not isinstance(exc, JointsenseError):
            raise
        raise StepRefused(f"step {step}: {exc}") from None
    if not from_store:  # stored only once it is known to be usable
        stored.parent.mkdir(parents=True, exist_ok=True)
        stored.write_text(json.dumps(out, indent=2, allow_nan=False), encoding="utf-8")
    c.wall[step] = out.get("wall_s", 0.0)
    c.results[step] = out
    return out


def commission(c: Commissioning) -> dict[str, Any]:
    """Every step in order; writes model.toml, report.md; returns the summary."""
    out_dir(c.out)
    plant = load_plant(c.plant_file)
    for step in STEPS:
        run_step(c, step, plant)
    model_path = c.out / "model.toml"
    text = model_toml(c.model, c.stderr)
    load_config_text(text, model_path)
    model_path.write_text(text, encoding="utf-8")
    summary = summarise(c, plant)
    summary["files"] = {"model": str(model_path), "report": str(c.out / "report.md")}
    (c.out / "report.md").write_text(report_md(c, summary), encoding="utf-8")
    return summary


def load_config_text(text: str, path: Path) -> ControllerConfig:
    """Check that ``text`` loads as a controller config (written next to ``path`` first)."""
    tmp = path.with_name(path.name + ".check")
    tmp.write_text(text, encoding="utf-8")
    try:
        return load_config(tmp)
    finally:
        tmp.unlink()


# --- model.toml ------------------------------------------------------------------------------

WRITTEN = {"model": ("j_m", "j_l", "k_s", "backlash", "link_mass", "link_com", "link_length",
                     "gravity", "gravity_offset", "kt", "ratio"),
           "friction": ("coulomb", "viscous", "stiction", "stribeck_speed", "dead_zone"),
           "cogging": ("amplitude", "periods", "phase", "table"),
           "loop": ("use_load_encoder",)}  # the sensor set the floors were calibrated with
# written, not identified: the base config's lever, motor and gear, which the identified values
# are expressed with (m g l_c as link_mass at link_com), and the feedforward's dead zone
GIVEN = {"model": ("link_com", "link_length", "gravity", "kt", "ratio"),
         "friction": ("dead_zone",)}
ANGLES = ("model.gravity_offset", "cogging.phase")  # their error is no fraction of the value


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ConfigError("model.toml: a non-finite value cannot be written")
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return json.dumps(v) if isinstance(v, str) else repr(v)


def model_toml(model: dict[str, Any], stderr: dict[str, float | None]) -> str:
    """The identified keys (``WRITTEN``, each with its standard error as a comment), then every
    other key the base config set away from the defaults ([drive], limits, ...), and
    [collision.floors]: ``--config`` loads it as the whole commissioned controller."""
    defaults = as_dict(ControllerConfig())
    lines = ["# jointsense commission: identified joint model (load with --config)"]
    for table, values in model.items():
        if not isinstance(values, dict):
            continue
        keys = [k for k in WRITTEN.get(table, ()) if values.get(k) is not None]
        keys += [k for k, v in values.items() if k not in keys and not isinstance(v, dict)
                 and v != defaults.get(table, {}).get(k)]
        if not keys:
            continue
        lines.append(f"\n[{table}]")
        for k in keys:
            v, se = values[k], stderr.get(f"{table}.{k}")
            note = ""
            if k not in WRITTEN.get(table, ()):
                note = "  # the base config's"
            elif k in GIVEN.get(table, ()):
                note = "  # given, not identified"
            elif f"{table}.{k}" in stderr and se is None:
                note = "  # identified; its step's stored result gives no standard error"
            elif se is not None and f"{table}.{k}" in ANGLES:
                note = f"  # +- {se:.2g} rad"
            elif se is not None and isinstance(v, float):
                note = f"  # +- {se:.2g}" + (f" ({100 * se / abs(v):.2g} %)" if v else "")
            elif isinstance(v, float):  # the base config's Stribeck speed under a linear fit,
                note = "  # not identified"  # the offset of a link without gravity
            lines.append(f"{k} = {_value(v)}{note}")
    floors = model.get("collision", {}).get("floors", {})
    if floors:
        lines.append("\n[collision.floors]  # N m at the link: peak + 3 rms of |tau_d_hat| "
                     "past the step's allowance, free motion (docs/commissioning.md)")
        lines += [f"{k} = {_value(float(v))}" for k, v in floors.items()]
    return "\n".join(lines) + "\n"


# --- summary and report ----------------------------------------------------------------------


def identified(model: dict[str, Any]) -> dict[str, float]:
    """The commissioned values compared by the benchmark (motor side, N m, rad, kg m^2)."""
    m, fr, cog = model["model"], model["friction"], model.get("cogging", {})
    return {"coulomb": fr["coulomb"], "viscous": fr["viscous"], "stiction": fr["stiction"],
            "inertia": m["j_m"] + m["j_l"] / m["ratio"] ** 2, "j_l": m["j_l"],
            "gravity": m["link_mass"] * m["gravity"] * m["link_com"],
            "backlash": m["backlash"], "k_s": m["k_s"],
            "cogging": float(cog.get("amplitude", 0.0))}


# the model.toml key whose standard error is that of each of ``identified``'s keys
STDERR_OF = {"coulomb": "friction.coulomb", "viscous": "friction.viscous",
             "stiction": "friction.stiction", "inertia": "model.j_m", "j_l": "model.j_l",
             "gravity": "model.link_mass", "backlash": "model.backlash", "k_s": "model.k_s",
             "cogging": "cogging.amplitude"}


def identified_stderr(model: dict[str, Any], stderr: dict[str, float | None]
                      ) -> dict[str, float]:
    """The standard errors of ``identified``'s keys, where the steps gave one."""
    m = model["model"]
    scale = {"gravity": m["gravity"] * m["link_com"]}  # m g l_c is link_mass at the lever
    return {k: se * scale.get(k, 1.0) for k, s in STDERR_OF.items()
            if (se := stderr.get(s)) is not None}


def truth_of(p: PlantParams) -> dict[str, float]:
    """The HIL plant's true values of ``identified``'s keys."""
    fr = p.gearbox.friction
    return {"coulomb": fr.coulomb, "viscous": fr.viscous, "stiction": fr.stiction,
            "inertia": p.motor.j_m + p.link.j_l / p.gearbox.ratio**2, "j_l": p.link.j_l,
            "gravity": p.link.mass * p.link.gravity * p.link.com,
            "backlash": p.gearbox.backlash, "k_s": p.gearbox.k_s,
            "cogging": p.motor.cogging_amplitude}


def link_measured(c: Commissioning) -> bool:
    """Whether the link step measured J_L (without a load encoder it is the rod's)."""
    return "j_l" in c.results.get("link", {}).get("results", {})


def summarise(c: Commissioning, plant: PlantParams) -> dict[str, Any]:
    ident = identified(c.model)
    out: dict[str, Any] = {"identified": ident, "stderr": c.stderr,
                           "identified_stderr": identified_stderr(c.model, c.stderr),
                           "floors": c.model["collision"].get("floors", {}),
                           "wall_s": {**c.wall, "total": sum(c.wall.values())},
                           "notes": {s: r["results"].get("notes", []) for s, r in c.results.items()
                                     if isinstance(r.get("results"), dict)
                                     and r["results"].get("notes")}}
    out["gravity_offset_deg"] = math.degrees(c.model["model"]["gravity_offset"])
    if c.stderr.get("model.gravity_offset") is not None:
        out["gravity_offset_deg_stderr"] = math.degrees(c.stderr["model.gravity_offset"])
    if c.bus is None:
        truth = truth_of(plant)
        out["truth"] = truth
        out["truth_gravity_offset_deg"] = math.degrees(plant.link.gravity_offset)
        out["error_pct"] = {k: 100.0 * (ident[k] - v) / v
                            if v and (k != "j_l" or link_measured(c)) else None
                            for k, v in truth.items()}
    return out


def report_md(c: Commissioning, summary: dict[str, Any]) -> str:
    """The Markdown report: one section and PNG per step."""
    lines = ["# Commissioning report", "",
             f"Model: `{summary['files']['model']}` (load with `--config`).", "",
             "| value | identified | std. error | HIL truth error |", "|---|---|---|---|"]
    se, err = summary["identified_stderr"], summary.get("error_pct", {})
    for k, v in summary["identified"].items():
        e = err.get(k)
        lines.append(f"| {k} | {v:.6g} | {f'{se[k]:.3g}' if k in se else ''} | "
                     f"{f'{e:+.2f} %' if e is not None else ''} |")
    off_se = summary.get("gravity_offset_deg_stderr")
    lines.append(f"| gravity offset, deg | {summary['gravity_offset_deg']:.4g} | "
                 f"{f'{off_se:.3g}' if off_se is not None else ''} | |")
    shown = {*STDERR_OF.values(), "model.gravity_offset"}
    for key, v in c.stderr.items():
        if key not in shown and v is not None:
            table, name = key.split(".")
            lines.append(f"| `{key}` | {c.model[table][name]:.6g} | {v:.3g} | |")
    for step in STEPS:
        r = c.results.get(step, {})
        lines += ["", f"## {step}", "", f"wall {c.wall.get(step, 0.0):.1f} s"]
        res = r.get("results", {})
        for note in res.get("notes", []) if isinstance(res, dict) else []:
            lines.append(f"- note: {note}")
        png = c.out / step / f"{step}.png"
        if png.is_file():
            lines.append(f"![{step}]({step}/{step}.png)")
        lines.append("```json\n" + json.dumps(res, indent=1, default=str) + "\n```")
    return "\n".join(lines) + "\n"
