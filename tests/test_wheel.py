"""The wheel as a user gets it: built from the checkout, installed into a fresh venv outside
it, and run from another folder.

The module builds the wheel once, the way it reaches a user from the package index:
``python -m build`` of a copy of the checkout's files makes the sdist, then the wheel from
the sdist (so the build writes nothing into the checkout: no ``build/``, ``*.egg-info``,
``web/node_modules`` or ``server/_panel``; uPlot comes from the npm registry at build time).
It then creates a venv with
the base interpreter and installs the wheel into it (its dependencies are those the test
run's venv installed from the package index, seen through a ``.pth`` file; ``pip check``
proves the wheel's requirements are met).  Every command then runs the
installed ``sealab`` with the current folder in the test's tmp folder and PYTHONPATH unset,
so nothing of the checkout can be imported.

Needs npm and network access to the npm registry and the package index (or their caches):
about 15 s with a warm npm cache.  Skipped without npm, git (to list the checkout's files) or
/usr/bin/chromium.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import tarfile
import time
import uuid
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.settings import CHECKOUT, ENV_SHM_CLEANUP_PREFIX
from server.testing.browser import (
    VIEWPORT,
    announced_port,
    chromium,
    chromium_missing,
    descendants,
    plot_areas,
    plot_contents,
)
from server.testing.waiting import wait_until
from tests.web.panel_helpers import QUIET


def _missing() -> str | None:
    if CHECKOUT is None:
        return "runs from an installed package, not a checkout"
    if shutil.which("git") is None or not (CHECKOUT / ".git").exists():
        return "needs git and a git checkout (the wheel is built from the checkout's files)"
    if shutil.which("npm") is None:
        return "needs npm (the wheel's uPlot comes from the npm registry)"
    return chromium_missing()


#: (one worker runs the module: the wheel and its venv are built once)
pytestmark = [pytest.mark.xdist_group("wheel"), pytest.mark.slow, pytest.mark.browser,
              pytest.mark.timeout(1200),
              pytest.mark.skipif(_missing() is not None, reason=_missing() or "")]

BUILD_TIMEOUT_S = 300.0  #: pip wheel (with npm install of uPlot), s
INSTALL_TIMEOUT_S = 600.0  #: pip install of the wheel and its dependencies, s
WAIT_S = 40.0  #: waits for the server or the page, s (generous: the machine may be loaded)
WAIT_MS = int(WAIT_S * 1000)

#: what a build may leave in a source tree; none of it may appear in (or change in) the checkout
BUILD_ARTEFACTS = ("build", "dist", "web/node_modules", "web/package-lock.json", "server/_panel")


@dataclass
class Installed:
    """The wheel installed into a fresh venv."""

    wheel: Path
    sdist: Path
    venv: Path
    site: Path  #: the folder holding the installed ``server/``, ``hardware/`` and ``control_core/``
    run_dir: Path  #: the current folder of every command (neither the checkout nor the venv)
    env: dict[str, str]
    timings: dict[str, float] = field(default_factory=dict)
    artefacts_before: dict[str, int | None] = field(default_factory=dict)
    artefacts_after: dict[str, int | None] = field(default_factory=dict)

    def bin(self, name: str) -> str:
        return str(self.venv / "bin" / name)

    def run(self, *cmd: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
        """``cmd`` in the run folder with the installed package's environment; must succeed."""
        p = subprocess.run(cmd, cwd=self.run_dir, env=self.env, capture_output=True, text=True, timeout=timeout_s)
        assert p.returncode == 0, f"{' '.join(cmd)} exited with {p.returncode}:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        return p


def _artefacts(root: Path) -> dict[str, int | None]:
    """Modification time (ns) of each build artefact in ``root`` (None if absent)."""
    paths = [root / p for p in BUILD_ARTEFACTS] + sorted(root.glob("*.egg-info")) + sorted(root.glob("*/*.egg-info"))
    out: dict[str, int | None] = {}
    for p in paths:
        try:
            out[str(p.relative_to(root))] = p.stat().st_mtime_ns
        except FileNotFoundError:
            out[str(p.relative_to(root))] = None
    return out


