"""The package structure: import directions (import-linter contracts in pyproject.toml) and
lint (ruff, configured in pyproject.toml)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from server.settings import CHECKOUT

pytestmark = pytest.mark.skipif(CHECKOUT is None, reason="needs the source checkout")
BIN = Path(sys.executable).parent


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "lint-imports")], cwd=root, capture_output=True, text=True, timeout=120)


def test_that_the_import_contracts_hold():
    """test that every import-linter contract of pyproject.toml is kept by the code"""
    out = lint_imports(CHECKOUT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout and "KEPT" in out.stdout


@pytest.mark.parametrize("module, line, contract", [
    ("server/api/app.py", "import server.loop.control", "never import the control loop"),
    ("server/loop/control.py", "import server.api.app", "layers"),
    ("control_core/plant.py", "import hardware.sim", "the math is free of I/O"),
    ("server/ipc/client.py", "import server.testing.waiting", "never imports the test fixtures"),
])
def test_that_a_wrong_import_breaks_a_contract(tmp_path, module, line, contract):
    """test that a forbidden import, added to a copy of the tree, is reported as a broken contract"""
    for name in ("control_core", "hardware", "server", "tests"):
        shutil.copytree(CHECKOUT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__", "_panel"))
    shutil.copy2(CHECKOUT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}  # a wrong import\n")
    out = lint_imports(tmp_path)
    assert out.returncode != 0, out.stdout[-2000:]
    broken = [ln for ln in out.stdout.splitlines() if ln.endswith("BROKEN")]
    assert any(contract in ln for ln in broken) or contract in out.stdout.split("BROKEN")[0], out.stdout[-3000:]


def test_that_ruff_finds_nothing():
    """test that `ruff check` with the project's rule set (pyproject.toml) reports no problem"""
    ruff = BIN / "ruff"
    out = subprocess.run([str(ruff), "check", "--no-cache", "."], cwd=CHECKOUT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stdout[-4000:]
