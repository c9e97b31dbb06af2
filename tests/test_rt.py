"""Tests of the real-time helpers (server.rt) and the cyclictest wrapper (server.cyclictest)."""

from __future__ import annotations

import gc
import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from server.cyclictest import APT_PACKAGE, combine, parse_histogram, run_cyclictest
from server.rt import CPU_LATENCY_DEVICE, LoopGc, PeriodicWaiter, configure_realtime, limit_cpu_latency

REPO = Path(__file__).resolve().parents[1]

# Real `cyclictest -q -h 30 -t 2` output, shortened: bins 0..29 for two threads.
CYCLICTEST_OUTPUT = "# /dev/cpu_dma_latency set to 0us\n# Histogram\n" + "".join(
    f"{b:06d} {c0:06d}\t{c1:06d}\n"
    for b, c0, c1 in [(b, 0, 0) for b in range(17)]
    + [(17, 2, 1), (18, 10, 12), (19, 29, 30), (20, 32, 30), (21, 49, 50), (22, 58, 57),
       (23, 55, 55), (24, 52, 50), (25, 42, 40), (26, 27, 25), (27, 13, 12), (28, 6, 5),
       (29, 9, 7)]
) + textwrap.dedent(
    """\
    # Total: 000000384 000000374
    # Min Latencies: 00017 00017
    # Avg Latencies: 00023 00024
    # Max Latencies: 00089 00429
    # Histogram Overflows: 00016 00026
    # Histogram Overflow at cycle number:
    # Thread 0: 00000 00019 00037
    # Thread 1: 00050 00096 00110
    """
)


def _run_in_child(code: str) -> dict:
    """Run ``code`` (which prints one JSON line) in a fresh interpreter, return the JSON."""
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------- configure_realtime


def test_configure_realtime_applies_or_warns() -> None:
    """test that configure_realtime either gets SCHED_FIFO and the CPU or says why not, without raising."""
    got = _run_in_child(
        """
        import json, os
        from server.rt import configure_realtime
        cpu = min(os.sched_getaffinity(0))
        warnings = configure_realtime(priority=10, cpu=cpu)
        print(json.dumps({
            "warnings": warnings,
            "policy": os.sched_getscheduler(0),
            "fifo": os.SCHED_FIFO,
            "affinity": sorted(os.sched_getaffinity(0)),
            "cpu": cpu,
        }))
        """
    )
    assert all(isinstance(w, str) and w for w in got["warnings"])
    fifo_refused = any("SCHED_FIFO" in w for w in got["warnings"])
    assert fifo_refused or got["policy"] == got["fifo"]
    assert got["affinity"] == [got["cpu"]] or any("CPU" in w for w in got["warnings"])


def test_configure_realtime_without_permission_only_warns() -> None:
    """test that an unprivileged process gets warnings, not exceptions, for SCHED_FIFO and mlockall."""
    if os.geteuid() != 0:
        pytest.skip("needs root to drop to an unprivileged user")
    got = _run_in_child(
        """
        import json, os, resource
        from server.rt import configure_realtime  # import while the files are still readable
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
        os.setgid(65534)
        os.setuid(65534)
        print(json.dumps(configure_realtime(priority=50)))
        """
    )
    assert any("SCHED_FIFO" in w for w in got)
    assert any("mlockall" in w or "memory" in w for w in got)
    assert any(CPU_LATENCY_DEVICE in w for w in got)  # the idle-state limit is refused, said


def _cpu_latency_now() -> int:
    """The kernel's current CPU latency limit, µs (reading the device gives the aggregate)."""
    with open(CPU_LATENCY_DEVICE, "rb") as f:
        return struct.unpack("i", f.read(4))[0]


def test_cpu_latency_limit_lives_as_long_as_the_process() -> None:
    """test that limit_cpu_latency(0) keeps the limit at 0 while its process lives, and that the
    kernel drops it when the process ends (even killed: nothing to restore by hand)."""
    if not os.access(CPU_LATENCY_DEVICE, os.R_OK | os.W_OK):
        pytest.skip(f"{CPU_LATENCY_DEVICE} not accessible here")
    before = _cpu_latency_now()
    child = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from server.rt import limit_cpu_latency; "
         "print(limit_cpu_latency(0), flush=True); time.sleep(60)"],
        env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "None"  # no warning: in force
        assert _cpu_latency_now() == 0
    finally:
        child.kill()
        child.wait(timeout=10)
    deadline = time.monotonic() + 5
    while _cpu_latency_now() != before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert _cpu_latency_now() == before
    with pytest.raises(ValueError):
        limit_cpu_latency(-1)


def test_configure_realtime_rejects_bad_arguments() -> None:
    """test that an impossible priority or CPU number raises ValueError."""
    with pytest.raises(ValueError):
        configure_realtime(priority=1000, lock_memory=False, timer_slack_ns=None)
    with pytest.raises(ValueError):
        configure_realtime(cpu=10_000, lock_memory=False, timer_slack_ns=None)


# ---------------------------------------------------------------------- GC control


def test_loop_gc_freezes_disables_and_restores() -> None:
    """test that LoopGc disables and freezes the GC inside the block, collects on request and restores it after."""
    assert gc.isenabled()
    with LoopGc() as lgc:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        assert lgc.collect() >= 0 and lgc.collections == 1
        assert not gc.isenabled()
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


