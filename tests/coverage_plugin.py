"""Line coverage per package (subprocesses included), printed at the end of a run under
pytest-cov, and minimums per package:

    pytest --cov --cov-report= --cov-min control_core=90 --cov-min server=80

A package below its minimum fails the run (exit status 1) and says so.  The data is the one
pytest-cov combined at the end of the session (the control processes, servers and recorders
that tests start write theirs through coverage's ``patch = ["subprocess"]``).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pytest

_KEY = pytest.StashKey[list[str]]()


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--cov-min", action="append", default=[], metavar="PACKAGE=PERCENT",
                     help="fail the run if PACKAGE's line coverage is below PERCENT (with --cov)")


def per_package(data_file: str, root: Path) -> dict[str, tuple[int, int]]:
    """``{package: (statements, missed)}`` for the files below ``root`` in ``data_file``."""
    import coverage

    cov = coverage.Coverage(data_file=data_file)
    cov.load()
    totals: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for filename in cov.get_data().measured_files():
        try:
            rel = Path(filename).resolve().relative_to(root)
        except ValueError:
            continue  # an installed copy outside the checkout
        if len(rel.parts) < 2:
            continue
        try:
            _, statements, _, missing, _ = cov.analysis2(filename)
        except coverage.exceptions.NoSource:
            continue  # a file a test made and removed
        t = totals[rel.parts[0]]
        t[0] += len(statements)
        t[1] += len(missing)
    return {k: (v[0], v[1]) for k, v in sorted(totals.items())}


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    plugin = session.config.pluginmanager.get_plugin("_cov")
    cov = getattr(getattr(plugin, "cov_controller", None), "cov", None)
    if cov is None:
        return
    minimums = {}
    for item in session.config.getoption("--cov-min"):
        name, _, pct = item.partition("=")
        minimums[name] = float(pct)
    lines = ["coverage by package (lines, subprocesses included):"]
    failed = []
    table = per_package(cov.config.data_file, Path(session.config.rootpath).resolve())
    for name, (n, missed) in table.items():
        pct = 100.0 * (n - missed) / n if n else 100.0
        floor = minimums.get(name)
        note = ""
        if floor is not None:
            note = f"  (minimum {floor:g} %)" if pct >= floor else f"  BELOW THE MINIMUM {floor:g} %"
            if pct < floor:
                failed.append(name)
        lines.append(f"  {name:<14} {pct:5.1f} %  of {n:5d} lines{note}")
    for name in minimums.keys() - table.keys():
        failed.append(name)
        lines.append(f"  {name:<14} not measured")
    session.config.stash[_KEY] = lines
    if failed and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    for line in config.stash.get(_KEY, []):
        terminalreporter.write_line(line)
