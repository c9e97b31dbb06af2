"""A Dask cluster on loopback for the tests and ``sealab bench tune``: ``dask scheduler`` and
``dask worker`` (Dask's own commands, the venv's) as processes of their own."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = ["dask_command", "loopback_cluster"]


def dask_command() -> str:
    """The ``dask`` command beside this interpreter."""
    return str(Path(sys.executable).with_name("dask"))


@contextlib.contextmanager
def loopback_cluster(log_dir: Path, workers: int = 2, timeout_s: float = 60.0
                     ) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """A scheduler and ``workers`` workers (one thread each, no nanny: killing a worker's
    process kills the worker) on 127.0.0.1; yields the scheduler's address and the workers'
    processes; stops them all on exit.  Their output goes to ``log_dir``.  The scheduler binds
    a free port (``--port 0``) and writes its address to a scheduler file (Dask's own way to
    tell it; a port found free before the start could be taken first), read within ``timeout_s``."""
    log_dir.mkdir(parents=True, exist_ok=True)
    info = log_dir / "scheduler.json"
    info.unlink(missing_ok=True)

    def start(*args: str, log: str) -> subprocess.Popen:
        return subprocess.Popen([dask_command(), *args], stdout=(log_dir / log).open("w"), stderr=subprocess.STDOUT)

    procs = [start("scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file", str(info),
                   "--no-dashboard", log="scheduler.log")]
    try:
        addr = _address(info, procs[0], log_dir / "scheduler.log", timeout_s)
    except BaseException:
        _stop(procs)
        raise
    ws = [start("worker", addr, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", f"w{i}",
                log=f"worker{i}.log") for i in range(workers)]
    procs += ws
    try:
        yield addr, ws
    finally:
        _stop(procs)


def _address(info: Path, scheduler: subprocess.Popen, log: Path, timeout_s: float) -> str:
    """The address the scheduler wrote to ``info`` (RuntimeError, with its output, if it
    exits first or does not write it within ``timeout_s``)."""
    t0 = time.monotonic()
    while True:
        with contextlib.suppress(OSError, ValueError, KeyError):  # not written yet, or half
            return str(json.loads(info.read_text())["address"])
        if scheduler.poll() is not None or time.monotonic() - t0 > timeout_s:
            state = f"exited with {scheduler.returncode}" if scheduler.poll() is not None else f"no {info.name}"
            raise RuntimeError(f"dask scheduler: {state} after {time.monotonic() - t0:.1f} s:\n"
                               f"{log.read_text(errors='replace')}")
        time.sleep(0.05)


def _stop(procs: list[subprocess.Popen]) -> None:
    """Workers first: killed (they hold nothing); the scheduler (the first) stopped."""
    for p in reversed(procs):
        if p.poll() is None:
            (p.terminate if p is procs[0] else p.kill)()
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