# ---------------------------------------------------------------------- PeriodicWaiter


def test_waiter_never_wakes_early_and_keeps_the_grid() -> None:
    """test that wait() never returns before its deadline and deadlines advance by one period."""
    period = 1_000_000
    w = PeriodicWaiter(period, spin_ns=200_000)
    t0 = w.start()
    for i in range(50):
        tick = w.wait()
        assert tick.wake_ns >= tick.deadline_ns
        assert tick.lateness_ns == tick.wake_ns - tick.deadline_ns
        assert (tick.deadline_ns - t0) % period == 0
    assert w.ticks == 50


def test_waiter_resynchronises_after_a_big_miss() -> None:
    """test that a stall of several periods counts one miss and skips the lost deadlines instead of bursting."""
    period = 2_000_000
    w = PeriodicWaiter(period, spin_ns=100_000)
    t0 = w.start()
    w.wait()
    time.sleep(5.5 * period / 1e9)  # the loop stalls for 5.5 periods
    tick = w.wait()
    assert tick.missed and tick.skipped >= 4
    assert w.missed_count >= 1
    assert w.deadline_ns > tick.wake_ns  # next deadline is in the future: no burst
    assert (w.deadline_ns - t0) % period == 0  # still on the original grid
    nxt = w.wait()
    assert nxt.deadline_ns == w.deadline_ns - period


def test_waiter_rejects_bad_periods() -> None:
    """test that a non-positive period or negative spin raises ValueError."""
    with pytest.raises(ValueError):
        PeriodicWaiter(0)
    with pytest.raises(ValueError):
        PeriodicWaiter(500_000, spin_ns=-1)


# ---------------------------------------------------------------------- cyclictest


def test_parse_histogram_percentiles() -> None:
    """test that the two-thread histogram parses into summed percentiles, overflows and threshold counts."""
    s = parse_histogram(CYCLICTEST_OUTPUT, threshold_us=25)
    assert s["threads"] == 2
    assert s["overflows"] == 42
    assert s["samples"] == 384 + 374 + 42
    assert s["min_us"] == 17 and s["max_us"] == 429
    assert s["p50_us"] == 23.0
    # p99 rank 792 of 800 falls among the 42 overflows: reported as the max
    assert s["p99_us"] == 429 and s["percentile_in_overflow"]
    above = (27 + 25) + (13 + 12) + (6 + 5) + (9 + 7)
    assert s["above_threshold"] == above + 42
    assert s["histogram_us"] == 30


def test_combine_sums_runs_and_recomputes_percentiles() -> None:
    """test that combining runs (cyclictest before and after a measurement) sums the samples
    and recomputes percentiles over all of them."""
    a = parse_histogram(CYCLICTEST_OUTPUT, threshold_us=25)
    low = parse_histogram("# Histogram\n000010 000900\n# Total: 000000900\n# Min Latencies: 00010\n"
                          "# Avg Latencies: 00010\n# Max Latencies: 00010\n# Histogram Overflows: 00000\n",
                          threshold_us=25)
    both = combine([a, low])
    assert both["samples"] == a["samples"] + 900
    assert both["above_threshold"] == a["above_threshold"]
    assert both["min_us"] == 10 and both["max_us"] == 429
    assert both["p50_us"] == 10.0  # 900 of 1700 samples sit at 10 µs
    assert combine([a, a])["p50_us"] == a["p50_us"]
    with pytest.raises(ValueError):
        combine([a, parse_histogram(CYCLICTEST_OUTPUT, threshold_us=100)])
    with pytest.raises(ValueError):
        combine([])


def test_parse_histogram_rejects_other_text() -> None:
    """test that text without a histogram raises ValueError."""
    with pytest.raises(ValueError):
        parse_histogram("T: 0 ( 1234) P:80 I:500 C: 100 Min: 5 Act: 6 Avg: 7 Max: 20\n")


def test_run_cyclictest_missing_binary_gives_reason() -> None:
    """test that a missing cyclictest returns None with a reason naming the package."""
    result, reason = run_cyclictest(0.01, executable="cyclictest-does-not-exist")
    assert result is None and APT_PACKAGE in reason


def test_run_cyclictest_failure_gives_reason() -> None:
    """test that a failing cyclictest returns None with a reason."""
    result, reason = run_cyclictest(0.01, executable="false")
    assert result is None and "failed" in reason


@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="rt-tests not installed")
def test_run_cyclictest_real() -> None:
    """test that a short real cyclictest run yields ordered percentiles, or a reason when not permitted."""
    result, reason = run_cyclictest(0.5, interval_us=500)
    if result is None:
        assert reason
        return
    assert result["samples"] == 1000
    assert result["min_us"] <= result["p50_us"] <= result["p99_us"] <= result["max_us"]
    assert result["interval_us"] == 500


def test_control_process_cpu_latency_option() -> None:
    """test that --cpu-latency-us takes an integer or 'off' and refuses anything else."""
    from server.control_process import _cpu_latency

    assert _cpu_latency("0") == 0 and _cpu_latency("50") == 50
    assert _cpu_latency("off") is None and _cpu_latency(" OFF ") is None
    for bad in ("-1", "fast", "1.5"):
        with pytest.raises(SystemExit):
            _cpu_latency(bad)
