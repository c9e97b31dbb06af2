"""Timing helpers for a Python real-time loop on Linux.

- :func:`configure_realtime` asks for SCHED_FIFO, a CPU, locked memory, a 1 ns timer slack
  and a CPU wake-up latency limit (``/dev/cpu_dma_latency``, as cyclictest does), and returns
  what it could not get as warnings (it never raises for permissions).
- :class:`LoopGc` freezes and disables the garbage collector for the loop, with an explicit
  :meth:`LoopGc.collect` the loop calls in idle time.
- :class:`PeriodicWaiter` waits for the next deadline (sleep, then spin the last stretch)
  and reports the wake-up lateness.

``sealab bench waiter`` measures the waiter on this machine (``server/bench/waiter.py``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
import struct
import sys
import time
from typing import NamedTuple

__all__ = [
    "LoopGc",
    "PeriodicWaiter",
    "DEFAULT_SPIN_NS",
    "Tick",
    "configure_realtime",
    "default_loop_cpu",
    "keep_off_cpus",
    "limit_cpu_latency",
]

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
"""The PM QoS device: while a process holds it open with a value written, idle states with a
longer exit latency are not entered (the kernel drops the request when the fd closes)."""
_qos_fd: int | None = None
DEFAULT_SPIN_NS = 100_000
"""Busy-wait before each deadline, ns. With idle CPUs kept polling (:func:`limit_cpu_latency`)
the sleep wakes ≈20 µs late (p50), ≈50 µs at p99: 100 µs of spin hides that at ≈20 % CPU
at 2 kHz. Measured on this 2-vCPU VM (``sealab bench loop``): 100 µs gave lateness p99 3 µs,
p99.9 103 µs; 150 µs p99 22, p99.9 95; 0 µs p99 73, p99.9 195."""


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


def configure_realtime(
    priority: int | None = None,
    cpu: int | None = None,
    *,
    lock_memory: bool = True,
    timer_slack_ns: int | None = 1,
    cpu_latency_us: int | None = 0,
) -> list[str]:
    """Make the calling process as real-time as this machine permits.

    Args:
        priority: SCHED_FIFO priority (1..99), or None to keep the current policy.
        cpu: CPU index to pin the process to, or None to keep the current affinity.
        lock_memory: ``mlockall`` the process memory (current and, where the memlock limit is
            unlimited or we are root, future pages; otherwise current pages only).
        timer_slack_ns: timer slack for sleeps, ns (Linux default 50 µs), or None to keep it.
        cpu_latency_us: longest CPU wake-up (idle-exit) latency allowed while this process
            lives, µs, or None for no limit. 0 keeps idle CPUs polling instead of halting:
            on a virtual machine a halted vCPU goes back to the hypervisor and wakes tens of
            µs later (measured here: Python wake-up p50 39 → 20 µs, missed deadlines ÷3).
            cyclictest sets the same limit by default, so the comparison stays fair.

    Returns:
        Human-readable warnings, one per request that was refused or is unavailable; an
        empty list means everything was applied.

    Raises:
        ValueError: ``priority`` outside the SCHED_FIFO range or ``cpu`` not a CPU of this
            machine (argument errors, not permission errors).
    """
    global _affinity_before
    warnings: list[str] = []
    fifo = priority is not None and hasattr(os, "sched_setscheduler")
    if fifo:  # the arguments are checked before anything is applied
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        if not lo <= priority <= hi:
            raise ValueError(f"SCHED_FIFO priority must be in [{lo}, {hi}], got {priority}")
    pin = cpu is not None and hasattr(os, "sched_setaffinity")
    if pin:
        n = os.cpu_count() or 1
        if not 0 <= cpu < n:
            raise ValueError(f"cpu {cpu} does not exist (CPUs 0..{n - 1})")
    libc = _libc()
    if lock_memory:
        # before the priority and the CPU: locking faults in every page of the process (~80 ms
        # for this one), which at SCHED_FIFO on the loop CPU would hold back every other
        # real-time task there as long (another actuator's loop, the CAN interrupt threads)
        warnings.extend(_lock_memory(libc))
    if priority is not None and not fifo:
        warnings.append("SCHED_FIFO unavailable on this platform")
    elif fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError:
            soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
            warnings.append(
                f"SCHED_FIFO priority {priority} not permitted (RLIMIT_RTPRIO={soft}); "
                "running SCHED_OTHER: grant CAP_SYS_NICE or an rtprio limit"
            )
        except OSError as exc:
            warnings.append(f"SCHED_FIFO priority {priority} failed: {exc}")
    if cpu is not None and not pin:
        warnings.append("CPU affinity unavailable on this platform")
    elif pin:
        try:  # the mask may be wider than the one inherited from the parent
            _affinity_before = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
        except OSError as exc:
            warnings.append(f"pinning to CPU {cpu} failed (outside this process's cpuset?): {exc}")
    if timer_slack_ns is not None and sys.platform.startswith("linux"):
        if libc is None or libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0):
            warnings.append(f"setting timer slack to {timer_slack_ns} ns failed")
    if cpu_latency_us is not None:
        w = limit_cpu_latency(cpu_latency_us)
        if w:
            warnings.append(w)
    return warnings


_affinity_before: set[int] | None = None
"""The CPUs this process ran on before :func:`configure_realtime` pinned it (None: not pinned)."""


def leave_realtime() -> None:
    """Back to SCHED_OTHER on the CPUs it had before :func:`configure_realtime`, once its loop
    has ended: the exit that follows (the interpreter's teardown, unmapping the locked
    memory) takes ~100 ms, which at SCHED_FIFO on the loop CPU would hold back the other
    real-time tasks there as long.  Best effort: nothing to undo is not an error."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if _affinity_before:
            os.sched_setaffinity(0, _affinity_before)
    except (AttributeError, OSError):  # no such calls here
        pass


