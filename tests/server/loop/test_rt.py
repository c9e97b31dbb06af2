"""Tests of the real-time helpers (server.rt) and the cyclictest wrapper (server.bench.cyclictest)."""

from __future__ import annotations

import gc
import json
import os
import resource
import shutil
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from server.bench.cyclictest import APT_PACKAGE, combine, parse_histogram, run_cyclictest
from server.rt import (
    CPU_LATENCY_DEVICE,
    LoopGc,
    PeriodicWaiter,
    configure_realtime,
    limit_cpu_latency,
)
from server.testing.waiting import wait_until

REPO = Path(__file__).resolve().parents[3]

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


def _run_in_child(code: str) -> Any:
    """Run ``code`` (which prints one JSON line) in a fresh interpreter, return the JSON; a
    failure shows the child's output."""
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert out.returncode == 0, f"child exited {out.returncode}\nstdout:\n{out.stdout}\nstderr:\n{out.stderr}"
    return json.loads(out.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------- configure_realtime


CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23


def _cap_effective(bit: int) -> bool:
    """True when this process holds capability ``bit`` (``CapEff`` in /proc/self/status)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> bit & 1)
    return False


def _rt_runtime_us() -> int | None:
    """cgroup v1: ``cpu.rt_runtime_us`` of this process's cpu cgroup (0 refuses SCHED_FIFO even
    to root); None where there is no such file (cgroup v2, controller not mounted)."""
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        _, controllers, path = line.split(":", 2)
        if "cpu" in controllers.split(","):
            for mount in ("/sys/fs/cgroup/cpu", "/sys/fs/cgroup/cpu,cpuacct"):
                f = Path(mount + path.rstrip("/")) / "cpu.rt_runtime_us"
                if f.exists():
                    return int(f.read_text())
    return None


def fifo_permitted(priority: int) -> bool:
    """Whether this environment lets a child of this process take SCHED_FIFO ``priority``:
    CAP_SYS_NICE or an RLIMIT_RTPRIO that high, and (cgroup v1) a non-zero RT budget."""
    if _rt_runtime_us() == 0:
        return False
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return _cap_effective(CAP_SYS_NICE) or soft == resource.RLIM_INFINITY or soft >= priority


def expected_memory_lock(vm_size_kb: int) -> str:
    """What ``server.rt._lock_memory`` gets here for a process of ``vm_size_kb`` mapped:
    "full" (current and future pages, no warning), "current" (a warning) or "failed"."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    unlimited = soft == resource.RLIM_INFINITY
    future = unlimited or os.geteuid() == 0
    fits = unlimited or _cap_effective(CAP_IPC_LOCK) or vm_size_kb * 1024 <= soft
    if not fits:
        return "failed"
    return "full" if future else "current"


