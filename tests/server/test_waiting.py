"""``wait_until``: the value returned, the state and last error in a timeout, and pauses that
grow so that a long wait does not poll a hundred times a second."""

from __future__ import annotations

import time

import pytest

from server.testing.waiting import MAX_INTERVAL_S, WaitTimeout, wait_until


def test_returns_the_first_truthy_value_and_errors_count_as_not_yet():
    """test that the condition's first truthy value is returned, an exception meanwhile being
    only "not yet" """
    calls = []

    def cond():
        calls.append(1)
        if len(calls) < 3:
            raise KeyError("not there yet")
        return {"mode": "idle"} if len(calls) >= 4 else None

    assert wait_until(cond, timeout_s=5) == {"mode": "idle"} and len(calls) == 4


def test_a_timeout_names_what_and_shows_the_state_and_the_last_error():
    """test that a timeout raises WaitTimeout (an AssertionError) with what was waited for, the
    last error and describe()'s state, and that a failing describe() does not hide it"""
    def boom():
        raise ValueError("no segment")

    with pytest.raises(WaitTimeout) as e:
        wait_until(boom, timeout_s=0.05, what="a segment", describe=lambda: {"seen": 3})
    assert isinstance(e.value, AssertionError)
    assert "a segment not met within 0.05 s" in str(e.value) and "ValueError('no segment')" in str(e.value)
    assert "state: {'seen': 3}" in str(e.value)
    with pytest.raises(WaitTimeout, match=r"describe\(\) failed"):
        wait_until(lambda: False, timeout_s=0.02, describe=lambda: 1 / 0)


def test_pauses_grow_to_the_longest_and_a_longer_interval_is_kept():
    """test that a condition that never holds is tried about a dozen times in a second (the
    pauses grow from 10 ms to MAX_INTERVAL_S), not a hundred; that an interval longer than
    MAX_INTERVAL_S is kept; and that the last pause ends at the deadline, not after it"""
    tries: list[float] = []

    def never() -> bool:
        tries.append(time.monotonic())
        return False

    t0 = time.monotonic()
    with pytest.raises(WaitTimeout):
        wait_until(never, timeout_s=1.0)
    assert 5 <= len(tries) <= 25, len(tries)
    gaps = [b - a for a, b in zip(tries, tries[1:])]
    assert gaps[-2] >= MAX_INTERVAL_S * 0.9 and gaps[0] < MAX_INTERVAL_S / 2, gaps
    assert time.monotonic() - t0 < 1.0 + MAX_INTERVAL_S, "slept past the deadline"
    tries.clear()
    with pytest.raises(WaitTimeout):
        wait_until(never, timeout_s=0.9, interval_s=0.4)
    assert 4 <= len(tries) <= 5 and min(b - a for a, b in zip(tries[:2], tries[1:3])) >= 0.38, tries
