"""Where the tools that fan out over many runs (campaign, the benchmarks) run them: a local
process pool, or a Dask cluster."""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from drive.errors import UsageError
from drive.interrupt import plain_signals

Progress = Callable[[int, int], None]


def connect(address: str) -> tuple[Any, Any]:
    """(client, as_completed) of the Dask scheduler at ``address``; one-line errors."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise UsageError("--scheduler needs dask[distributed] (pip install "
                         "'jointsense[cluster]')") from None
    try:
        return Client(address, timeout="5s"), as_completed
    except (OSError, TimeoutError, ValueError) as exc:  # ValueError: not an address
        raise UsageError(f"cannot reach the Dask scheduler at {address}: {exc}") from None


@contextlib.contextmanager
def process_pool(workers: int | None) -> Iterator[ProcessPoolExecutor]:
    """A local process pool. If its block raises (Ctrl-C, SIGTERM, a task's error), the tasks
    not started are cancelled and the workers stopped, instead of the queue being run out
    before the error reaches the user."""
    pool = ProcessPoolExecutor(max_workers=workers, initializer=plain_signals)
    try:
        yield pool
    except BaseException:
        procs = list((pool._processes or {}).values())  # no public handle before 3.14
        for p in procs:
            p.terminate()
        for p in procs:
            p.join()
        pool.shutdown(cancel_futures=True)  # the pool is broken: every future ends at once
        raise
    pool.shutdown(wait=True)


def collect(futs: dict[Any, int], n: int, done: Iterable[Any],
            progress: Progress | None = None) -> list[Any]:
    """The tasks' results in submission order (``futs``: future -> index, ``done``: the
    futures as they complete). On Ctrl-C or SIGTERM the results finished so far go with the
    KeyboardInterrupt as ``partial_rows`` (submission order, None where not finished), so
    that the caller can still report them."""
    rows: list[Any] = [None] * n
    try:
        for k, fut in enumerate(done):
            rows[futs[fut]] = fut.result()
            if progress:
                progress(k + 1, n)
    except KeyboardInterrupt as exc:
        exc.partial_rows = rows  # type: ignore[attr-defined]
        raise
    return rows


def fan_out(fn: Callable[..., Any], calls: Sequence[tuple[Any, ...]],
            workers: int | None = None, progress: Progress | None = None) -> list[Any]:
    """``fn(*args)`` for every ``args`` of ``calls`` on ``workers`` local processes (None:
    one per core; 1: in this process), in call order; interrupted, as ``collect``."""
    n = workers or os.cpu_count() or 1
    if n <= 1:
        rows: list[Any] = [None] * len(calls)
        try:
            for i, args in enumerate(calls):
                rows[i] = fn(*args)
                if progress:
                    progress(i + 1, len(calls))
        except KeyboardInterrupt as exc:
            exc.partial_rows = rows  # type: ignore[attr-defined]
            raise
        return rows
    with process_pool(n) as pool:
        futs = {pool.submit(fn, *args): i for i, args in enumerate(calls)}
        return collect(futs, len(calls), concurrent.futures.as_completed(futs), progress)


def finished(exc: BaseException) -> list[Any]:
    """The results an interrupted ``fan_out`` or ``collect`` had finished, in call order."""
    return [r for r in getattr(exc, "partial_rows", []) if r is not None]
