"""Where the tools that fan out over many runs (campaign, the benchmarks) run them: a local
process pool, or a Dask cluster."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from drive.errors import UsageError
from drive.interrupt import plain_signals


def connect(address: str) -> tuple[Any, Any]:
    """(client, as_completed) of the Dask scheduler at ``address``; one-line errors."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise UsageError("--scheduler needs dask[distributed] (pip install "
                         "'jointsense[cluster]')") from None
    try:
        return Client(address, timeout="5s"), as_completed
    except (OSError, TimeoutError) as exc:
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
