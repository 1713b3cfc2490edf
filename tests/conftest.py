"""Shared fixtures."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest

from firmware_py.config import ControllerConfig
from hil.params import PlantParams


@pytest.fixture
def cfg() -> ControllerConfig:
    return ControllerConfig()


@pytest.fixture
def plant() -> PlantParams:
    return PlantParams()


@pytest.fixture
def netns() -> Iterator[Any]:
    """A loopback-only network namespace for a test across processes (deleted afterwards);
    under CI a missing capability fails the test instead of skipping it."""
    from drive.tools.bench.loop import Namespace, netns_unavailable

    why = netns_unavailable()
    if why:
        if os.environ.get("CI"):
            pytest.fail(f"cross-process test cannot run in CI: {why}")
        pytest.skip(why)
    with Namespace() as ns:
        yield ns


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Under CI a skipped test is a failure: no core path may be skipped there."""
    if not os.environ.get("CI"):
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    if skipped:
        reporter.write_line(f"CI: {len(skipped)} test(s) skipped; a skip counts as a failure")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
