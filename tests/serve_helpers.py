"""Start a real `sealab serve` (control process + server) for tests.

    with serve("--no-viser", recordings=str(tmp_path)) as (proc, api, shm, port):
        api.get("/api/status")

:func:`serve` checks its own clean-up instead of hiding it: on exit it stops the server by
SIGTERM and asserts that the server exited, that the control process it started ended and
that its segment is gone, and that nothing else the server started still runs (with
``--keep-loop`` it asserts the loop survived, then stops it itself and checks the same).  A
test that kills the server or the loop itself must leave things so that this holds (e.g. stop
an orphaned loop).  What is left despite that is killed, after the failure names it.

The server's output (and its control process's, which shares it) goes to a file, shown in
every time-out and failure message.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import httpx

from server.ipc.shm import StateSegment, pid_alive
from server.testing.browser import announced_port, cmdline
from server.testing.waiting import WaitTimeout, wait_until

from .loop_helpers import (
    output_tail,
    popen_logged,
    segment_exists,
    stop_process,
    test_segment_name,
)

__all__ = ["descendants", "free_port", "serve", "start_serve", "stop", "test_segment_name", "wait_ready",
           "writer_pid"]

_started: dict[int, subprocess.Popen] = {}  # port -> the `sealab serve` started on it


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(shm: str, port: int, *extra: str, recordings: str | None = None) -> subprocess.Popen:
    """Start ``sealab serve --port PORT --shm SHM *extra`` with its output in a log file."""
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--shm", shm, *extra]
    if recordings:
        env["SEALAB_RECORDINGS"] = recordings
    proc = popen_logged(cmd, f"serve-{shm}-{port}", env=env)
    _started[port] = proc
    return proc


def wait_ready(port: int, timeout_s: float = 30.0, token: str | None = None,
               proc: subprocess.Popen | None = None) -> httpx.Client:
    """A client of the server on ``port`` once ``/api/status`` answers 200.

    Fails at once if the server (``proc``, by default the one :func:`start_serve` started on
    ``port``) exits, and on time-out; both messages carry its output."""
    proc = proc or _started.get(port)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0, headers=headers)
    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            client.close()
            raise AssertionError(f"sealab serve on port {port} ended before it was ready: {output_tail(proc)}")
        try:
            r = client.get("/api/status")
            if r.status_code == 200:
                return client
            last = f"{r.status_code} {r.text[:200]}"
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0.1)
    client.close()
    raise TimeoutError(f"sealab serve on port {port} not ready after {timeout_s} s (last answer: {last}); "
                       f"{output_tail(proc)}")


def stop(proc: subprocess.Popen | None) -> int | None:
    """SIGTERM the server and wait for it (SIGKILL after 15 s); its exit status."""
    if proc is None:
        return None
    return stop_process(proc, timeout_s=15.0)


def writer_pid(shm: str) -> int:
    """The pid of the control process writing segment ``shm``."""
    seg = StateSegment.attach(shm)
    try:
        return int(seg.writer_pid)
    finally:
        seg.close()


def descendants(pid: int) -> list[int]:
    """The live descendants of ``pid`` (children, their children, ...)."""
    out: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for task in tasks:
            try:
                with open(f"/proc/{p}/task/{task}/children") as f:
                    kids = [int(c) for c in f.read().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def _left_behind(shm: str, pids: list[int]) -> list[str]:
    left = [f"process {p} ({cmdline(p)})" for p in pids if pid_alive(p)]
    if segment_exists(shm):
        left.append(f"segment /dev/shm/{shm}")
    return left


def _kill(pids: list[int], shm: str) -> None:
    for p in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    with contextlib.suppress(WaitTimeout):  # a kill is delivered, and an orphan reaped, a moment later
        wait_until(lambda: not any(pid_alive(p) for p in pids), timeout_s=10)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(f"/dev/shm/{shm}")


@contextlib.contextmanager
def serve(*extra: str, recordings: str | None = None,
          cleanup_timeout_s: float = 20.0) -> Iterator[tuple[subprocess.Popen, httpx.Client, str, int]]:
    """``sealab serve`` on a fresh segment and port: yields (server process, client, segment
    name, port).  On exit: see the module docstring (nothing may be left ``cleanup_timeout_s``
    after the server stopped)."""
    shm = test_segment_name("serve")
    # port 0: serve binds a free port and says which (a port found free here could be taken by
    # another process before serve binds it)
    proc = start_serve(shm, 0, *extra, recordings=recordings)
    keep_loop = "--keep-loop" in extra
    loop_pid: int | None = None
    client: httpx.Client | None = None
    body_failed = True
    port = 0
    try:
        port = announced_port(proc, proc.log_path)  # type: ignore[attr-defined]
        _started[port] = _started.pop(0)
        client = wait_ready(port, proc=proc)
        loop_pid = writer_pid(shm)
        yield proc, client, shm, port
        body_failed = False
    finally:
        if client is not None:
            client.close()
        started = descendants(proc.pid) if proc.poll() is None else []
        if loop_pid is not None and loop_pid not in started:
            started.append(loop_pid)
        loop_alive = loop_pid is not None and pid_alive(loop_pid)
        rc = stop(proc)
        _started.pop(port, None)
        problems: list[str] = []
        if rc not in (0, -signal.SIGKILL):  # a test may kill the server on purpose
            problems.append(f"sealab serve exited with {rc} on SIGTERM")
        if keep_loop and loop_alive:
            if pid_alive(loop_pid):
                # --keep-loop: the loop outlives the server; stop it as a user would, by SIGTERM
                os.kill(loop_pid, signal.SIGTERM)
            else:
                problems.append(f"--keep-loop: the control process {loop_pid} ended with the server")
        try:
            wait_until(lambda: not _left_behind(shm, started), timeout_s=cleanup_timeout_s,
                       what="the server's processes and segment gone", describe=lambda: _left_behind(shm, started))
        except WaitTimeout as exc:
            problems.append(str(exc))
        left = _left_behind(shm, started)
        if left:
            _kill([p for p in started if pid_alive(p)], shm)
        if problems and not body_failed:
            raise AssertionError(f"sealab serve did not clean up after SIGTERM: {'; '.join(problems)}; "
                                 f"(removed now: {left}); {output_tail(proc)}")
