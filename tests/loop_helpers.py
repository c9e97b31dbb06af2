"""Start and stop a real control process for tests."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import uuid
from typing import Iterator

from server.client import LoopClient


@contextlib.contextmanager
def control_process(*extra: str, backend: str = "sim") -> Iterator[tuple[subprocess.Popen, LoopClient]]:
    """A `sealab control` subprocess on a fresh segment, and a client attached to it."""
    name = f"sealab-test-{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen([sys.executable, "-m", "server.control_process", "--shm", name, "--backend", backend,
                             *extra], stderr=subprocess.PIPE, text=True)
    client = None
    try:
        client = LoopClient.attach(name, timeout_s=20)
        yield proc, client
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
