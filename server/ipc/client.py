"""Client side of the control process, used by the server and by tests and scripts.

    with LoopClient.attach("sealab") as c:
        c.command({"op": "preset", "name": "fig4b"})     # returns once applied
        rec = c.latest()                                 # newest record (numpy void)
        win = c.window(1000)                             # last 1000 records
        c.alive()                                        # heartbeat within 100 ms?

:meth:`LoopClient.command` raises :class:`CommandRejected` with the loop's message when the
loop refuses a command (nothing of it was applied) and ``TimeoutError`` when the loop does not
answer.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from server.ipc.shm import StateSegment
from server.protocol.layout import ACK_OK, ACK_SUPERSEDED

__all__ = ["LoopClient", "CommandRejected", "wait_for_segment"]

LAPPED_COPY_RETRIES = 5
"""How many more copies :meth:`LoopClient.records_since_version` makes of a ring the loop lapped
whole while it was copied."""


class CommandRejected(ValueError):
    """The control loop refused a command; ``status`` is its ack code, ``args[0]`` its message."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def wait_for_segment(name: str, timeout_s: float = 10.0) -> StateSegment:
    """Attach to segment ``name`` once it exists and its writer runs; raises TimeoutError."""
    deadline = time.monotonic() + timeout_s
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            seg = StateSegment.attach(name)
            if seg.write_count > 0 and seg.is_alive(0.5):
                return seg
            seg.close()
        except Exception as exc:  # noqa: BLE001 - not there yet
            last = exc
        time.sleep(0.02)
    raise TimeoutError(f"control process segment {name!r} not running after {timeout_s} s ({last})")


class LoopClient:
    """A reader of the state ring and a writer of commands."""

    def __init__(self, segment: StateSegment) -> None:
        self.seg = segment

    @classmethod
    def attach(cls, name: str, timeout_s: float = 10.0) -> LoopClient:
        return cls(wait_for_segment(name, timeout_s))

    def command(self, payload: dict[str, Any], timeout_s: float = 1.0) -> int:
        """Send ``payload`` and wait until the loop applied it; return its version.

        Raises :class:`CommandRejected` (refused, nothing applied), ``TimeoutError``."""
        version = self.seg.send_command(payload)
        status, message = self.seg.wait_applied(version, timeout_s)
        if status == ACK_SUPERSEDED:
            raise CommandRejected("another client's command replaced this one before the loop read it; retry",
                                  status)
        if status != ACK_OK:
            raise CommandRejected(message, status)
        return version

    def latest(self) -> np.void | None:
        """The newest state record (None before the first)."""
        return self.seg.latest()

    def window(self, n: int) -> np.ndarray:
        """The newest ``n`` records (fewer if not written yet), oldest first."""
        return self.seg.window(n)

    def records_since_version(self, version: int, n_max: int | None = None) -> np.ndarray:
        """Records from the first one that carries command ``version`` (or later) on, of those
        the ring still holds.  (Read with :meth:`~server.ipc.shm.StateSegment.since`, which
        leaves out what the loop overwrites during the copy: a copy of the whole ring is
        always lapped by a running loop.)  A copy the loop lapped whole, which takes a reader
        held off the CPU for as long as the loop needs to write the ring round, is made again,
        up to :data:`LAPPED_COPY_RETRIES` times."""
        win = self.seg.since(-1).records
        for _ in range(LAPPED_COPY_RETRIES):
            if win.size or self.seg.write_count == 0:
                break
            win = self.seg.since(-1).records
        idx = np.nonzero(win["cmd_version"] >= version)[0]
        if idx.size == 0:
            return win[:0]
        out = win[idx[0]:]
        return out if n_max is None else out[:n_max]

    def alive(self, timeout_s: float = 0.1) -> bool:
        """True while the control process's heartbeat is younger than ``timeout_s``."""
        return self.seg.is_alive(timeout_s)

    def close(self) -> None:
        self.seg.close()

    def __enter__(self) -> LoopClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
