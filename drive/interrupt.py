"""SIGINT and SIGTERM that never tear a tick in half.

The handlers raise ``KeyboardInterrupt`` (``Terminated`` for SIGTERM) where the process is,
except inside a tick of the control loop (``atomic``): there the request waits for the tick's
end, so that a tick's command, records and counters are always all written or all absent.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Iterator

from drive.errors import Terminated

_state = {"atomic": False, "pending": 0}


def _raise(signum: int) -> None:
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _handler(signum: int, frame: object) -> None:
    if _state["atomic"]:
        _state["pending"] = signum
        return
    _raise(signum)


@contextlib.contextmanager
def atomic() -> Iterator[None]:
    """A region no signal interrupts; a signal that came during it is raised at its end."""
    _state["atomic"] = True
    try:
        yield
    finally:
        _state["atomic"] = False
    signum, _state["pending"] = _state["pending"], 0
    if signum:
        _raise(signum)


def stop_name(exc: BaseException) -> str:
    """SIGTERM or SIGINT, from the interrupt that stopped a run."""
    return "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """Install the handlers for the duration (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


PR_SET_PDEATHSIG = 1  # prctl(2): the signal a process gets when its parent dies


def plain_signals() -> None:
    """For a forked worker (plots, a process pool): leave Ctrl-C to the parent and die of
    SIGTERM. The handlers it inherits would turn both into an exception in whatever it runs,
    which a lockstep run takes as a stop request and carries on from. On Linux it also gets
    SIGTERM when its parent dies, so a SIGKILLed parent leaves no worker behind (they would
    wait on their task queue for ever)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    parent = multiprocessing.parent_process()
    if sys.platform == "linux" and parent is not None:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
        if not parent.is_alive():  # it died before the prctl
            os.kill(os.getpid(), signal.SIGTERM)
