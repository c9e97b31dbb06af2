"""``sealab bench waiter``: the wake-up lateness of :class:`server.rt.PeriodicWaiter` alone
(sleep, then spin) on this machine, without a loop body."""

from __future__ import annotations

import sys

import numpy as np

from server.rt import DEFAULT_SPIN_NS, LoopGc, PeriodicWaiter, configure_realtime

__all__ = ["bench_waiter", "measure_waiter"]


def measure_waiter(
    duration_s: float = 10.0,
    period_ns: int = 500_000,
    *,
    spin_ns: int = DEFAULT_SPIN_NS,
    priority: int | None = None,
    cpu: int | None = None,
) -> dict[str, float]:
    """Run a :class:`PeriodicWaiter` for ``duration_s`` s and return its lateness statistics.

    Returns a dict with ``p50_us``, ``p99_us``, ``p999_us``, ``max_us`` (wake-up lateness,
    µs), ``ticks``, ``missed``, ``skipped`` and ``warnings`` (count from
    :func:`configure_realtime`, only called when ``priority`` or ``cpu`` is given; each one
    printed on stderr).
    """
    warnings: list[str] = []
    if priority is not None or cpu is not None:
        warnings = configure_realtime(priority, cpu)
        for w in warnings:
            print("warning:", w, file=sys.stderr)
    n = int(duration_s * 1e9 / period_ns)
    late = np.empty(n, dtype=np.int64)
    waiter = PeriodicWaiter(period_ns, spin_ns=spin_ns)
    with LoopGc():
        waiter.start()
        for i in range(n):
            late[i] = waiter.wait().lateness_ns
    us = late / 1e3
    return {
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "p999_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
        "ticks": float(n),
        "missed": float(waiter.missed_count),
        "skipped": float(waiter.skipped_count),
        "warnings": float(len(warnings)),
    }


def bench_waiter(*, seconds: float = 10.0, period_us: float = 500.0, spin_us: float = DEFAULT_SPIN_NS / 1000,
                 priority: int | None = None, cpu: int | None = None) -> dict[str, float]:
    """:func:`measure_waiter` for ``seconds`` s at a ``period_us`` (µs) period with
    ``spin_us`` (µs) of spin; SCHED_FIFO ``priority`` and pinning to ``cpu`` when given."""
    if not (seconds > 0 and period_us > 0 and spin_us >= 0):
        raise ValueError(f"need seconds > 0, period_us > 0, spin_us >= 0; got {seconds}, {period_us}, {spin_us}")
    figures = {"seconds": float(seconds), "period_us": float(period_us), "spin_us": float(spin_us)}
    figures.update(measure_waiter(seconds, int(period_us * 1000), spin_ns=int(spin_us * 1000), priority=priority,
                                  cpu=cpu))
    return figures
