"""Build step of the wheel: the browser panel goes into the package.

``web/`` (HTML, CSS, ES modules) is copied into ``server/_panel/`` of the build, with uPlot's
``dist/`` files from the npm registry as ``server/_panel/vendor/uplot/`` (``npm install`` is
run in ``web/`` when uPlot is not there yet; nothing of it is committed).  A checkout serves
``web/`` directly; an installed wheel serves its ``_panel/`` copy.  The sdist carries ``web/``
(without ``node_modules``), so a wheel built from it (``python -m build``, ``pip install
sealab-*.tar.gz``) gets the panel the same way.  Everything else is in pyproject.toml.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
WEB = HERE / "web"
PANEL_FILES = ("index.html", "css", "js", "package.json")


def copy_panel_sources(target: Path) -> None:
    """The panel's own files of ``web/`` (no ``node_modules``) into ``target``."""
    for name in PANEL_FILES:
        src = WEB / name
        if src.is_dir():
            shutil.copytree(src, target / name, ignore=shutil.ignore_patterns("node_modules"))
        elif src.exists():
            shutil.copy2(src, target / name)


def uplot_dist() -> Path:
    """uPlot's dist folder under web/node_modules, installed from npm if missing."""
    dist = WEB / "node_modules" / "uplot" / "dist"
    if not dist.is_dir():
        npm = shutil.which("npm")
        if npm is None:
            raise SystemExit("building the wheel needs npm (the panel's uPlot comes from the npm registry)")
        subprocess.run([npm, "install", "--no-package-lock", "--no-audit", "--no-fund", "--loglevel=error"],
                       cwd=WEB, check=True)
    return dist


class BuildWithPanel(build_py):
    """build_py that also copies the panel into the package."""

    def run(self) -> None:
        super().run()
        if not (WEB / "index.html").is_file():  # a wheel without its panel would serve nothing
            raise SystemExit(f"building the wheel needs the panel's sources: {WEB / 'index.html'} not found")
        target = Path(self.build_lib) / "server" / "_panel"
        if target.exists():
            shutil.rmtree(target)
        target.mkdir(parents=True)
        copy_panel_sources(target)
        shutil.copytree(uplot_dist(), target / "vendor" / "uplot")


class SdistWithPanel(sdist):
    """sdist that also carries the panel's sources as ``web/``: a wheel built from the sdist
    copies them (and fetches uPlot) like one built from the checkout."""

    def make_release_tree(self, base_dir: str, files: list[str]) -> None:
        super().make_release_tree(base_dir, files)
        target = Path(base_dir) / "web"
        if target.exists():
            shutil.rmtree(target)
        target.mkdir()
        copy_panel_sources(target)


setup(cmdclass={"build_py": BuildWithPanel, "sdist": SdistWithPanel})
