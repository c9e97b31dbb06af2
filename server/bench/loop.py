"""Benchmarks that print figures (``sealab bench WHAT``).  Performance targets are checked
here, not in timed unit tests.

``core``: one control tick (filters + observers + controller) median and p99 in µs, the
speed of a 20 s preset relative to real time, and the wall time of a 64-variant sweep.
``loop``: the control process's timing (see :func:`bench_loop`).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from typing import Any

__all__ = ["bench_core", "tick_timing"]


def tick_timing(preset: str = "fig4b", seconds: float = 5.0) -> dict[str, float]:
    """Time ``ControlStack.step`` alone (µs) while the closed loop runs ``seconds`` of ``preset``."""
    from control_core.controllers import ControlStack
    from control_core.plant import Plant
    from control_core.scenario import get_preset
    from control_core.sensors import quantize

    scn = get_preset(preset)
    cfg = scn.controller
    T = cfg.dt_s
    plant = Plant(scn.plant, T, scn.build_environment())
    stack = ControlStack(cfg)
    stack.set_reference(scn.build_reference(), kind=scn.mode, blend=False)
    stack.set_mode(scn.mode)
    dist = scn.build_disturbances()
    rq, rt = cfg.sensors.link_resolution_rad, cfg.sensors.motor_resolution_rad
    clock = time.perf_counter_ns
    n = int(seconds / T)
    samples = [0] * n
    for i in range(n):
        t = i * T
        q, th = quantize(plant.q, rq), quantize(plant.th, rt)
        t0 = clock()
        tau = stack.step(t, q, th)
        samples[i] = clock() - t0
        plant.step(tau, dist.torque_Nm(t))
    samples.sort()
    return {"median_us": samples[n // 2] / 1e3, "p99_us": samples[int(n * 0.99)] / 1e3}


def _sweep_64(preset: str = "fig4b") -> tuple[float, int]:
    from concurrent.futures import ProcessPoolExecutor

    from server.analysis.sweep import run_one as _sweep_one

    grid = [{"g_smc": g, "rho": r, "g_dob": d}
            for g in (150, 200, 250, 300) for r in (0.01, 0.02, 0.04, 0.08) for d in (300, 400, 500, 600)]
    jobs = os.cpu_count() or 1
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(_sweep_one, [(preset, c, None) for c in grid]))
    return time.monotonic() - t0, jobs


def bench_core(*, quick: bool = False) -> dict[str, Any]:
    """All figures of the control-core issue; ``quick``: without the 64-variant sweep."""
    from control_core.scenario import get_preset, simulate

    out: dict[str, Any] = {}
    for preset in ("fig4b", "fig5c", "fig6a"):
        tt = tick_timing(preset)
        out[f"tick_{preset}_median_us"] = tt["median_us"]
        out[f"tick_{preset}_p99_us"] = tt["p99_us"]
    walls = []
    for _ in range(3):
        t0 = time.monotonic()
        simulate(get_preset("fig4b"))
        walls.append(time.monotonic() - t0)
    out["preset_fig4b_20s_wall_s"] = statistics.median(walls)
    out["preset_speed_x_realtime"] = 20.0 / statistics.median(walls)
    if not quick:
        wall, jobs = _sweep_64()
        out["sweep_64_fig4b_wall_s"] = wall
        out["sweep_processes"] = jobs
    return out


# -- the control loop ---------------------------------------------------------------------

def _reader_process(name: str, stop_after_s: float, stop: Any = None, rate_hz: float = 100.0) -> None:
    """Another process reading the ring at ``rate_hz`` (the load of a streaming server), for
    ``stop_after_s`` at most, or until the event ``stop`` is set."""
    from server.ipc.shm import StateSegment

    seg = StateSegment.attach(name)
    seq = seg.write_count - 1  # the newest record written; since() returns later ones
    end = time.monotonic() + stop_after_s
    while time.monotonic() < end and not (stop is not None and stop.is_set()):
        res = seg.since(seq)
        seq = res.last_seq
        time.sleep(1.0 / rate_hz)
    seg.close()


def timing_figures(lateness_ns: Any, compute_ns: Any, period_us: float = 500.0) -> dict[str, Any]:
    """Loop timing figures from the ring's per-tick ``lateness_ns`` and ``compute_ns``: µs
    percentiles, and missed deadlines (a tick starting more than half a period late)."""
    import numpy as np

    lat = np.asarray(lateness_ns, dtype=np.float64) / 1e3
    comp = np.asarray(compute_ns, dtype=np.float64) / 1e3
    missed = int(np.sum(lat > period_us / 2))
    return {
        "ticks": int(lat.size),
        "lateness_p50_us": float(np.percentile(lat, 50)), "lateness_p99_us": float(np.percentile(lat, 99)),
        "lateness_p999_us": float(np.percentile(lat, 99.9)), "lateness_max_us": float(lat.max()),
        "missed_deadlines": missed, "missed_per_1e5_ticks": missed / lat.size * 1e5,
        "compute_p50_us": float(np.percentile(comp, 50)), "compute_p99_us": float(np.percentile(comp, 99)),
    }


class RingTiming:
    """Every tick's lateness and compute time, drained from the ring as it goes: call
    :meth:`drain` at least every 30 s (the ring holds 32.8 s), then :meth:`figures`."""

    def __init__(self, seg: Any) -> None:
        self.seg = seg
        self.seq = seg.write_count - 1  # the newest record written; since() returns later ones
        self._lat: list[Any] = []
        self._comp: list[Any] = []

    def drain(self) -> None:
        res = self.seg.since(self.seq)
        self.seq = res.last_seq
        if res.records.size:
            self._lat.append(res.records["lateness_ns"].copy())
            self._comp.append(res.records["compute_ns"].copy())

    def figures(self) -> dict[str, Any]:
        """:func:`timing_figures` of every tick drained so far."""
        import numpy as np

        return timing_figures(np.concatenate(self._lat), np.concatenate(self._comp), 1e6 / self.seg.tick_rate_hz)


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def bench_loop(*, seconds: float = 60.0) -> dict[str, Any]:
    """``sealab bench loop``: the control process on the simulator (running fig4b).

    Phase 1, ``seconds`` (default 60): only another process reads the ring at 100 Hz (the
    issue's condition); this process drains the ring once a second to keep every tick's
    lateness and compute time.  Phase 2, 10 s: commands every 100 ms (apply delay in ticks,
    ``wait_applied`` latency) and reads of the latest 1000 samples from this process (as long
as phase 1 when that is shorter, at least 2 s).
    cyclictest runs on the same CPU for as long as phase 1 in all, half just before the
    control process starts and half after it ends, so both see the machine over the same
    stretch of time (this VM's tail varies ~2× from minute to minute)."""
    import multiprocessing as mp
    import subprocess
    import sys
    import uuid

    import numpy as np

    from server.bench.cyclictest import combine, run_cyclictest
    from server.ipc.client import LoopClient
    from server.testing.waiting import stop_process

    seconds = float(seconds)
    command_s = min(10.0, max(2.0, seconds))  # phase 2
    name = f"sealab-bloop-{uuid.uuid4().hex[:8]}"  # (a prefix of its own: the tests check what each leaves)
    cpu = (os.cpu_count() or 1) - 1
    ct_runs: list[dict[str, Any]] = []

    def cyclictest_half() -> str:
        ct, why = run_cyclictest(seconds / 2, interval_us=500, threshold_us=250, priority=80, cpu=cpu)
        if ct is not None:
            ct_runs.append(ct)
        return why

    reason = cyclictest_half()
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "control", "--shm", name, "--cpu", str(cpu),
                             "--duration", str(seconds + 60)])  # its start-up line and errors: on our stderr
    out: dict[str, Any] = {}
    try:
        client = LoopClient.attach(name, timeout_s=20)
        client.command({"op": "preset", "name": "fig4b"})
        ctx = mp.get_context("spawn")
        reader_stop = ctx.Event()
        reader = ctx.Process(target=_reader_process, args=(name, seconds + command_s + 15, reader_stop))
        reader.start()
        time.sleep(1.0)  # let the reader attach
        seg = client.seg
        # -- phase 1: lateness while another process reads at 100 Hz --------------------------
        timing = RingTiming(seg)
        cpu0, t0 = _proc_cpu_s(proc.pid), time.monotonic()
        while time.monotonic() - t0 < seconds:
            time.sleep(1.0)
            timing.drain()
        cpu_s = _proc_cpu_s(proc.pid) - cpu0
        wall = time.monotonic() - t0
        # -- phase 2: commands and reads ------------------------------------------------------
        cmd_ticks, wait_ms, read_ms = [], [], []
        rho = 0.02
        t1 = time.monotonic()
        while time.monotonic() - t1 < command_s:
            rho = 0.03 if rho == 0.02 else 0.02
            before = seg.write_count
            t_send = time.perf_counter()
            v = client.command({"op": "params", "set": {"position.rho_Nm": rho}})
            wait_ms.append((time.perf_counter() - t_send) * 1e3)
            recs = client.window(200)
            hit = recs["seq"][recs["cmd_version"] >= v]
            if hit.size:
                cmd_ticks.append(int(hit[0]) - before + 1)
            t_r = time.perf_counter()
            client.window(1000)
            read_ms.append((time.perf_counter() - t_r) * 1e3)
            time.sleep(0.1)
        reader_stop.set()  # both phases ran with it
        reader.join(timeout=20)
        out["seconds"] = wall
        out.update(timing.figures())
        out.update({
            "loop_cpu_percent": 100 * cpu_s / wall,
            "command_applied_ticks_p99": float(np.percentile(cmd_ticks, 99)) if cmd_ticks else math.nan,
            "wait_applied_ms_p99": float(np.percentile(wait_ms, 99)) if wait_ms else math.nan,
            "read_latest_1000_ms_p99": float(np.percentile(read_ms, 99)),
            "commands_sent": len(wait_ms),
        })
        client.close()
    finally:
        stop_process(proc)
    if not reason:
        reason = cyclictest_half()
    if reason:
        out["cyclictest"] = f"not run: {reason}"
    else:
        ct = combine(ct_runs)
        out.update({"cyclictest_p50_us": ct["p50_us"], "cyclictest_p99_us": ct["p99_us"],
                    "cyclictest_p999_us": ct["p999_us"], "cyclictest_max_us": ct["max_us"],
                    "cyclictest_missed": ct["above_threshold"],
                    "cyclictest_missed_per_1e5": ct["above_threshold"] / max(ct["samples"], 1) * 1e5})
        out["ratio_p99_loop_over_cyclictest"] = out["lateness_p99_us"] / max(ct["p99_us"], 1e-9)
        out["ratio_p999_loop_over_cyclictest"] = out["lateness_p999_us"] / max(ct["p999_us"], 1e-9)
    return out
