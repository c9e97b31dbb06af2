"""Benchmarks that print figures (``sealab bench WHAT``).  Performance targets are checked
here, not in timed unit tests.

``core``: one control tick (filters + observers + controller) median and p99 in µs, the
speed of a 20 s preset relative to real time, and the wall time of a 64-variant sweep.
"""

from __future__ import annotations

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

    from server.cli import _sweep_one

    grid = [{"g_smc": g, "rho": r, "g_dob": d}
            for g in (150, 200, 250, 300) for r in (0.01, 0.02, 0.04, 0.08) for d in (300, 400, 500, 600)]
    jobs = os.cpu_count() or 1
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(_sweep_one, [(preset, c, None) for c in grid]))
    return time.monotonic() - t0, jobs


def bench_core(sweep: bool = True) -> dict[str, Any]:
    """All figures of the control-core issue."""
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
    if sweep:
        wall, jobs = _sweep_64()
        out["sweep_64_fig4b_wall_s"] = wall
        out["sweep_processes"] = jobs
    return out
