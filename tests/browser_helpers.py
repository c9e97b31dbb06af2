"""Start a real ``sealab serve`` and a headless Debian chromium for the browser tests and the
panel benchmark.

    with sealab_server() as srv:            # waits until GET /api/status answers (loop alive)
        srv.get("/api/status")
        with chromium() as browser:          # fresh user data dir; skips without /usr/bin/chromium
            page = browser.new_page()
            page.goto(srv.url)

Everything started here is stopped by its pid on exit, including the control process that
``sealab serve`` spawns in its own session.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Iterator

import httpx

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1600, "height": 1000}


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def chromium_missing() -> str | None:
    """Why the browser tests cannot run (None if they can)."""
    if not os.path.exists(CHROMIUM):
        return f"{CHROMIUM} not found (apt-get install -y chromium)"
    try:
        import playwright.sync_api  # noqa: F401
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


@contextlib.contextmanager
def sealab_server(*extra: str, timeout_s: float = 40.0, log_dir: Path | None = None,
                  auth_token: str | None = None) -> Iterator[Server]:
    """``sealab serve`` on a free port and a fresh shared-memory segment; stopped on exit.
    ``extra`` goes to the command line; ``auth_token``: send it with the helper's requests."""
    port = free_port()
    shm = f"sealab-web-{uuid.uuid4().hex[:8]}"
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="sealab-serve-"))
    log_path = log_dir / f"serve-{port}.log"
    exe = REPO / ".venv" / "bin" / "sealab"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "server.cli"]
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen([*cmd, "serve", "--port", str(port), "--shm", shm,
                                 "--recordings", str(log_dir / "recordings"), *extra], cwd=REPO,
                                stdout=logf, stderr=subprocess.STDOUT)
    srv = Server(proc, port, shm, log_path, auth_token)
    try:
        deadline = time.monotonic() + timeout_s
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
    finally:
        srv.http.close()
        pids = set(srv.control_pids) | set(descendants(proc.pid))
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        # the control process runs in its own session: make sure it ended too
        for pid in pids:
            _stop_pid(pid)


def launch(pw: Any, user_dir: str, **launch: Any) -> Any:
    """A persistent chromium context of playwright ``pw`` on the user data dir ``user_dir``."""
    return pw.chromium.launch_persistent_context(
        user_dir, executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True, viewport=VIEWPORT, **launch)


@contextlib.contextmanager
def chromium(n: int = 1, **launch_args: Any) -> Iterator[Any]:
    """``n`` separate chromium browsers (persistent contexts), each on a fresh temporary user
    data dir; yields the context (or a list of ``n`` contexts when ``n`` > 1)."""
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


def wait_until(fn, timeout_s: float = 10.0, interval_s: float = 0.1, what: str = "condition") -> Any:
    """Poll ``fn()`` until it returns something truthy; return it or raise AssertionError."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = fn()
        if last:
            return last
        time.sleep(interval_s)
    what = what() if callable(what) else what  # a callable describes the state at the timeout
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what} (last: {last!r})")


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (its threads included), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks
