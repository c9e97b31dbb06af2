"""A replay writer: a process that writes given records into a shared-memory segment at a
given rate, standing in for the control process (recorder tests and benchmarks).

    with ReplayWriter(name, records, rate=2000.0) as w:
        w.go(); ...; w.wait_done()

The process itself is :func:`run_replay`, started as the command line's hidden ``_replay``
subcommand (``python -m server.cli _replay --shm NAME --records FILE.npy``).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from server.ipc.shm import StateSegment
from server.protocol.layout import RECORD_DTYPE, WriterState
from server.settings import PACKAGE_ROOT

__all__ = ["REPLAY_COMMAND", "ReplayWriter", "run_replay"]

REPLAY_COMMAND = ("-m", "server.cli", "_replay")
"""How the replay process is started (after the Python executable)."""


def run_replay(*, shm: str, records: str | os.PathLike[str], rate_hz: float = 2000.0, tick_rate_hz: float = 2000.0,
               capacity: int = 65536, go: bool = False, loop: bool = False, stamp_now: bool = False) -> int:
    """The replay process: create segment ``shm`` and commit the records of the ``.npy`` file
    ``records`` (RECORD_DTYPE); returns the exit status.

    Prints ``{"event": "ready"}`` once the segment exists (declaring ``tick_rate_hz``); with
    ``go`` waits for a line on stdin before writing. Commits at ``rate_hz`` records/s (paced
    on CLOCK_MONOTONIC, in catch-up bursts), ``seq`` set by the segment; ``stamp_now``
    overwrites ``t_ns`` with the commit time; ``loop`` cycles the records forever. When the
    records run out it prints ``{"event": "done", "count": n}`` and keeps the segment until
    stdin closes or SIGTERM.

    Raises:
        ValueError: the file's records are not RECORD_DTYPE.
    """
    data = np.load(records)
    if data.dtype != RECORD_DTYPE:
        raise ValueError(f"{records}: dtype does not match RECORD_DTYPE")
    data = np.ascontiguousarray(data)
    stop = threading.Event()  # set by the stdin thread; SIGTERM sets a flag (see below)
    signalled = {"stop": False}

    def on_sigterm(_signum: int, _frame: object) -> None:
        # not stop.set(): the handler may have interrupted the main thread inside
        # stop.wait() while it holds the event's lock, and would wait for it forever
        signalled["stop"] = True

    signal.signal(signal.SIGTERM, on_sigterm)
    seg = StateSegment.create(shm, tick_rate_hz, capacity=capacity)
    try:
        seg.set_state(WriterState.RUNNING)
        print(json.dumps({"event": "ready", "pid": os.getpid()}), flush=True)
        if go:
            sys.stdin.readline()
        rec = seg.next_record()
        dst = ctypes.addressof(rec)
        src = data.ctypes.data
        size = RECORD_DTYPE.itemsize
        n_data = len(data)
        t0 = time.monotonic_ns()
        i = 0
        while not (stop.is_set() or signalled["stop"]):
            due = int((time.monotonic_ns() - t0) * rate_hz / 1e9) + 1
            if not loop:
                due = min(due, n_data)
            while i < due:
                ctypes.memmove(dst, src + (i % n_data) * size, size)
                if stamp_now:
                    rec.t_ns = time.monotonic_ns()
                seg.commit()
                i += 1
            if not loop and i >= n_data:
                break
            time.sleep(0.0005)
        print(json.dumps({"event": "done", "count": i}), flush=True)

        def wait_stdin() -> None:
            sys.stdin.read()
            stop.set()

        threading.Thread(target=wait_stdin, daemon=True).start()
        while not (stop.wait(0.05) or signalled["stop"]):
            seg.touch()
    finally:
        seg.close()
    return 0


class ReplayWriter:
    """A replay writer process (see :func:`run_replay`) driven from Python.

    ``with ReplayWriter(name, records, rate=2000.0) as w: w.go(); ...; w.wait_done()``.
    """

    def __init__(self, shm: str, records: np.ndarray, *, rate: float = 2000.0,
                 capacity: int = 65536, loop: bool = False, stamp_now: bool = False,
                 tick_rate: float = 2000.0, go: bool = True) -> None:
        self._tmp = tempfile.NamedTemporaryFile(suffix=".npy", delete=False)
        self._tmp.close()
        np.save(self._tmp.name, np.ascontiguousarray(records, dtype=RECORD_DTYPE))
        argv = [sys.executable, *REPLAY_COMMAND, "--shm", shm,
                "--records", self._tmp.name, "--rate", str(rate), "--capacity", str(capacity),
                "--tick-rate", str(tick_rate)]
        argv += ["--go"] * go + ["--loop"] * loop + ["--stamp-now"] * stamp_now
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(PACKAGE_ROOT), env.get("PYTHONPATH")]))
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env, cwd=str(PACKAGE_ROOT), bufsize=1)
        line = self.proc.stdout.readline()  # type: ignore[union-attr]
        if not line:
            self.close()
            raise RuntimeError("replay writer exited before creating the segment")
        self.name = shm

    def go(self) -> None:
        """Start writing (the writer was started with ``go=True``)."""
        self.proc.stdin.write("go\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]

    def wait_done(self, timeout_s: float = 60.0) -> int:
        """Wait until every record is committed; return the count."""
        result: list[str] = []
        stdout = self.proc.stdout
        assert stdout is not None
        t = threading.Thread(target=lambda: result.append(stdout.readline()), daemon=True)
        t.start()
        t.join(timeout_s)
        if not result or not result[0]:
            raise TimeoutError(f"replay writer not done within {timeout_s} s")
        return int(json.loads(result[0])["count"])

    def close(self) -> None:
        """Stop the writer (its segment is unlinked) and remove the records file."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()
        Path(self._tmp.name).unlink(missing_ok=True)

    def __enter__(self) -> ReplayWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