def limit_cpu_latency(max_us: int = 0) -> str | None:
    """Hold a PM QoS request: no CPU idle state with an exit latency above ``max_us`` µs.

    The request lives as long as this process (the file stays open; the kernel drops it when
    the process exits, however it exits). Calling again replaces the value.

    Returns:
        None when the limit is in force, else a warning (no device, not permitted).

    Raises:
        ValueError: ``max_us`` negative.
    """
    global _qos_fd
    if max_us < 0:
        raise ValueError(f"max_us must be >= 0, got {max_us}")
    try:
        if _qos_fd is None:
            _qos_fd = os.open(CPU_LATENCY_DEVICE, os.O_WRONLY | os.O_CLOEXEC)
        os.write(_qos_fd, struct.pack("i", int(max_us)))
    except OSError as exc:
        return (f"CPU wake-up latency not limited ({CPU_LATENCY_DEVICE}: {exc.strerror}): "
                "idle CPUs may sleep deeply and wake late; run as root or grant write access")
    return None


def default_loop_cpu() -> int:
    """The CPU the control loop takes unless told otherwise: the last one."""
    return (os.cpu_count() or 1) - 1


def keep_off_cpus(cpus: set[int]) -> list[int] | None:
    """Move this process — every thread it has (Linux applies affinity per thread; library
    pools such as OpenBLAS's start at import) and the threads and processes it starts
    afterwards — off ``cpus`` (the control loop's), onto the other CPUs it may use.

    Returns the CPUs now used, or None when nothing changed (no other CPU is allowed, or
    affinity is unavailable).
    """
    if not hasattr(os, "sched_setaffinity"):
        return None
    others = os.sched_getaffinity(0) - set(cpus)
    if not others or not cpus:
        return None
    try:
        os.sched_setaffinity(0, others)
    except OSError:
        return None
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = []
    for tid in tids:
        try:
            os.sched_setaffinity(tid, others)
        except OSError:  # ended meanwhile
            pass
    return sorted(others)


def _lock_memory(libc: ctypes.CDLL | None) -> list[str]:
    if libc is None or not hasattr(libc, "mlockall"):
        return ["mlockall unavailable: memory not locked"]
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    # MCL_FUTURE under a finite limit makes later allocations fail with ENOMEM: avoid it.
    flags = _MCL_CURRENT
    if soft == resource.RLIM_INFINITY or os.geteuid() == 0:
        flags |= _MCL_FUTURE
    if libc.mlockall(flags) != 0:
        err = ctypes.get_errno()
        return [f"mlockall failed ({os.strerror(err)}, RLIMIT_MEMLOCK={soft}): memory not locked"]
    if not flags & _MCL_FUTURE:
        return [f"memory locked for current pages only (RLIMIT_MEMLOCK={soft} bytes)"]
    return []


