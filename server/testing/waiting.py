"""Waiting for a condition, never for a fixed time.

    wait_until(lambda: client.get("/api/status").json()["mode"] == "idle",
               timeout_s=5, describe=lambda: client.get("/api/status").json())

On timeout the error carries ``describe()`` (the state that did not match), so a failure
says what was seen instead of only that something took too long.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


class WaitTimeout(AssertionError):
    """A condition did not hold within its timeout; the message holds the state seen."""


def wait_until(cond: Callable[[], T], *, timeout_s: float, describe: Callable[[], Any] | None = None,
               what: str = "condition", interval_s: float = 0.01) -> T:
    """Call ``cond`` until it returns something truthy, and return that; raise
    :class:`WaitTimeout` after ``timeout_s`` seconds with ``describe()`` in the message.
    An exception from ``cond`` counts as "not yet" and is shown if the wait times out."""
    deadline = time.monotonic() + timeout_s
    last_exc: BaseException | None = None
    while True:
        try:
            value = cond()
            if value:
                return value
            last_exc = None
        except Exception as exc:  # noqa: BLE001 - the condition may be evaluated before the thing exists
            last_exc = exc
        if time.monotonic() >= deadline:
            break
        time.sleep(interval_s)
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
