"""The README's scripts: `scripts/test.sh --fast` (the fast part for everyday work) and the
quick, idempotent `scripts/setup.sh` it runs first."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODULE = "tests/server/loop/test_identification_loop.py"  #: fast and slow tests side by side
LEFT_OUT = {"slow", "browser", "rt"}


def _marks(node: ast.FunctionDef) -> set[str]:
    """The ``pytest.mark.NAME`` decorators of a test function."""
    out = set()
    for d in node.decorator_list:
        d = d.func if isinstance(d, ast.Call) else d
        if isinstance(d, ast.Attribute) and isinstance(d.value, ast.Attribute) and d.value.attr == "mark":
            out.add(d.attr)
    return out


def _script_env(**extra: str) -> dict[str, str]:
    """This environment without the test session's own variables (the leak check's prefix, the
    live run's folder, xdist's worker name): the script starts a session of its own."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SEALAB_", "PYTEST_"))}
    return {**env, **extra}


@pytest.mark.skipif(sys.platform != "linux", reason="the scripts are for Debian")
def test_fast_part_leaves_out_slow_browser_and_rt_tests_and_caches_bytecode():
    """test that `bash scripts/test.sh --fast` selects exactly the tests of a module that carry
    none of the slow, browser and rt marks (read from its source), and writes pytest's bytecode
    cache even where PYTHONDONTWRITEBYTECODE is set (the suite starts a hundred processes)"""
    tree = ast.parse((REPO / MODULE).read_text())
    assert not any(isinstance(n, ast.Assign) and any(getattr(t, "id", "") == "pytestmark" for t in n.targets)
                   for n in tree.body)  # (the marks are on the functions only)
    tests = {n.name: _marks(n) for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")}
    fast = {f"{MODULE}::{name}" for name, marks in tests.items() if not marks & LEFT_OUT}
    assert fast and len(fast) < len(tests)  # the module has both kinds
    cache = REPO / "tests/server/loop/__pycache__"
    for pyc in cache.glob("test_identification_loop.*-pytest-*.pyc"):
        pyc.unlink()
    out = subprocess.run(["bash", "scripts/test.sh", "--fast", "--collect-only", "-p", "no:randomly", MODULE],
                         cwd=REPO, capture_output=True, text=True, timeout=300,
                         env=_script_env(PYTHONDONTWRITEBYTECODE="1"))
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "setup: ready" in out.stdout, out.stdout[-3000:]
    listed = {line.strip() for line in out.stdout.splitlines() if line.startswith(f"{MODULE}::")}
    assert listed == fast, (sorted(listed ^ fast), out.stdout[-3000:])
    assert list(cache.glob("test_identification_loop.*-pytest-*.pyc")), "no bytecode cache written"


def test_setup_is_quick_and_installs_nothing_when_done_before():
    """test that `bash scripts/setup.sh --test` after a setup (this suite's own) neither installs
    Python packages again nor the npm ones, and that a runtime setup after it keeps the test
    extras (the stamp's ``extras=[test]`` is read literally, not as a pattern)"""
    stamp = REPO / ".venv/.sealab-installed"
    if not stamp.exists():
        pytest.skip("this checkout was not set up by scripts/setup.sh")
    assert stamp.read_text().strip() == "extras=[test]"
    for args in (["--test"], [], ["--test"]):
        out = subprocess.run(["bash", "-x", "scripts/setup.sh", *args], cwd=REPO, capture_output=True, text=True,
                             timeout=120, env=_script_env())
        assert out.returncode == 0 and "setup: ready" in out.stdout, out.stderr[-3000:]
        ran = [line for line in out.stderr.splitlines() if line.startswith("+")]
        assert not [c for c in ran if "pip install" in c or "npm install" in c], (args, ran)
    assert stamp.read_text().strip() == "extras=[test]"
