"""Where the simulations of a study (or a sweep) run: a local process pool on all cores, or a
Dask distributed cluster (``tcp://HOST:PORT``).  Both give ``concurrent.futures`` futures, so
a study's loop is the same for both; Dask does the scheduling, and re-runs a task whose
worker died (a task's own exception is returned, never retried: a simulation is
deterministic).

The cluster is started with Dask's own commands (docs/tuning.md)::

    dask scheduler --port 8786                  # one machine
    dask worker tcp://HOST:8786 --nthreads 1    # each machine, as many as it has cores
"""

from __future__ import annotations

import multiprocessing
import os
import socket
import threading
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

__all__ = ["ClusterError", "DaskCluster", "Execution", "LocalPool", "open_execution"]

CONNECT_TIMEOUT_S = 3.0
HANDSHAKE_TIMEOUT_S = 10.0
"""After a connection is made, the time a scheduler has to send its handshake, s (a loaded
scheduler's event loop may answer late; a port that never answers is given up then)."""


class ClusterError(RuntimeError):
    """The Dask scheduler cannot be reached (or has no workers when asked for them)."""


def _lower_priority(increment: int) -> None:
    """Pool initializer: the simulations yield to the live control loop and the server."""
    try:
        os.nice(increment)
    except OSError:
        pass


class Execution:
    """Runs functions somewhere; ``slots`` is how many run at once."""

    where = "?"

    @property
    def slots(self) -> int:
        raise NotImplementedError

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> Execution:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LocalPool(Execution):
    """A process pool of ``jobs`` processes (default: every core), started lazily (spawned:
    safe beside the server's threads, and nothing left running when it closes), ``nice``
    steps below this process's priority."""

    def __init__(self, jobs: int | None = None, *, nice: int = 5) -> None:
        self.jobs = max(1, jobs or os.cpu_count() or 1)
        self.nice = nice
        self.where = f"{self.jobs} local process{'es' if self.jobs > 1 else ''}"
        self._pool: ProcessPoolExecutor | None = None

    @property
    def slots(self) -> int:
        return self.jobs

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.jobs, initializer=_lower_priority, initargs=(self.nice,),
                                             mp_context=multiprocessing.get_context("spawn"))
        return self._pool.submit(fn, *args)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _unreachable(address: str, timeout_s: float) -> str | None:
    """Why a TCP connection to a ``tcp://HOST:PORT`` address cannot be made, at once when it
    is refused (no process listens on the port: Dask would retry for the whole timeout) or
    after ``timeout_s`` (s) without an answer; ``None`` when it is made, and for other schemes
    or errors (Dask then says what it finds).  A scheduler notes the probe at its info level
    only ("Connection from … closed before handshake completed")."""
    scheme, _, rest = address.partition("://")
    host, _, port = rest.rpartition(":")
    if scheme != "tcp" or not port.isdigit():
        return None
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except ConnectionRefusedError:
        return "the connection was refused (nothing listens there)"
    except TimeoutError:
        return f"no answer within {timeout_s:g} s"
    except OSError:
        return None
    return None


class _NoHandshake(TimeoutError):
    """The port took the connection and sent no Dask handshake in time."""


def _client(address: str, timeout_s: float, handshake_timeout_s: float) -> Any:
    """``distributed.Client(address)``, given up ``timeout_s + handshake_timeout_s`` on (s):
    Dask's own ``timeout`` bounds the connection attempts, not the handshake after them
    (``comm.core.connect`` reads the peer's handshake with no timeout, by design since
    dask/distributed#7698: a slow handshake is a loaded scheduler, not a dead one), so a port
    that accepts and never answers (a hung scheduler, another service) would hang the command
    for ever.  The client is made on a daemon thread, left behind when it does not return."""
    from distributed import Client

    box: dict[str, Any] = {}

    def make() -> None:
        try:
            box["client"] = Client(address, timeout=f"{timeout_s}s", set_as_default=False)
        except Exception as exc:  # noqa: BLE001 (raised again by the caller)
            box["error"] = exc

    t = threading.Thread(target=make, name="dask-connect", daemon=True)
    t.start()
    t.join(timeout_s + handshake_timeout_s)
    if t.is_alive():
        raise _NoHandshake(f"the port accepted the connection but sent no Dask handshake in "
                           f"{timeout_s + handshake_timeout_s:g} s (a hung scheduler, or no Dask scheduler)")
    if "error" in box:
        raise box["error"]
    return box["client"]


class DaskCluster(Execution):
    """A Dask distributed cluster through :class:`distributed.Client`.  Raises
    :class:`ClusterError` at once when the connection is refused, within ``timeout_s`` (s)
    when no connection is made, ``handshake_timeout_s`` (s) later when the port accepts and
    sends no Dask handshake."""

    def __init__(self, address: str, *, timeout_s: float = CONNECT_TIMEOUT_S,
                 handshake_timeout_s: float = HANDSHAKE_TIMEOUT_S) -> None:
        self.address = address
        self.where = f"Dask cluster {address}"
        start = f"start it with `dask scheduler` and workers with `dask worker {address}`"
        why = _unreachable(address, timeout_s)
        if why is not None:
            raise ClusterError(f"cannot reach the Dask scheduler at {address}: {why}; {start}")
        try:
            self.client = _client(address, timeout_s, handshake_timeout_s)
        except _NoHandshake as exc:
            raise ClusterError(f"cannot reach the Dask scheduler at {address}: {exc}; {start}") from None
        except (OSError, TimeoutError, ValueError) as exc:
            raise ClusterError(f"cannot reach the Dask scheduler at {address} within {timeout_s:g} s "
                               f"({type(exc).__name__}: {exc}); {start}") from None
        self._executor = self.client.get_executor(pure=False)

    @property
    def slots(self) -> int:
        """The threads of the workers connected now (at least 1: tasks wait for a worker)."""
        try:
            return max(1, sum(self.client.nthreads().values()))
        except (OSError, TimeoutError):
            return 1

    def workers(self) -> int:
        return len(self.client.nthreads())

    def wait_for_workers(self, n: int, timeout_s: float = 30.0) -> None:
        try:
            self.client.wait_for_workers(n, timeout=timeout_s)
        except TimeoutError:
            raise ClusterError(f"{self.address}: fewer than {n} workers after {timeout_s:g} s") from None

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return self._executor.submit(fn, *args)

    def close(self) -> None:
        try:
            self._executor.shutdown(wait=False)
        finally:
            self.client.close()


def open_execution(cluster: str | None = None, jobs: int | None = None) -> Execution:
    """A :class:`DaskCluster` on ``cluster`` if given, else a :class:`LocalPool`."""
    if cluster:
        if not cluster.startswith(("tcp://", "tls://", "ws://", "wss://", "inproc://", "ucx://")):
            raise ClusterError(f"--cluster expects a scheduler address such as tcp://HOST:8786, got {cluster!r}")
        return DaskCluster(cluster)
    return LocalPool(jobs)
