"""Shared fixtures: small, seeded scenarios."""

from __future__ import annotations

import dataclasses

import pytest

from simhub.config import ScenarioConfig
from simhub.scenario import simulate


@pytest.fixture(scope="session")
def paper_config() -> ScenarioConfig:
    return ScenarioConfig()


@pytest.fixture(scope="session")
def short_scenario():
    """300 steps (3 stationary periods) of the paper scenario at p = 0.5."""
    return simulate(dataclasses.replace(ScenarioConfig(), steps=300, p=0.5), seed=7)
