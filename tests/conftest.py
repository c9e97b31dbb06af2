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
    """0: a test of an xdist group (a long module fixture), 1: a slow or browser test, 3: the rest."""
    if item.get_closest_marker("xdist_group"):
        return 0
    return 1 if item.get_closest_marker("slow") or item.get_closest_marker("browser") else 3


LIVE_RUN_WEIGHT = 2
"""Where the tests of the session's live run go: after the long modules (by then the run,
started at collection and lasting about 70 s, is finished), before the short tests."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """On xdist workers, the modules of long tests go first (in the random order pytest-randomly
    gave, which stays the order within each kind): the workers are handed tests in this order,
    and a 30 s test handed out last would keep one worker busy while the other has nothing
    left.  The tests of the live run (``live_run``) come after them, when it has finished.
    In one process the order stays pytest-randomly's alone."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    weight: dict[str, int] = {}
    for item in items:
        if not item.get_closest_marker("live_run"):
            module = item.nodeid.split("::", 1)[0]
            weight[module] = min(weight.get(module, 3), _weight(item))

    def key(item: pytest.Item) -> int:
        if item.get_closest_marker("live_run"):
            return LIVE_RUN_WEIGHT
        return weight[item.nodeid.split("::", 1)[0]]

    items.sort(key=key)  # stable: the random order kept


@pytest.hookimpl(tryfirst=True)  # before xdist starts the workers: they inherit the folder's name
def pytest_sessionstart(session: pytest.Session) -> None:
    """The session's live run (tests/live_run.py) gets its folder (in the session's log folder)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        from tests import live_run
        from tests.leakcheck_plugin import log_dir

        os.environ[live_run.LIVE_RUN_ENV] = str(log_dir() / "live-run")


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node: object, ids: list[str]) -> None:
    """(xdist controller) A worker collected a test of the live run: start it now, so that it
    runs while the workers run the other tests."""
    from tests import live_run

    folder = live_run.folder_of_session()
    if folder is not None and any(i.startswith(live_run.CONSUMERS) for i in ids):
        live_run.start(folder)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """End the live run if this process started it and it still runs (before the leak check);
    after a run that passed, remove its data (100 MB: the recording, the records, the stream)."""
    from tests import live_run

    folder = live_run.folder_of_session()
    if folder is not None and live_run.started_here():
        live_run.stop_run(folder)
        if exitstatus == pytest.ExitCode.OK:
            live_run.remove_data(folder)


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

