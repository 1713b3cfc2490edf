"""Shared fixtures."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from firmware_py.config import ControllerConfig
from hil.params import PlantParams


@pytest.fixture
def ctrl_c_after_first(monkeypatch: pytest.MonkeyPatch) -> Callable[[Any, str], None]:
    """Patch ``module.name`` so that its first call runs and the second is a Ctrl-C."""
    def patch(module: Any, name: str) -> None:
        real, calls = getattr(module, name), []

        def once(*args: Any, **kwargs: Any) -> Any:
            calls.append(args)
            if len(calls) > 1:
                raise KeyboardInterrupt
            return real(*args, **kwargs)

        monkeypatch.setattr(module, name, once)

    return patch


@pytest.fixture
def cfg() -> ControllerConfig:
    return ControllerConfig()


@pytest.fixture
def plant() -> PlantParams:
    return PlantParams()


def _unavailable(why: str) -> None:
    """Skip a test across processes; under CI fail it instead."""
    if os.environ.get("CI"):
        pytest.fail(f"cross-process test cannot run in CI: {why}")
    pytest.skip(why)


@pytest.fixture
def netns_available() -> None:
    """A test that makes its own network namespace: root and iproute2 are there."""
    from drive.tools.bench.loop import netns_unavailable

    why = netns_unavailable()
    if why:
        _unavailable(why)


@pytest.fixture
def netns(netns_available: None) -> Iterator[Any]:
    """A loopback-only network namespace for a test across processes (deleted afterwards);
    under CI a missing capability fails the test instead of skipping it."""
    from drive.tools.bench.loop import Namespace

    try:
        with Namespace() as ns:
            yield ns
    except subprocess.CalledProcessError as exc:  # only the set-up runs checked commands
        _unavailable(f"ip netns failed: {(exc.stderr or b'').decode().strip()}")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Under CI a skipped test is a failure: no core path may be skipped there."""
    if not os.environ.get("CI"):
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    if skipped:
        reporter.write_line(f"CI: {len(skipped)} test(s) skipped; a skip counts as a failure")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
