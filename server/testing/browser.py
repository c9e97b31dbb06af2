"""Start a real ``sealab serve`` and a headless Debian chromium for the browser tests and the
panel benchmark.

    with sealab_server() as srv:            # waits until GET /api/status answers (loop alive)
        srv.get("/api/status")
        with chromium() as browser:          # fresh user data dir; skips without /usr/bin/chromium
            page = browser.new_page()
            page.goto(srv.url)

``sealab serve`` is stopped as a user stops it (SIGTERM) and must then stop what it started
itself: the control process it spawned in its own session and the recorder end, and the
shared-memory segment is removed; otherwise the context manager fails, saying what was left
(after ending it by its pid, so nothing outlives the test).  Its output goes to a file in the
log folder and is part of every error it raises.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from server.settings import CHECKOUT, ENV_SHM_CLEANUP_PREFIX, PACKAGE_ROOT

REPO = CHECKOUT or PACKAGE_ROOT
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1600, "height": 1000}


def chromium_missing() -> str | None:
    """Why the browser tests cannot run (None if they can)."""
    if not os.path.exists(CHROMIUM):
        return f"{CHROMIUM} not found (apt-get install -y chromium)"
    try:
        import playwright.sync_api  # noqa: F401 - only whether it imports
    except ImportError:
        return "playwright (python) is not installed (pip install -e '.[test]')"
    return None


def _children(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        # field 4 (ppid) follows the ")" that closes the command name
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid:
            out.append(int(d))
    return out


def descendants(pid: int) -> list[int]:
    """All descendants of ``pid`` (children first)."""
    out: list[int] = []
    todo = [pid]
    while todo:
        kids = _children(todo.pop())
        out.extend(kids)
        todo.extend(kids)
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def cmdline(pid: int) -> str:
    """The command line of process ``pid`` (at most 200 characters; "?" if it is gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()[:200]
    except OSError:
        return "?"


def _stop_pid(pid: int, timeout_s: float = 8.0) -> None:
    """SIGTERM ``pid``, then SIGKILL it if it is still there after ``timeout_s``."""
    for sig, wait_s in ((signal.SIGTERM, timeout_s), (signal.SIGKILL, 2.0)):
        if not _alive(pid):
            return
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and _alive(pid):
            time.sleep(0.05)


class Server:
    """A running ``sealab serve``: its address, pids and small HTTP helpers."""

    def __init__(self, proc: subprocess.Popen, port: int, shm: str, log_path: Path, token: str | None = None) -> None:
        self.proc = proc
        self.port = port
        self.shm = shm
        self.log_path = log_path
        self.url = f"http://127.0.0.1:{port}/"
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0, headers=headers)
        self.control_pids: list[int] = []

    @property
    def pid(self) -> int:
        return self.proc.pid

    def get(self, path: str) -> Any:
        r = self.http.get(path)
        r.raise_for_status()
        return r.json()

    def post(self, path: str, json: Any = None) -> Any:
        r = self.http.post(path, json=json)
        r.raise_for_status()
        return r.json()

    def put(self, path: str, json: Any = None) -> Any:
        r = self.http.put(path, json=json)
        r.raise_for_status()
        return r.json()

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-4000:]
        except OSError:
            return ""


PANEL_AT = re.compile(r"sealab serve: panel at http://\S+?:(\d+)/")
"""The line ``sealab serve`` prints once its web port is bound; group 1 is the port."""


