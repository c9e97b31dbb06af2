"""Every record a control loop commits over a stretch longer than its ring, for checks that
compare a long recording or stream with the shared-memory records it came from.

    with RingCollector(seg_name) as ring:     # from the next record the loop commits
        ...                                   # 60 s of recording
    ring.records                              # every record since, in seq order; ring.lost == 0

The ring holds 32.8 s at 2 kHz; the collector is one more reader of the segment (a thread
that reads what was added every 20 ms), so nothing it returns was overwritten.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from server.ipc.shm import StateSegment
from server.protocol.layout import RECORD_DTYPE


class RingCollector:
    """Collect every record committed to segment ``name`` while the context is open, and the
    ``history`` records committed just before (for a reader started at the same moment, whose
    first records may be a little older: a stream sends from where its own reader was)."""

    def __init__(self, name: str, poll_s: float = 0.02, history: int = 0) -> None:
        self.name = name
        self.poll_s = poll_s
        self.history = history
        self.lost = 0  #: records overwritten before they were read (a reader far too slow)
        self._parts: list[np.ndarray] = []
        self._stop = threading.Event()
        self._seg: StateSegment | None = None
        self._last = -1
        self._thread = threading.Thread(target=self._run, name="ring-collector", daemon=True)

    def __enter__(self) -> RingCollector:
        self._seg = StateSegment.attach(self.name)
        self._last = max(self._seg.write_count - 1 - self.history, -1)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        if self._seg is not None:
            self._seg.close()

    def _read(self) -> None:
        assert self._seg is not None
        got = self._seg.since(self._last)
        if len(got.records):
            self._parts.append(got.records)
        self.lost += got.lost
        self._last = got.last_seq

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            self._read()
        self._read()

    @property
    def records(self) -> np.ndarray:
        """The records collected so far, oldest first (RECORD_DTYPE)."""
        return np.concatenate(self._parts) if self._parts else np.empty(0, RECORD_DTYPE)

    def by_seq(self, seqs: np.ndarray) -> np.ndarray:
        """The collected records of ``seqs`` (each must have been collected)."""
        return records_by_seq(self.records, seqs, self.lost)


def records_by_seq(records: np.ndarray, seqs: np.ndarray, lost: int = 0) -> np.ndarray:
    """The records (in seq order) of ``seqs``; asserts each is there (``lost``: how many the
    collector missed, for the message)."""
    idx = np.searchsorted(records["seq"], seqs)
    assert np.all(idx < len(records)) and np.array_equal(records["seq"][idx], seqs), \
        f"records not collected (collected seq {records['seq'][:1]}…{records['seq'][-1:]}, lost {lost})"
    return records[idx]