def collect_and_freeze() -> None:
    """Full garbage collection, then ``gc.freeze()``: everything alive moves to the permanent
    generation, which later collections skip.  A process about to run real-time calls it
    before :func:`configure_realtime`: the full collection of the control process takes about
    30 ms here, which at SCHED_FIFO on the loop CPU would hold the other real-time tasks there
    back as long; :class:`LoopGc`'s own collection on entry is then short."""
    gc.collect()
    gc.freeze()


class LoopGc:
    """Keep the cyclic garbage collector out of the loop's ticks.

    On entry: full collection, ``gc.freeze()`` (moves everything alive to the permanent
    generation, so later collections skip it) and ``gc.disable()``. The loop calls
    :meth:`collect` when it has slack (e.g. right after a commit, when the next deadline is
    far enough away). On exit the previous GC state is restored::

        with LoopGc() as lgc:
            while running:
                ...
                if tick % 2000 == 0:
                    lgc.collect()
    """

    def __init__(self) -> None:
        self._was_enabled = gc.isenabled()
        self.collections = 0
        self.last_collect_ns = 0

    def __enter__(self) -> LoopGc:
        self._was_enabled = gc.isenabled()
        collect_and_freeze()
        gc.disable()
        return self

    def collect(self, generation: int = 0) -> int:
        """Run one collection of ``generation`` (0 is cheapest); return its duration, ns."""
        t0 = time.perf_counter_ns()
        gc.collect(generation)
        self.last_collect_ns = time.perf_counter_ns() - t0
        self.collections += 1
        return self.last_collect_ns

    def __exit__(self, *exc: object) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()


class Tick(NamedTuple):
    """Result of one :meth:`PeriodicWaiter.wait`."""

    deadline_ns: int  # the deadline waited for, CLOCK_MONOTONIC ns
    wake_ns: int  # when the wait returned, CLOCK_MONOTONIC ns
    lateness_ns: int  # wake_ns - deadline_ns, >= 0
    missed: bool  # lateness > period / 2
    skipped: int  # whole periods dropped to resynchronise after this wake-up


class PeriodicWaiter:
    """Wait for deadlines on a fixed grid of ``period_ns`` with sleep-then-spin.

    Each :meth:`wait` sleeps until ``spin_ns`` before the deadline, then spins on
    ``time.monotonic_ns`` until the deadline. A wake-up more than half a period late is
    *missed*; if it is a whole period or more late, the skipped deadlines are dropped (the
    grid is kept, the loop is not made to burst through the backlog).

    Args:
        period_ns: tick period, ns (500_000 for 2 kHz).
        spin_ns: final stretch spent spinning instead of sleeping, ns.

    Raises:
        ValueError: ``period_ns`` not positive or ``spin_ns`` negative.
    """

    def __init__(self, period_ns: int, *, spin_ns: int = DEFAULT_SPIN_NS) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be positive, got {period_ns}")
        if spin_ns < 0:
            raise ValueError(f"spin_ns must be >= 0, got {spin_ns}")
        self.period_ns = int(period_ns)
        self.spin_ns = int(min(spin_ns, period_ns))
        self.deadline_ns = 0
        self.missed_count = 0
        self.skipped_count = 0
        self.ticks = 0

    def start(self, t0_ns: int | None = None) -> int:
        """Set the grid: the first deadline is ``t0_ns + period`` (default: now); return it."""
        if t0_ns is None:
            t0_ns = time.monotonic_ns()
        self.deadline_ns = t0_ns + self.period_ns
        return self.deadline_ns

    def wait(self) -> Tick:
        """Wait for the next deadline and advance the grid; return the wake-up timing."""
        if self.deadline_ns == 0:
            self.start()
        deadline = self.deadline_ns
        now = time.monotonic_ns()
        sleep_ns = deadline - self.spin_ns - now
        if sleep_ns > 0:
            time.sleep(sleep_ns / 1e9)
        while (now := time.monotonic_ns()) < deadline:
            pass
        lateness = now - deadline
        period = self.period_ns
        missed = lateness > period // 2
        skipped = lateness // period
        self.deadline_ns = deadline + (skipped + 1) * period
        self.ticks += 1
        if missed:
            self.missed_count += 1
        self.skipped_count += skipped
        return Tick(deadline, now, lateness, missed, skipped)
