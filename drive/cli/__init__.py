"""The ``jointsense`` command line: one module per subcommand (as cantools does)."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

from drive import interrupt
from drive.errors import BusError, Terminated, UsageError
from firmware_py.errors import JointsenseError

SUBCOMMANDS = ("demo", "run", "hil", "drive", "safety", "characterise", "commission", "bench",
               "analyze")


MAX_SECONDS = 1e6  # any duration flag: 11.6 days (longer is a typo, and overflows tick counts)
START_TIMEOUT_MOST_S = 600.0  # every --start-timeout: a peer that has not come in 10 min never will


def seconds(value: float, flag: str, most: float = MAX_SECONDS, forever: bool = False
            ) -> float:
    """A flag's duration: > 0, at most ``most`` s and finite (inf too with ``forever``); nan
    is refused."""
    if forever and value == math.inf:
        return value
    if not (0 < value <= most and math.isfinite(value)):
        raise UsageError(f"{flag} must be a finite number of seconds > 0"
                         + (f" and <= {most:g}" if math.isfinite(most) else ""))
    return value


def seed(value: int, flag: str = "--seed") -> int:
    """A seed flag: an integer >= 0 (numpy's generators take no other)."""
    if value < 0:
        raise UsageError(f"{flag} must be >= 0")
    return value


def scheduler(address: str | None) -> str | None:
    """A ``--scheduler`` flag: None (the local pool) or an address that is not blank."""
    if address is not None and not address.strip():
        raise UsageError("--scheduler needs the Dask scheduler's address (tcp://host:8786)")
    return address


def out_dir(path: Path) -> Path:
    """Create the output folder and check that a file can be written in it (a clear error
    when it cannot be, before anything runs)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BusError(f"cannot create output folder {path}: {exc.strerror}") from None
    try:
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise BusError(f"cannot write in output folder {path}: {exc.strerror}") from None
    return path


class Parser(argparse.ArgumentParser):
    """argparse, with a usage error as one line (the full usage is ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


@contextlib.contextmanager
def reported_if_interrupted(show: Callable[[Any], None]) -> Iterator[None]:
    """Ctrl-C or SIGTERM in the block: ``show`` what the tool finished (the interrupt's
    ``partial``, where the tool attached one), then the interrupt goes on (exit 130/143)."""
    try:
        yield
    except KeyboardInterrupt as exc:
        part = getattr(exc, "partial", None)
        if part is not None:
            show(part)
        raise


def progress(what: str) -> Callable[[int, int], None]:
    """A fan-out's progress on stderr (stdout stays the result), ``what: k/n``: rewritten in
    place on a terminal, else a line at every tenth of the way."""
    tty = sys.stderr.isatty()

    def show(done: int, total: int) -> None:
        if tty:
            print(f"\r{what}: {done}/{total}", end="\n" if done >= total else "",
                  file=sys.stderr, flush=True)
        elif done * 10 // total != (done - 1) * 10 // total or done == total:
            print(f"{what}: {done}/{total}", file=sys.stderr, flush=True)

    return show


def _version() -> str:
    """The installed package's version ("unknown" when run from a bare source tree)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jointsense")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand registered."""
    import importlib

    parser = Parser(
        prog="jointsense",
        description="Torque-sensorless, human-safe control of a high-ratio actuator over CAN.",
    )
    parser.add_argument("--version", action="version", version=f"jointsense {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(f"drive.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: every JointsenseError becomes one line on stderr and exit status 2; a
    Ctrl-C, also while the subcommands are imported, is one line and 130."""
    command = "jointsense"
    try:
        args = build_parser().parse_args(argv)
        command = f"jointsense {args.command}"
        with interrupt.handled():  # SIGTERM unwinds like Ctrl-C, never inside a tick
            return int(args.func(args) or 0)
    except JointsenseError as exc:
        print(f"{command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        name = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"{command}: {name}", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    except BrokenPipeError:  # the reader went away (e.g. | head): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