def announced_port(proc: subprocess.Popen, log_path: Path, timeout_s: float = 30.0) -> int:
    """The web port a ``sealab serve --port 0`` (``proc``, its output in ``log_path``) bound,
    read from the panel's address it prints.  (A port found free before the start could be
    taken by another process before serve binds it: port 0 leaves no such gap.)

    Raises:
        RuntimeError: ``proc`` exited first (its output in the message).
        TimeoutError: no address printed in ``timeout_s`` s.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            text = log_path.read_text(errors="replace")
        except OSError:
            text = ""
        found = PANEL_AT.search(text)
        if found:
            return int(found.group(1))
        if proc.poll() is not None:
            raise RuntimeError(f"sealab serve exited with {proc.returncode} before it said its port:\n{text[-4000:]}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"sealab serve did not say its port in {timeout_s} s:\n{text[-4000:]}")
        time.sleep(0.05)


@contextlib.contextmanager
def sealab_server(*extra: str, timeout_s: float = 40.0, log_dir: Path | None = None,
                  auth_token: str | None = None) -> Iterator[Server]:
    """``sealab serve`` on a free port (``--port 0``) and a fresh shared-memory segment; stopped
    on exit.  ``extra`` goes to the command line; ``auth_token``: send it with the helper's requests."""
    shm = _segment_name("web")
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="sealab-serve-"))
    log_path = log_dir / f"serve-{shm}.log"
    exe = REPO / ".venv" / "bin" / "sealab"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "server.cli"]
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen([*cmd, "serve", "--port", "0", "--shm", shm,
                                 "--recordings", str(log_dir / "recordings"), *extra], cwd=REPO,
                                stdout=logf, stderr=subprocess.STDOUT)
    srv: Server | None = None
    ok = False
    try:
        deadline = time.monotonic() + timeout_s
        srv = Server(proc, announced_port(proc, log_path, timeout_s), shm, log_path, auth_token)
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"sealab serve exited with {proc.returncode}:\n{srv.log()}")
            try:
                st = srv.http.get("/api/status", timeout=2.0)
                if st.status_code == 200 and st.json().get("alive"):
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"sealab serve did not answer /api/status in {timeout_s} s:\n{srv.log()}")
            time.sleep(0.2)
        srv.control_pids = descendants(proc.pid)
        yield srv
        ok = True
    finally:
        if srv is not None:
            srv.http.close()
        pids = set(srv.control_pids if srv is not None else ()) | set(descendants(proc.pid))
        left: list[str] = []
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                left.append(f"sealab serve (pid {proc.pid}) still running 15 s after SIGTERM")
                proc.kill()
                proc.wait()
        # what it started must end with it (the control process runs in its own session)
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and (any(_alive(p) for p in pids) or os.path.exists(f"/dev/shm/{shm}")):
            time.sleep(0.05)
        left += [f"pid {p} ({cmdline(p)}) still running" for p in sorted(pids) if _alive(p)]
        if os.path.exists(f"/dev/shm/{shm}"):
            left.append(f"segment /dev/shm/{shm} not removed")
        for pid in pids:  # nothing outlives the test, whatever happened
            _stop_pid(pid)
        if os.path.exists(f"/dev/shm/{shm}") and not any(_alive(p) for p in pids):
            os.unlink(f"/dev/shm/{shm}")
        if left and ok and srv is not None:  # (an error in the body is the one to report)
            raise AssertionError(f"sealab serve stopped by SIGTERM left: {'; '.join(left)}\n{srv.log()}")


def _segment_name(kind: str) -> str:
    """A fresh segment name: under the test session's prefix (``SEALAB_SHM_CLEANUP_PREFIX``,
    set by ``tests/leakcheck_plugin.py``), else ``sealab-<kind>-<8 hex>`` (``sealab bench panel``)."""
    prefix = os.environ.get(ENV_SHM_CLEANUP_PREFIX) or "sealab-"
    return f"{prefix}{kind}-{uuid.uuid4().hex[:8]}"


def launch(pw: Any, user_dir: str, **launch: Any) -> Any:
    """A persistent chromium context of playwright ``pw`` on the user data dir ``user_dir``."""
    return pw.chromium.launch_persistent_context(
        user_dir, executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True, **{"viewport": VIEWPORT, **launch})


#: the browser :func:`shared_chromium` keeps open: playwright, browser, the thread using them
_shared: dict[str, Any] = {}