def test_configure_realtime_gets_what_the_environment_permits() -> None:
    """test that configure_realtime applies exactly what this environment's privileges allow
    (SCHED_FIFO, the CPU, locked memory, 1 ns timer slack, the CPU latency limit, read back
    from the kernel) and warns for exactly the rest."""
    got = _run_in_child(
        """
        import json, os, struct
        from server.rt import CPU_LATENCY_DEVICE, configure_realtime

        def status_kb(key):
            with open("/proc/self/status") as f:
                return next(int(ln.split()[1]) for ln in f if ln.startswith(key + ":"))

        cpu = min(os.sched_getaffinity(0))
        vm_kb = status_kb("VmSize")
        warnings = configure_realtime(priority=10, cpu=cpu)
        latency = None
        if os.access(CPU_LATENCY_DEVICE, os.R_OK):
            with open(CPU_LATENCY_DEVICE, "rb") as f:
                latency = struct.unpack("i", f.read(4))[0]
        print(json.dumps({
            "warnings": warnings,
            "policy": os.sched_getscheduler(0),
            "priority": os.sched_getparam(0).sched_priority,
            "affinity": sorted(os.sched_getaffinity(0)),
            "cpu": cpu,
            "vm_size_kb": vm_kb,
            "vm_locked_kb": status_kb("VmLck"),
            "timer_slack_ns": int(open("/proc/self/timerslack_ns").read()),
            "cpu_latency_us": latency,
        }))
        """
    )
    warnings = got["warnings"]
    fifo = fifo_permitted(10)
    lock = expected_memory_lock(got["vm_size_kb"])
    latency_ok = os.access(CPU_LATENCY_DEVICE, os.W_OK)
    expected = {"SCHED_FIFO": not fifo, "mlockall failed": lock == "failed",
                "current pages only": lock == "current", CPU_LATENCY_DEVICE: not latency_ok}
    for needle, present in expected.items():
        hits = [w for w in warnings if needle in w]
        assert len(hits) == int(present), (needle, present, warnings)
    assert len(warnings) == sum(expected.values()), warnings  # nothing else refused
    if fifo:
        assert (got["policy"], got["priority"]) == (os.SCHED_FIFO, 10)
    else:
        assert got["policy"] == os.SCHED_OTHER and "priority 10" in warnings[0]
    assert got["affinity"] == [got["cpu"]]  # a CPU of its own mask: always permitted
    # 1 ns as asked; a SCHED_FIFO task gets none at all (Linux ≥ 6.7 shows 0 for RT tasks)
    assert got["timer_slack_ns"] in ((0, 1) if fifo else (1,)), got
    if lock == "failed":
        assert got["vm_locked_kb"] == 0
    else:  # every page mapped at the call is locked
        assert got["vm_locked_kb"] >= 0.9 * got["vm_size_kb"], got
    if latency_ok and got["cpu_latency_us"] is not None:
        assert got["cpu_latency_us"] == 0  # in force while the child lives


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
    # exactly the three refusals, in order: nothing locked (mlockall of the mapped pages
    # exceeds a zero limit), no FIFO, no access to the PM QoS device; the timer slack is allowed
    assert len(got) == 3, got
    assert got[0].startswith("mlockall failed") and "RLIMIT_MEMLOCK=0" in got[0]
    assert "SCHED_FIFO priority 50 not permitted (RLIMIT_RTPRIO=0)" in got[1]
    assert CPU_LATENCY_DEVICE in got[2] and "Permission denied" in got[2]


def test_configure_realtime_locks_memory_before_it_takes_the_priority_and_the_cpu() -> None:
    """test that memory is locked while the process still runs SCHED_OTHER on its own CPUs
    (locking faults in every page, ~80 ms here: at SCHED_FIFO on the loop CPU it held back
    the other real-time loops there as long), and then the priority and the CPU are taken"""
    if not fifo_permitted(10):
        pytest.skip("SCHED_FIFO is not permitted here: there is no priority to take too early")
    got = _run_in_child(
        """
        import json, os
        import server.rt as rt

        seen = {}
        lock = rt._lock_memory

        def observed(libc):  # the real lock, with what the process is when it runs
            seen.update(policy=os.sched_getscheduler(0), affinity=sorted(os.sched_getaffinity(0)))
            return lock(libc)

        rt._lock_memory = observed
        before = sorted(os.sched_getaffinity(0))
        cpu = max(before)
        warnings = rt.configure_realtime(priority=10, cpu=cpu)
        print(json.dumps({"seen": seen, "before": before, "cpu": cpu, "warnings": warnings,
                          "policy": os.sched_getscheduler(0), "affinity": sorted(os.sched_getaffinity(0))}))
        """
    )
    assert got["seen"] == {"policy": os.SCHED_OTHER, "affinity": got["before"]}, got
    assert got["policy"] == os.SCHED_FIFO and got["affinity"] == [got["cpu"]], got


