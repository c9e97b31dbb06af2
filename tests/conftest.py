"""Shared fixtures: preset results are computed once per test session."""

from __future__ import annotations

import functools
import os

import pytest

from control_core.scenario import PRESETS, SimResult, simulate
from server.settings import ENV_SPIN_US

pytest_plugins = ["tests.coverage_plugin", "tests.leakcheck_plugin"]


def pytest_configure(config: pytest.Config) -> None:
    """The suite's control loops wait for their deadlines without the final busy-wait (100 µs
    by default, 16 % of a core per loop, ``server.settings.spin_us_default``): the tests assert
    behaviour, not punctuality (``sealab bench loop`` measures that), and two workers' loops
    spinning took CPU from each other.  ``SEALAB_SPIN_US`` set by the caller is kept."""
    os.environ.setdefault(ENV_SPIN_US, "0")


def _weight(item: pytest.Item) -> int:
    """0: a test of an xdist group (a long module fixture), 1: a slow or browser test, 2: the rest."""
    if item.get_closest_marker("xdist_group"):
        return 0
    return 1 if item.get_closest_marker("slow") or item.get_closest_marker("browser") else 2


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """On xdist workers, the modules of long tests go first (in the random order pytest-randomly
    gave, which stays the order within each kind): the workers are handed tests in this order,
    and a 30 s test handed out last would keep one worker busy while the other has nothing
    left.  In one process the order stays pytest-randomly's alone."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    weight: dict[str, int] = {}
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        weight[module] = min(weight.get(module, 2), _weight(item))
    items.sort(key=lambda item: weight[item.nodeid.split("::", 1)[0]])  # stable: the random order kept


@functools.cache
def run_preset(name: str) -> SimResult:
    return simulate(PRESETS[name])


@pytest.fixture(scope="session")
def preset_result():
    return run_preset


@pytest.fixture(scope="session", autouse=True)
def _one_chromium_for_the_session():
    """The browser tests' pages open in fresh contexts of one chromium (closed at the end)."""
    from server.testing.browser import shared_chromium

    with shared_chromium():
        yield


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    """Say which random order ran (pytest-randomly's header line is hidden by ``-q``)."""
    seed = getattr(config.option, "randomly_seed", None)
    if seed is not None and config.pluginmanager.has_plugin("randomly"):
        terminalreporter.write_line(f"random order: repeat it with -p randomly --randomly-seed={seed}")

