"""Start a real `sealab serve` (control process + server) for tests."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from typing import Iterator

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(shm: str, port: int, *extra: str, recordings: str | None = None) -> subprocess.Popen:
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--shm", shm, *extra]
    if recordings:
        env["SEALAB_RECORDINGS"] = recordings
    return subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)


def wait_ready(port: int, timeout_s: float = 30.0, token: str | None = None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0, headers=headers)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if client.get("/api/status").status_code == 200:
                return client
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"sealab serve on port {port} not ready after {timeout_s} s")


def stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def kill_control_processes(shm: str) -> None:
    """End any control process left on segment ``shm`` (after a SIGKILLed server)."""
    out = subprocess.run(["pgrep", "-f", f"server.control_process --shm {shm} "], capture_output=True, text=True)
    for pid in out.stdout.split():
        with contextlib.suppress(ProcessLookupError):
            os.kill(int(pid), signal.SIGTERM)


@contextlib.contextmanager
def serve(*extra: str, recordings: str | None = None) -> Iterator[tuple[subprocess.Popen, httpx.Client, str, int]]:
    shm = f"sealab-serve-{uuid.uuid4().hex[:8]}"
    port = free_port()
    proc = start_serve(shm, port, *extra, recordings=recordings)
    try:
        client = wait_ready(port)
        yield proc, client, shm, port
        client.close()
    finally:
        stop(proc)
        kill_control_processes(shm)
