"""Waiting for a condition, never for a fixed time.

    wait_until(lambda: client.get("/api/status").json()["mode"] == "idle",
               timeout_s=5, describe=lambda: client.get("/api/status").json())

On timeout the error carries ``describe()`` (the state that did not match), so a failure
says what was seen instead of only that something took too long.

The condition is tried again after ``interval_s``, then a quarter longer each time up to
:data:`MAX_INTERVAL_S` (or ``interval_s`` if that is longer): a condition that holds soon is
seen within 10 ms, and a long wait (a 60 s recording) does not ask an API a hundred times a
second, taking the CPU from the loop it waits for.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")

MAX_INTERVAL_S = 0.1
"""The longest pause between two tries of a condition (unless ``interval_s`` is longer), s."""

BACKOFF = 1.25
"""Each pause is this much longer than the one before, up to the longest."""


class WaitTimeout(AssertionError):
    """A condition did not hold within its timeout; the message holds the state seen."""


def wait_until(cond: Callable[[], T], *, timeout_s: float, describe: Callable[[], Any] | None = None,
               what: str = "condition", interval_s: float = 0.01) -> T:
    """Call ``cond`` until it returns something truthy, and return that; raise
    :class:`WaitTimeout` after ``timeout_s`` seconds with ``describe()`` in the message.
    An exception from ``cond`` counts as "not yet" and is shown if the wait times out.
    ``interval_s``: the first pause between tries, s (the pauses then grow to
    :data:`MAX_INTERVAL_S`)."""
    deadline = time.monotonic() + timeout_s
    pause_s, longest_s = interval_s, max(interval_s, MAX_INTERVAL_S)
    last_exc: BaseException | None = None
    while True:
        try:
            value = cond()
            if value:
                return value
            last_exc = None
        except Exception as exc:  # noqa: BLE001 - the condition may be evaluated before the thing exists
            last_exc = exc
        now = time.monotonic()
        if now >= deadline:
            break
        time.sleep(min(pause_s, max(deadline - now, 0.0)))
        pause_s = min(pause_s * BACKOFF, longest_s)
    seen: Any = None
    if describe is not None:
        try:
            seen = describe()
        except Exception as exc:  # noqa: BLE001 - a failing describe() must not hide the timeout
            seen = f"(describe() failed: {exc!r})"
    msg = f"{what} not met within {timeout_s} s"
    if last_exc is not None:
        msg += f"; last error: {last_exc!r}"
    if seen is not None:
        msg += f"; state: {seen}"
    raise WaitTimeout(msg)


def stop_process(proc: Any, timeout_s: float = 10.0) -> int:
    """SIGTERM the ``subprocess.Popen`` ``proc`` and wait up to ``timeout_s`` s for it to exit,
    then SIGKILL it; return its exit status (negative: the signal that ended it)."""
    import subprocess

    proc.terminate()
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
