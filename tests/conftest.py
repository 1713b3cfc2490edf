"""Shared fixtures."""

from __future__ import annotations

import pytest

from firmware_py.config import ControllerConfig
from hil.params import PlantParams


@pytest.fixture
def cfg() -> ControllerConfig:
    return ControllerConfig()


@pytest.fixture
def plant() -> PlantParams:
    return PlantParams()
