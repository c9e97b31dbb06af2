"""The package structure: import directions (import-linter contracts in pyproject.toml),
argument parsing only in the command line, and lint (ruff, configured in pyproject.toml)."""

from __future__ import annotations

import ast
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
    ("server/api/serve.py", "import server.cli.control", "nothing imports the command line"),
    ("server/testing/replay.py", "import server.cli", "nothing imports the command line"),
    ("hardware/sim.py", "import server.settings", "the backends import nothing of the server"),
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


PRODUCTION = ("control_core", "hardware", "server")


def _modules() -> list[tuple[str, ast.Module]]:
    """Every module of the production packages, parsed: (path relative to the checkout, tree)."""
    out = []
    for package in PRODUCTION:
        for path in sorted((CHECKOUT / package).rglob("*.py")):
            rel = path.relative_to(CHECKOUT).as_posix()
            if "/_panel/" not in rel:
                out.append((rel, ast.parse(path.read_text(), rel)))
    return out


def _imports(tree: ast.Module) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_that_only_the_command_line_parses_arguments():
    """test that argparse is imported (at any depth, also inside functions) by no production
    module outside server/cli, and by the command line's modules"""
    found = {rel for rel, tree in _modules() if any(n.split(".")[0] == "argparse" for n in _imports(tree))}
    outside = sorted(rel for rel in found if not rel.startswith("server/cli/"))
    assert not outside, f"argparse imported outside server/cli: {outside}"
    assert "server/cli/options.py" in found and "server/cli/__init__.py" in found


def test_that_only_the_command_line_is_an_entry_point():
    """test that no production module outside server/cli has an `if __name__ == "__main__"`
    block or reads sys.argv: every process starts through `python -m server.cli ...`"""
    def is_main_guard(node: ast.AST) -> bool:
        return (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
                and isinstance(node.test.left, ast.Name) and node.test.left.id == "__name__")

    def reads_argv(tree: ast.Module) -> bool:
        return any(isinstance(n, ast.Attribute) and n.attr == "argv" and isinstance(n.value, ast.Name)
                   and n.value.id == "sys" for n in ast.walk(tree))

    bad = sorted(rel for rel, tree in _modules() if not rel.startswith("server/cli/")
                 and (any(is_main_guard(n) for n in tree.body) or reads_argv(tree)))
    assert not bad, f"entry points outside server/cli: {bad}"


def test_that_ruff_finds_nothing():
    """test that `ruff check` with the project's rule set (pyproject.toml) reports no problem"""
    ruff = BIN / "ruff"
    out = subprocess.run([str(ruff), "check", "--no-cache", "."], cwd=CHECKOUT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stdout[-4000:]