@contextlib.contextmanager
def shared_chromium() -> Iterator[None]:
    """While open, :func:`chromium` gives fresh contexts (their own cookies, storage and cache,
    like a new incognito window) of one chromium started once, instead of starting a browser
    for each: the test session uses it (a launch costs 1.5–3 s on a 2-core machine).  The
    browser is closed on exit; one that crashed is started again when next asked for."""
    _shared.clear()
    _shared["on"] = True
    try:
        yield
    finally:
        browser, pw = _shared.get("browser"), _shared.get("pw")
        _between_uses(False)
        _shared.clear()
        try:
            if browser is not None:
                browser.close()
        finally:
            if pw is not None:
                pw.stop()


def _between_uses(idle: bool) -> None:
    """Mark playwright's event loop as not running while no page of the shared browser is in
    use (``idle``: a use ended, and no other is open around it), and as running again before
    the next use.  Playwright's sync API leaves
    its loop marked running between its calls, so ``asyncio.run`` (a test of an async client)
    would refuse to start for the rest of the session; inside ``with sync_playwright()`` the
    same holds, which is why a browser started per test never showed it."""
    loop = getattr(_shared.get("cm"), "_loop", None)  # (playwright's context manager keeps it)
    if loop is None or loop.is_closed() or (idle and _shared.get("uses", 0) > 0):
        return
    asyncio._set_running_loop(None if idle else loop)  # what playwright itself does after each call


def _shared_browser() -> Any | None:
    """The shared browser (started on first use), or None outside :func:`shared_chromium` or
    on another thread than the one that started it (playwright's sync API is per thread)."""
    if not _shared.get("on") or _shared.get("thread", threading.get_ident()) != threading.get_ident():
        return None
    _between_uses(False)
    browser = _shared.get("browser")
    if browser is not None and browser.is_connected():
        return browser
    if "pw" not in _shared:
        from playwright.sync_api import sync_playwright

        _shared["cm"] = cm = sync_playwright()
        _shared["pw"] = cm.start()
        _shared["thread"] = threading.get_ident()
    _shared["browser"] = _shared["pw"].chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                      headless=True)
    return _shared["browser"]


@contextlib.contextmanager
def chromium(n: int = 1, **launch_args: Any) -> Iterator[Any]:
    """``n`` separate chromium browsers (persistent contexts), each on a fresh temporary user
    data dir; yields the context (or a list of ``n`` contexts when ``n`` > 1).  Inside
    :func:`shared_chromium`, ``n`` fresh contexts of its browser (``launch_args`` are then
    context options); one may be opened inside another.

    A page that ran software WebGL (the 3D view) goes in a context of its own: closed as a
    tab of another page's context, it stopped that page drawing frames for 2–10 s (no
    requestAnimationFrame, which a click's stability check waits for); closed with its own
    context, it does not."""
    browser = _shared_browser()
    if browser is not None:
        ctxs = []
        _shared["uses"] = _shared.get("uses", 0) + 1  # (a use may be opened inside another)
        try:
            for _ in range(n):
                ctxs.append(browser.new_context(**{"viewport": VIEWPORT, **launch_args}))
            yield ctxs[0] if n == 1 else ctxs
        finally:
            try:
                for c in ctxs:
                    c.close()
            finally:
                _shared["uses"] -= 1
                _between_uses(True)
        return
    from playwright.sync_api import sync_playwright

    dirs = [tempfile.mkdtemp(prefix="sealab-chromium-") for _ in range(n)]
    try:
        with sync_playwright() as pw:
            ctxs = []
            try:
                for d in dirs:
                    ctxs.append(launch(pw, d, **launch_args))
                yield ctxs[0] if n == 1 else ctxs
            finally:
                for c in ctxs:
                    c.close()
    finally:
        for d in dirs:
            shutil.rmtree(d, ignore_errors=True)


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (its threads included), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks


