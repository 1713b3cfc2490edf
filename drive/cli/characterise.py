"""``jointsense characterise SUB``: gravity, stiction, friction, inertia, backlash, link,
cogging and chirp runs, on the in-process HIL by default or on a named bus (``-i socketcan -c
can0``)."""

from __future__ import annotations

import argparse
import importlib

SUBS = ("gravity", "stiction", "friction", "inertia", "backlash", "link", "cogging", "chirp")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``characterise`` and its sub-subcommands to the top-level subparsers."""
    p = subparsers.add_parser("characterise", help="characterisation sweeps and fits",
                              description=__doc__)
    subs = p.add_subparsers(dest="sub", metavar="SUB", required=True)
    for name in SUBS:
        importlib.import_module(f"drive.tools.characterise.{name}").register(subs)