def test_configure_realtime_refuses_a_bad_cpu_or_priority_with_nothing_applied() -> None:
    """test that a CPU this machine lacks or a priority out of range raises ValueError before
    anything changed: no priority taken, no CPU pinned, no memory locked"""
    got = _run_in_child(
        """
        import json, os
        from server.rt import configure_realtime

        def state():
            with open("/proc/self/status") as f:
                locked = next(int(ln.split()[1]) for ln in f if ln.startswith("VmLck:"))
            return [os.sched_getscheduler(0), sorted(os.sched_getaffinity(0)), locked]

        out = {"before": state()}
        for name, kw in (("cpu", {"priority": 10, "cpu": (os.cpu_count() or 1) + 7}),
                         ("priority", {"priority": 1000, "cpu": 0})):
            try:
                configure_realtime(**kw)
                out[name] = "applied"
            except ValueError as exc:
                out[name] = str(exc)
            out[name + " after"] = state()
        print(json.dumps(out))
        """
    )
    assert "does not exist" in got["cpu"] and "priority must be in" in got["priority"], got
    assert got["before"][0] == os.SCHED_OTHER and got["before"][2] == 0, got
    assert got["cpu after"] == got["before"] and got["priority after"] == got["before"], got


def _cpu_latency_now() -> int:
    """The kernel's current CPU latency limit, µs (reading the device gives the aggregate)."""
    with open(CPU_LATENCY_DEVICE, "rb") as f:
        return struct.unpack("i", f.read(4))[0]