# -- what the panel's plots show, from a screenshot ------------------------------------------

_PLOTS_JS = """() => window.__sealab.plots.plots.map((p) => {
    const r = p.root.querySelector('.u-over').getBoundingClientRect();
    return {id: p.def.id, colours: p.def.sigs.filter((s) => s.show !== false).map((s) => s.color),
            box: [r.x, r.y, r.width, r.height]}; })"""


def plot_areas(page: Any) -> list[dict[str, Any]]:
    """The panel's plots: ``id``, the ``colours`` of their shown signals (``#rrggbb``, in
    the plot's order) and the ``box`` of their plotting area (x, y, width, height in CSS px)."""
    return page.evaluate(_PLOTS_JS)


def read_png(path: str | Path) -> Any:
    """A PNG as an (H, W, 3) float array in [0, 1] (matplotlib.image)."""
    import matplotlib.image as mpimg
    import numpy as np

    img = np.asarray(mpimg.imread(str(path)), dtype=np.float64)
    return img[:, :, :3]


def colour_stats(region: Any, colours: list[str], tol: float = 0.08) -> dict[str, Any]:
    """Pixels of any of ``colours`` (``#rrggbb``, each channel within ``tol``) in ``region``
    (H, W, 3): their number, the fractions of the region's width and height they span, and
    the pixels of each colour (``by_colour``)."""
    import numpy as np

    masks = {}
    for c in colours:
        rgb = np.array([int(c[i:i + 2], 16) / 255 for i in (1, 3, 5)])
        masks[c] = np.abs(region - rgb).max(axis=2) <= tol
    m = np.logical_or.reduce(list(masks.values())) if masks else np.zeros(region.shape[:2], bool)
    cols, rows = np.nonzero(m.any(axis=0))[0], np.nonzero(m.any(axis=1))[0]

    def span(idx: Any, n: int) -> float:
        return float(idx.max() - idx.min() + 1) / n if idx.size else 0.0

    return {"pixels": int(m.sum()), "width": span(cols, region.shape[1]), "height": span(rows, region.shape[0]),
            "by_colour": {c: int(v.sum()) for c, v in masks.items()}}


def plot_contents(png: str | Path, areas: list[dict[str, Any]], viewport_width_px: float) -> dict[str, Any]:
    """For each plot of ``areas`` (:func:`plot_areas`), what the screenshot ``png`` shows in
    its plotting area: ``std`` of the pixel values and the ``traces`` drawn in the colours of
    its shown signals (:func:`colour_stats`)."""
    img = read_png(png)
    scale = img.shape[1] / viewport_width_px  # device pixels per CSS px
    out: dict[str, Any] = {}
    for a in areas:
        x, y, w, h = (round(v * scale) for v in a["box"])
        region = img[y:y + h, x:x + w]
        out[a["id"]] = {"size": (w, h), "std": float(region.std()) if region.size else 0.0,
                        "traces": colour_stats(region, a["colours"])}
    return out


def warm_up(http: Any, timeout_s: float = 60.0) -> None:
    """Wait until the loop behind ``http`` (an httpx client of a server) applies a costly
    command (one its worker thread prepares) within the server's answer timeout: the first
    one after start can take longer (imports, under coverage on a loaded machine) and is then
    answered 503 although it is applied later.  Retries a harmless one (free motion) on 503."""
    seen: list[str] = []

    def applied() -> bool:
        r = http.put("/api/sim/environment", json={"type": "free"})
        if r.status_code != 503:
            assert r.status_code == 200, f"PUT /api/sim/environment: {r.status_code} {r.text[:300]}"
            return True
        seen.append(r.text[:200])
        return False

    from server.testing.waiting import wait_until

    wait_until(applied, timeout_s=timeout_s, interval_s=0.2, what="the loop to apply a command in time",
               describe=lambda: seen[-3:])
