"""A Dask cluster for the tools that fan out over many runs (campaign, bench commission)."""

from __future__ import annotations

from typing import Any

from drive.errors import UsageError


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
