"""Shared fixtures: preset results are computed once per test session."""

from __future__ import annotations

import functools

import pytest

from control_core.scenario import PRESETS, SimResult, simulate

pytest_plugins = ["tests.coverage_plugin", "tests.leakcheck_plugin"]


@functools.cache
def run_preset(name: str) -> SimResult:
    return simulate(PRESETS[name])


@pytest.fixture(scope="session")
def preset_result():
    return run_preset