def test_cpu_latency_limit_lives_as_long_as_the_process() -> None:
    """test that limit_cpu_latency(0) keeps the limit at 0 while its process lives, and that the
    kernel drops it when the process ends (even killed: nothing to restore by hand)."""
    if not os.access(CPU_LATENCY_DEVICE, os.R_OK | os.W_OK):
        pytest.skip(f"{CPU_LATENCY_DEVICE} not accessible here")
    with pytest.raises(ValueError):
        limit_cpu_latency(-1)
    # the device reads the minimum of every process's request: a running control process
    # (another test's, or the user's) holds 0 too, and then the drop cannot be seen
    before = _cpu_latency_now()
    child = subprocess.Popen(
        [sys.executable, "-c", ("import sys, time; from server.rt import limit_cpu_latency; "
                                "print(limit_cpu_latency(0), flush=True); time.sleep(60)")],
        env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "None"  # no warning: in force
        assert _cpu_latency_now() == 0
    finally:
        child.kill()
        child.wait(timeout=10)
        child.stdout.close()
    if before == 0:
        pytest.skip("another process holds a 0 µs CPU latency request: the drop is not observable")
    wait_until(lambda: _cpu_latency_now() == before, timeout_s=5.0, what="the kernel drops the request",
               describe=lambda: {"before": before, "now": _cpu_latency_now()})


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
    for _ in range(50):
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
    due = w.deadline_ns
    nxt = w.wait()
    assert nxt.deadline_ns == due  # the next wait is for that deadline, not a lost one
    # (this wait may be late too on a busy machine: then it skips on the same grid)
    assert w.deadline_ns == due + (nxt.skipped + 1) * period
    assert nxt.skipped == nxt.lateness_ns // period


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


def cyclictest_permitted() -> bool:
    """cyclictest runs here: SCHED_FIFO 80 and mlockall of its few pages allowed."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    return fifo_permitted(80) and (_cap_effective(CAP_IPC_LOCK) or soft == resource.RLIM_INFINITY
                                   or soft >= 64 * 1024 * 1024)


@pytest.mark.rt
@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="rt-tests not installed")
def test_run_cyclictest_real() -> None:
    """test that a short real cyclictest run yields 1000 ordered samples where this environment
    permits SCHED_FIFO, and None with the "not permitted" reason where it does not."""
    result, reason = run_cyclictest(0.5, interval_us=500)
    if not cyclictest_permitted():
        assert result is None and "failed (not permitted" in reason, (result, reason)
        return
    assert result is not None and reason == "", reason
    assert result["samples"] == 1000 and result["threads"] == 1
    assert 0 <= result["min_us"] <= result["p50_us"] <= result["p99_us"] <= result["p999_us"] <= result["max_us"]
    assert result["max_us"] < 10_000 or result["overflows"] > 0  # past the histogram: an overflow
    assert result["interval_us"] == 500 and result["duration_s"] == 0.5
    assert sum(result["bins"].values()) + result["overflows"] == 1000


@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="rt-tests not installed")
def test_run_cyclictest_unprivileged_says_not_permitted() -> None:
    """test that cyclictest run by an unprivileged user returns None and the "not permitted" reason."""
    if os.geteuid() != 0:
        pytest.skip("needs root to drop to an unprivileged user")
    got = _run_in_child(
        """
        import json, os, resource
        from server.bench.cyclictest import run_cyclictest
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        os.setgid(65534)
        os.setuid(65534)
        print(json.dumps(run_cyclictest(0.05, interval_us=500)))
        """
    )
    result, reason = got
    assert result is None
    assert reason.startswith("cyclictest failed (not permitted without SCHED_FIFO rights?)"), reason


def test_control_process_cpu_latency_option(capsys: pytest.CaptureFixture[str]) -> None:
    """test that `sealab control --cpu-latency-us` takes an integer or 'off' and refuses
    anything else with a usage error naming the option"""
    from server.cli import build_parser

    parser = build_parser("control")
    for text, want in (("0", 0), ("50", 50), ("off", None), (" OFF ", None)):
        assert parser.parse_args(["control", "--cpu-latency-us", text]).cpu_latency_us == want, text
    for bad in ("-1", "fast", "1.5"):
        with pytest.raises(SystemExit) as exited:
            parser.parse_args(["control", "--cpu-latency-us", bad])
        assert exited.value.code == 2
        assert "argument --cpu-latency-us: must be an integer >= 0 or 'off'" in capsys.readouterr().err, bad


def test_the_control_process_collects_its_garbage_before_and_exits_after_real_time() -> None:
    """test that `sealab control`'s process does its costly full garbage collection before it
    takes SCHED_FIFO (at the real-time priority only the few objects made since are left
    to collect) and leaves SCHED_FIFO and its CPU once its loop ended (its exit took ~100 ms
    at SCHED_FIFO on the loop CPU: the other loops there waited as long)"""
    if not fifo_permitted(80):
        pytest.skip("SCHED_FIFO is not permitted here")
    from tests.leakcheck_plugin import test_segment_name

    got = _run_in_child(
        f"""
        import gc, json, os
        from server.loop.control import run_process

        full = []  # (policy, objects left to traverse, objects frozen) at each full collection
        collect = gc.collect

        def observed(*args, **kwargs):
            if (args[0] if args else kwargs.get("generation", 2)) == 2:
                full.append((os.sched_getscheduler(0), len(gc.get_objects()), gc.get_freeze_count()))
            return collect(*args, **kwargs)

        gc.collect = observed
        cpus = sorted(os.sched_getaffinity(0))
        rc = run_process(shm={test_segment_name("gc")!r}, duration_s=0.3)
        print(json.dumps({{"rc": rc, "full": full, "cpus": cpus, "policy_after": os.sched_getscheduler(0),
                          "cpus_after": sorted(os.sched_getaffinity(0))}}))
        """
    )
    assert got["rc"] == 0, got
    full = got["full"]
    assert full and full[0][0] == os.SCHED_OTHER, got  # the whole heap, before real time
    at_fifo = [f for f in full if f[0] == os.SCHED_FIFO]
    assert at_fifo, got  # the loop's own (LoopGc) ran real-time...
    assert all(left < 0.1 * frozen for _, left, frozen in at_fifo), got  # ...with little left to traverse
    assert got["policy_after"] == os.SCHED_OTHER and got["cpus_after"] == got["cpus"], got
