"""Start and stop a real control process for tests; subprocess output kept in a file.

    with control_process() as (proc, client):      # `sealab control` on a fresh segment
        client.command({"op": "preset", "name": "fig4b"})

Every subprocess started through :func:`popen_logged` writes stdout and stderr to a file in
the session's log folder (``proc.log_path``); :func:`output_tail` gives its end for failure
messages, so a start-up error is never lost.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hardware import Backend
from server.ipc.client import LoopClient
from server.ipc.shm import StateSegment
from server.loop.control import ControlLoop
from server.testing.waiting import wait_until

from .leakcheck_plugin import log_dir, test_segment_name

__all__ = ["control_process", "loop_over", "output_tail", "popen_logged", "run", "segment_exists", "send",
           "stop_process", "test_segment_name"]


def popen_logged(cmd: list[str], label: str, **kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen(cmd)`` with stdout and stderr into ``<log dir>/<label>-<n>.log``
    (the path is ``proc.log_path``)."""
    folder = log_dir()
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", label)[:80]
    n = 0
    while True:
        path = folder / f"{safe}-{n}.log"
        try:
            f = open(path, "xb")  # closed below, once the child has its copy
            break
        except FileExistsError:
            n += 1
    with f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, **kwargs)
    proc.log_path = path  # type: ignore[attr-defined]
    return proc


def output_tail(proc: subprocess.Popen | None, n_lines: int = 40) -> str:
    """The last ``n_lines`` of what ``proc`` (started by :func:`popen_logged`) printed, with
    its exit status, for a failure message."""
    if proc is None:
        return "(no process)"
    path: Path | None = getattr(proc, "log_path", None)
    rc = proc.poll()
    head = f"pid {proc.pid}, " + ("still running" if rc is None else f"exited with {rc}")
    if path is None:
        return f"{head}; its output was not captured"
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as exc:
        return f"{head}; {path} unreadable: {exc}"
    tail = "\n".join(lines[-n_lines:]) if lines else "(no output)"
    return f"{head}; output ({path}):\n{tail}"


def segment_exists(name: str) -> bool:
    """The shared-memory segment ``name`` exists (on Linux, a file in /dev/shm)."""
    return os.path.exists(os.path.join("/dev/shm", name))


def stop_process(proc: subprocess.Popen, timeout_s: float = 15.0) -> int:
    """SIGTERM ``proc`` and wait for it; SIGKILL it if it has not ended after ``timeout_s``.
    Returns its exit status (negative: the signal that ended it)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@contextlib.contextmanager
def control_process(*extra: str, backend: str = "sim",
                    timeout_s: float = 30.0) -> Iterator[tuple[subprocess.Popen, LoopClient]]:
    """A `sealab control` subprocess on a fresh segment, and a client attached to it.

    On exit the process is stopped by SIGTERM (SIGKILL after 10 s, reported); a test may
    have killed it itself.  Start-up failures carry the process's output."""
    name = test_segment_name("loop")
    proc = popen_logged([sys.executable, "-m", "server.cli", "control", "--shm", name, "--backend", backend,
                         *extra], f"control-{name}")
    client: LoopClient | None = None
    try:
        got = wait_until(lambda: proc.poll() is not None or LoopClient.attach(name, timeout_s=0.5),
                         timeout_s=timeout_s, what=f"control process on {name!r} running",
                         describe=lambda: output_tail(proc))
        if got is True:
            raise AssertionError(f"the control process on {name!r} ended at start: {output_tail(proc)}")
        client = got
        yield proc, client
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                raise AssertionError(f"the control process did not stop on SIGTERM within 10 s: "
                                     f"{output_tail(proc)}") from None


@contextlib.contextmanager
def loop_over(backend: Backend, **kwargs: Any) -> Iterator[ControlLoop]:
    """A ControlLoop over ``backend`` (opened here) on a fresh segment; both closed after."""
    seg = StateSegment.create(test_segment_name("unit"))
    try:
        backend.open()
        yield ControlLoop(backend, seg, **kwargs)
    finally:
        try:
            backend.close()
        finally:
            seg.close(unlink=True)


def send(lp: ControlLoop, payload: dict[str, Any]) -> tuple[int, str]:
    """Send a command through the real command block, run one tick, return the ack."""
    v = lp.seg.send_command(payload)
    lp.tick()
    return lp.seg.wait_applied(v, timeout_s=5.0)


def run(lp: ControlLoop, n: int) -> None:
    for _ in range(n):
        lp.tick()