def _copy_checkout(src: Path, dst: Path) -> None:
    """The checkout's files as git sees them (tracked and untracked, without the ignored
    ones: no venv, node_modules or earlier build output) copied to ``dst``."""
    listing = subprocess.run(["git", "-C", str(src), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                             capture_output=True, check=True).stdout.decode()
    for rel in filter(None, listing.split("\0")):
        f = src / rel
        if f.is_symlink() or not f.is_file():  # deleted in the work tree, or a link like .venv
            continue
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dst / rel)


def _clean_env(venv: Path) -> dict[str, str]:
    """The environment of a user of the installed package: no PYTHONPATH, no other venv, no
    coverage hooks of the test run, no API token; the venv's bin first on PATH."""
    drop = {"PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV", "SEALAB_TOKEN"}
    env = {k: v for k, v in os.environ.items() if k not in drop and not k.startswith("COVERAGE")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    """The wheel built from a copy of the checkout and installed into a fresh venv."""
    assert CHECKOUT is not None
    tmp = tmp_path_factory.mktemp("wheel")
    timings: dict[str, float] = {}
    before = _artefacts(CHECKOUT)

    t0 = time.monotonic()
    src = tmp / "src"
    _copy_checkout(CHECKOUT, src)
    dist = tmp / "dist"
    # the way a wheel reaches a user from the package index: the sdist, then the wheel built
    # from the unpacked sdist (``build`` from PyPI, a test dependency)
    env = {k: v for k, v in os.environ.items() if not k.startswith("COVERAGE")}
    p = subprocess.run([sys.executable, "-m", "build", "-o", str(dist), str(src)], capture_output=True, text=True,
                       timeout=BUILD_TIMEOUT_S, cwd=tmp, env=env)
    assert p.returncode == 0, f"python -m build failed:\n{p.stdout[-4000:]}\n{p.stderr[-4000:]}"
    wheels, sdists = sorted(dist.glob("sealab-*.whl")), sorted(dist.glob("sealab-*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, (wheels, sdists)
    timings["build_s"] = time.monotonic() - t0

    t0 = time.monotonic()
    venv = tmp / "venv"
    base = getattr(sys, "_base_executable", None) or sys.executable
    subprocess.run([base, "-m", "venv", str(venv)], check=True, timeout=120, cwd=tmp)
    env = _clean_env(venv)
    vpy = str(venv / "bin" / "python")
    # the dependencies: those the test run's own venv installed from the package index, seen
    # through a .pth line after the fresh venv's site-packages (installing them again costs
    # 30 s); the wheel itself goes in with --no-deps, and `pip check` then proves that what it
    # declares is satisfied.  The .pth adds a folder only: the editable install of the
    # checkout in that folder (its own .pth) is not processed, so it cannot shadow the wheel.
    fresh_site = subprocess.run([vpy, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                                capture_output=True, text=True, check=True, cwd=tmp, env=env).stdout.strip()
    deps_site = sysconfig.get_path("purelib")
    Path(fresh_site, "_sealab_test_dependencies.pth").write_text(deps_site + "\n")
    p = subprocess.run([vpy, "-m", "pip", "install", "-q", "--no-deps", str(wheels[0])],
                       capture_output=True, text=True, timeout=INSTALL_TIMEOUT_S, cwd=tmp, env=env)
    assert p.returncode == 0, f"pip install of the wheel failed:\n{p.stdout[-4000:]}\n{p.stderr[-4000:]}"
    p = subprocess.run([vpy, "-m", "pip", "check"], capture_output=True, text=True, timeout=120, cwd=tmp, env=env)
    assert p.returncode == 0, f"the wheel's dependencies are not satisfied:\n{p.stdout[-4000:]}\n{p.stderr[-4000:]}"
    timings["venv_install_s"] = time.monotonic() - t0

    run_dir = tmp / "elsewhere"
    run_dir.mkdir()
    site = subprocess.run([str(venv / "bin" / "python"), "-c", "import server, pathlib; "
                           "print(pathlib.Path(server.__file__).resolve().parent.parent)"],
                          capture_output=True, text=True, check=True, cwd=run_dir, env=env).stdout.strip()
    inst = Installed(wheel=wheels[0], sdist=sdists[0], venv=venv, site=Path(site), run_dir=run_dir, env=env,
                     timings=timings, artefacts_before=before, artefacts_after=_artefacts(CHECKOUT))
    print(f"wheel {inst.wheel.name} ({inst.wheel.stat().st_size / 1e3:.0f} kB):",
          {k: round(v, 1) for k, v in timings.items()})
    return inst


def test_build_leaves_the_checkout_alone(installed):
    """test that building the wheel created or changed no build output in the checkout."""
    assert installed.artefacts_after == installed.artefacts_before


def test_sdist_carries_the_sources_and_the_wheel_every_module(installed):
    """test that the sdist carries the panel's sources (no node_modules, no built panel) and
    that the wheel built from it holds every Python module of the checkout's packages (git's
    listing), the panel's HTML and the DBC file."""
    assert CHECKOUT is not None
    with tarfile.open(installed.sdist) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    assert {"web/index.html", "web/js/main.js", "web/package.json", "hardware/sea_protocol.dbc"} <= names
    assert not any("node_modules" in n or n.startswith("server/_panel") for n in names), sorted(names)
    listing = subprocess.run(["git", "-C", str(CHECKOUT), "ls-files", "--cached", "--others", "--exclude-standard",
                              "control_core", "hardware", "server"], capture_output=True, text=True, check=True)
    modules = {n for n in listing.stdout.split() if n.endswith((".py", ".dbc")) and (CHECKOUT / n).is_file()}
    with zipfile.ZipFile(installed.wheel) as whl:
        in_wheel = set(whl.namelist())
    assert modules and modules <= in_wheel, sorted(modules - in_wheel)
    assert {"server/_panel/index.html", "server/_panel/js/main.js"} <= in_wheel


def test_installed_outside_the_checkout(installed):
    """test that the venv imports the installed package, not the checkout, and runs as an install."""
    assert installed.site.is_relative_to(installed.venv), installed.site
    out = installed.run(installed.bin("python"), "-c", "import json, control_core, hardware, server.settings as s; "
                        "print(json.dumps({'checkout': str(s.CHECKOUT), 'web': str(s.web_dir()), "
                        "'files': [m.__file__ for m in (control_core, hardware, s)]}))").stdout
    seen = json.loads(out)
    assert seen["checkout"] == "None", seen
    assert Path(seen["web"]) == installed.site / "server" / "_panel", seen
    assert all(Path(f).is_relative_to(installed.site) for f in seen["files"]), seen


def test_wheel_carries_the_panel_and_the_dbc(installed):
    """test that the install holds the panel (HTML, CSS, every JS module of web/), uPlot's
    files the panel references, and the CAN protocol's DBC file."""
    panel = installed.site / "server" / "_panel"
    assert CHECKOUT is not None
    for rel in ("index.html", "js/main.js", "css/panel.css"):
        assert (panel / rel).is_file(), rel
    web_js = {p.relative_to(CHECKOUT / "web") for p in (CHECKOUT / "web" / "js").rglob("*.js")}
    panel_js = {p.relative_to(panel) for p in (panel / "js").rglob("*.js")}
    assert web_js == panel_js, (web_js ^ panel_js)
    # every /vendor/uplot/<file> the panel names (index.html: the CSS; js/core/uplot.js: the module)
    texts = [(panel / "index.html").read_text()] + [p.read_text() for p in (panel / "js").rglob("*.js")]
    vendor = {m for t in texts for m in re.findall(r"/vendor/uplot/([\w.\-]+)", t)}
    assert {"uPlot.min.css", "uPlot.esm.js"} <= vendor, vendor
    for name in vendor:
        assert (panel / "vendor" / "uplot" / name).is_file(), name
    assert not (panel / "node_modules").exists()
    assert (installed.site / "hardware" / "sea_protocol.dbc").is_file()


def test_installed_cli_runs_a_preset_and_loads_the_can_protocol(installed):
    """test that ``sealab sim fig4b --duration 1 --json`` of the install answers JSON, and
    that the install loads the CAN protocol from its DBC file and registers its python-can
    interface."""
    out = installed.run(installed.bin("sealab"), "sim", "fig4b", "--duration", "1", "--json").stdout
    result = json.loads(out)
    assert result["preset"] == "fig4b"
    assert result["params"]["duration_s"] == 1.0
    out = installed.run(installed.bin("python"), "-c", """if True:
        import json
        from importlib.metadata import entry_points
        from hardware.can_protocol import DBC_PATH, load_database
        db = load_database()
        print(json.dumps({"dbc": str(DBC_PATH), "messages": sorted(m.name for m in db.messages),
                          "can": sorted(e.name for e in entry_points(group="can.interface"))}))""").stdout
    seen = json.loads(out)
    assert Path(seen["dbc"]).is_relative_to(installed.site), seen
    assert len(seen["messages"]) >= 4, seen
    assert "sealab-tcp" in seen["can"], seen


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class _Serve:
    """The installed ``sealab serve`` on a free port (``--port 0``: :meth:`wait_alive` reads the
    port it bound) and a fresh segment, from the run folder."""

    def __init__(self, inst: Installed) -> None:
        prefix = os.environ.get(ENV_SHM_CLEANUP_PREFIX) or "sealab-wheeltest-"
        self.shm = f"{prefix}wheel-{uuid.uuid4().hex[:8]}"
        self.log_path = inst.run_dir.parent / f"serve-{self.shm}.log"
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [inst.bin("sealab"), "serve", "--port", "0", "--shm", self.shm,
                 "--recordings", str(inst.run_dir.parent / "recordings")],
                cwd=inst.run_dir, env=inst.env, stdout=log, stderr=subprocess.STDOUT)
        self.port, self.url = 0, ""
        self.http = httpx.Client(timeout=10.0)  # given the server's address by wait_alive
        self.pids: set[int] = set()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def wait_alive(self) -> None:
        self.port = announced_port(self.proc, self.log_path, WAIT_S)
        self.url = f"http://127.0.0.1:{self.port}"
        self.http.close()
        self.http = httpx.Client(base_url=self.url, timeout=10.0)

        def alive() -> bool:
            assert self.proc.poll() is None, f"sealab serve exited with {self.proc.returncode}:\n{self.log()}"
            try:
                r = self.http.get("/api/status", timeout=2.0)
            except httpx.HTTPError:
                return False
            return r.status_code == 200 and bool(r.json().get("alive"))

        wait_until(alive, timeout_s=WAIT_S, interval_s=0.2, what="GET /api/status of the installed sealab serve",
                   describe=self.log)
        self.pids = set(descendants(self.proc.pid))

    def stop(self) -> list[str]:
        """SIGTERM, as a user stops it; what it left (processes, the segment), then ended."""
        self.http.close()
        pids = self.pids | set(descendants(self.proc.pid))
        left: list[str] = []
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                left.append(f"sealab serve (pid {self.proc.pid}) still running 15 s after SIGTERM")
                self.proc.kill()
                self.proc.wait()
        segment = Path("/dev/shm") / self.shm
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and (any(_alive(p) for p in pids) or segment.exists()):
            time.sleep(0.05)
        left += [f"pid {p} still running" for p in sorted(pids) if _alive(p)]
        if segment.exists():
            left.append(f"segment {segment} not removed")
        for p in pids:  # nothing outlives the test
            if _alive(p):
                os.kill(p, signal.SIGKILL)
        if segment.exists() and not any(_alive(p) for p in pids):
            segment.unlink()
        return left


@pytest.fixture
def serve(installed) -> Iterator[_Serve]:
    srv = _Serve(installed)
    ok = False
    try:
        srv.wait_alive()
        assert srv.pids, f"sealab serve started no control process:\n{srv.log()}"
        yield srv
        ok = True
    finally:
        left = srv.stop()
        if ok:  # (an error in the test is the one to report)
            assert not left, f"sealab serve stopped by SIGTERM left: {'; '.join(left)}\n{srv.log()}"


def _summary(page: Any) -> dict[str, Any]:
    return page.evaluate("window.__sealab.summary()")


def test_installed_serve_panel_loads_and_plots_move(installed, serve, tmp_path):
    """test that ``sealab serve`` of the install, started from another folder, serves the
    panel and uPlot (each request 200), the panel opens in chromium without page errors, a
    preset runs from its picker, every plot advances and the screenshot (in tmp_path) shows
    every plot drawn; the viser client is served too.  SIGTERM then ends the server, its
    control process and its segment (the ``serve`` fixture)."""
    r = serve.http.get("/viser/")
    assert r.status_code == 200 and "<html" in r.text.lower(), (r.status_code, r.text[:200])
    responses: list[tuple[str, int]] = []
    failed: list[str] = []
    errors: list[str] = []
    with chromium() as ctx:
        page = ctx.new_page()
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("response", lambda r: responses.append((r.url, r.status)))
        page.on("requestfailed", lambda r: failed.append(f"{r.url}: {r.failure}"))
        page.goto(serve.url + "/?" + QUIET)
        page.wait_for_function("window.__sealab !== undefined", timeout=WAIT_MS)
        wait_until(lambda: page.locator("#preset-select option").count() > 1, timeout_s=WAIT_S, what="presets listed")
        page.select_option("#preset-select", "fig4b")
        page.click("#preset-run")
        wait_until(lambda: (serve.http.get("/api/status").json()["preset"] or {}).get("name") == "fig4b",
                   timeout_s=WAIT_S, what="preset fig4b running", describe=lambda: serve.http.get("/api/status").json())
        first = wait_until(lambda: (s := _summary(page)) and s["plots"]
                           and all(p["points"] > 10 for p in s["plots"].values()) and s,
                           timeout_s=WAIT_S, what="plots drawn", describe=lambda: _summary(page))
        second = wait_until(lambda: (s := _summary(page))
                            and all(p["lastT"] > first["plots"][k]["lastT"] + 0.3 for k, p in s["plots"].items())
                            and s["stream"]["frames"] > first["stream"]["frames"] and s,
                            timeout_s=WAIT_S, what="every plot advanced by 0.3 s",
                            describe=lambda: (first, _summary(page)))
        areas = plot_areas(page)
        assert {a["id"] for a in areas} == set(second["plots"]), (areas, second)
        assert page.locator(".plot").count() == len(areas)
        png = tmp_path / "installed-panel.png"

        def drawn() -> dict[str, Any] | None:
            page.screenshot(path=str(png))
            seen = plot_contents(png, areas, VIEWPORT["width"])
            return seen if all(s["std"] > 0.03 and s["traces"]["pixels"] >= 150 for s in seen.values()) else None

        wait_until(drawn, timeout_s=WAIT_S, interval_s=0.5, what="every plot drawn in the screenshot",
                   describe=lambda: plot_contents(png, areas, VIEWPORT["width"]) if png.exists() else None)
        print(f"screenshot: {png}")
    assert errors == [], errors
    assert failed == [], failed
    bad = [(u, s) for u, s in responses if s >= 400]
    assert bad == [], bad
    uplot = {u.rsplit("/", 1)[1]: s for u, s in responses if "/vendor/uplot/" in u}
    assert uplot.get("uPlot.esm.js") == 200 and uplot.get("uPlot.min.css") == 200, uplot
