"""Panel figures on this machine: sample-to-browser latency, redraw rate, server CPU.

``bench_panel(seconds=...)`` (total timed length, split over the three phases, at least 1 s
each) starts a real ``sealab serve`` (fig4b preset running) and measures:

1. **server path latency**: a Python WebSocket client subscribed like the panel (same
   signals, 60 frames/s, 200 buckets/s: the 10 s window); per binary frame,
   ``time.monotonic_ns()`` on arrival minus the ``t_ns`` (CLOCK_MONOTONIC at tick wake-up,
   read from the shared-memory ring by seq) of the frame's last record.
2. **sample-to-browser latency and redraw rate**: one headless chromium page showing 4 plots
   of a 10 s window (``?plots=position,error,motor,spring&viser=0``).  The page records, per
   redraw, the seq of the newest record drawn and the wall-clock time the draw finished
   (``performance.timeOrigin + performance.now()``); the record's wake-up time in wall-clock
   time comes from the segment header (``start_time_ns`` + ``t_ns`` − ``start_monotonic_ns``),
   and the browser-to-Python clock offset is measured (and subtracted) by bracketing
   ``performance.timeOrigin + performance.now()`` between two ``time.time_ns()`` calls.
   Also the page's requestAnimationFrame rate, data-redraw rate and draw time.
3. **server CPU** with two browser clients (the full panel, 6 plots, 3D view hidden): user +
   system time of the ``sealab serve`` process (``/proc/<pid>/stat``; the control process is
   a separate process and not counted) over the phase, in % of one core; plus the same with
   no client for reference; and the control loop's lateness, missed deadlines and compute
   time over every tick of the two-client phase (``loop_2_clients_*``).

Both browsers start once, before the phases (a browser with no page of the panel open asks
nothing of the server).  The browsers (and this process) run on the CPUs the control loop does not use, as the
users' computers would; the server pins itself the same way (``sealab serve``).
The 3D view is hidden in phases 2 and 3: headless chromium renders viser with software
WebGL on the panel's main thread, which measures this machine's CPU, not the panel.

Usage: ``sealab bench panel --seconds 30 [--json]``.  Needs playwright and /usr/bin/chromium
(the test extra).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.protocol.frames import STREAM_HEADER, STREAM_MAGIC

#: what the panel subscribes to (web/js/plots.js STREAM_SIGNALS) and how (web/js/main.js)
PANEL_SIGNALS = [
    "q_rad", "q_true_rad", "q_des_rad", "tau_m_applied_Nm", "tau_m_Nm", "tau_s_Nm", "tau_s_true_Nm",
    "tau_s_des_Nm", "d2_hat_rad_s2", "d4_hat_rad_s2", "d_force_hat_rad_s2", "lateness_ns", "compute_ns",
]
RATE_HZ = 60
BUCKETS_PER_S_10S = 200
FOUR_PLOTS = "position,error,motor,spring"

TARGET_LATENCY_P95_MS = 50.0
TARGET_FPS = 30.0
TARGET_SERVER_CPU_PCT = 30.0


def _helpers():
    from server.testing import browser

    return browser


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def _t_ns_of(seg: Any, seqs: np.ndarray) -> np.ndarray:
    """CLOCK_MONOTONIC wake-up time of the records ``seqs`` (NaN where no longer in the ring)."""
    from server.ipc.shm import RingOverrun

    for _ in range(5):  # a window of 7/8 of the ring: the writer must not lap the copy
        try:
            win = seg.window(seg.capacity * 7 // 8)
            break
        except RingOverrun:
            continue
    else:
        raise RuntimeError("could not copy the ring without the writer lapping it")
    idx = np.searchsorted(win["seq"], seqs)
    idx = np.clip(idx, 0, len(win) - 1)
    ok = win["seq"][idx] == seqs
    out = np.full(len(seqs), np.nan)
    out[ok] = win["t_ns"][idx[ok]]
    return out


def ws_latency(url: str, seg: Any, seconds: float) -> dict[str, Any]:
    """Phase 1: arrival (monotonic) minus the last record's wake-up time, per binary frame."""
    from websockets.sync.client import connect

    arrivals: list[int] = []
    seqs: list[int] = []
    frames = 0
    lost = 0
    with connect(url.replace("http://", "ws://") + "ws/stream", max_size=None) as ws:
        ws.send(json.dumps({"signals": PANEL_SIGNALS, "rate_hz": RATE_HZ, "buckets_per_s": BUCKETS_PER_S_10S}))
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                msg = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            now = time.monotonic_ns()
            if isinstance(msg, str):
                continue
            magic, _s, _b, _k, seq, n_lost = STREAM_HEADER.unpack_from(msg, 0)
            if magic != STREAM_MAGIC:
                continue
            frames += 1
            lost += n_lost
            arrivals.append(now)
            seqs.append(seq)
    lat_ms = (np.array(arrivals) - _t_ns_of(seg, np.array(seqs, dtype=np.uint64))) / 1e6
    lat_ms = lat_ms[np.isfinite(lat_ms)]
    return {
        "ws_frames_per_s": frames / seconds,
        "ws_records_lost": int(lost),
        "ws_latency_p50_ms": _pct(lat_ms, 50),
        "ws_latency_p95_ms": _pct(lat_ms, 95),
        "ws_latency_max_ms": float(lat_ms.max()) if lat_ms.size else float("nan"),
    }


def _clock_offset_ns(page: Any, budget_s: float = 4.0) -> tuple[float, float]:
    """Browser epoch clock minus Python's time.time_ns(), and the uncertainty (half the
    round trip), best of 60 tries or of those made in ``budget_s`` s (at least 5; a page
    that draws 60 frames/s answers one in 60 ms on a loaded 2-core machine)."""
    best = None
    end = time.monotonic() + budget_s
    for i in range(60):
        if i >= 5 and time.monotonic() > end:
            break
        t0 = time.time_ns()
        b = page.evaluate("performance.timeOrigin + performance.now()")
        t1 = time.time_ns()
        rt = t1 - t0
        if best is None or rt < best[1]:
            best = (b * 1e6 - (t0 + t1) / 2, rt)
    return best[0], best[1] / 2


def _wait_filled(page: Any, timeout_s: float = 20.0) -> None:
    page.wait_for_function(
        "window.__sealab && Object.values(window.__sealab.summary().plots).every(p => p.points > 100)",
        timeout=timeout_s * 1000)


def browser_figures(ctx: Any, srv: Any, seg: Any, seconds: float) -> dict[str, Any]:
    """Phase 2: one page (of the browser ``ctx``), 4 plots, 10 s window; the page is closed after."""
    # CLOCK_REALTIME - CLOCK_MONOTONIC, the same for every process of this machine
    wall_minus_mono = min((time.time_ns() - time.monotonic_ns() for _ in range(5)), key=abs)
    page = ctx.new_page()
    try:
        page.goto(f"{srv.url}?viser=0&plots={FOUR_PLOTS}")
        _wait_filled(page)
        page.evaluate("(() => { const m = window.__sealab.plots.metrics; m.drawMs.length = 0;"
                      " m.paintLatencyMs.length = 0; m.painted.length = 0; })()")
        r0 = page.evaluate("window.__sealab.plots.metrics.rafs")
        d0 = page.evaluate("window.__sealab.plots.metrics.redraws")
        t0 = time.monotonic()
        time.sleep(seconds)
        r1 = page.evaluate("window.__sealab.plots.metrics.rafs")
        d1 = page.evaluate("window.__sealab.plots.metrics.redraws")
        dt = time.monotonic() - t0
        summ = page.evaluate("window.__sealab.summary()")
        painted = np.array(page.evaluate("window.__sealab.plots.metrics.painted"), dtype=float).reshape(-1, 3)
        offset_ns, offset_err_ns = _clock_offset_ns(page, budget_s=max(1.0, seconds / 5))
    finally:
        page.close()
    t_ns = _t_ns_of(seg, painted[:, 0].astype(np.uint64))
    sample_wall = t_ns + wall_minus_mono
    ok = np.isfinite(sample_wall)
    e2e_ms = (painted[ok, 2] * 1e6 - offset_ns - sample_wall[ok]) / 1e6
    to_js_ms = (painted[ok, 1] * 1e6 - offset_ns - sample_wall[ok]) / 1e6
    return {
        "browser_plots": summ["n_plots"],
        "browser_window_s": summ["window_s"],
        "browser_raf_fps": (r1 - r0) / dt,
        "browser_redraw_fps": (d1 - d0) / dt,
        "browser_draw_p50_ms": summ["draw_ms_p50"],
        "browser_draw_p95_ms": summ["draw_ms_p95"],
        "browser_frame_to_paint_p95_ms": summ["paint_latency_ms_p95"],
        "sample_to_browser_p50_ms": _pct(e2e_ms, 50),
        "sample_to_browser_p95_ms": _pct(e2e_ms, 95),
        "sample_to_browser_max_ms": float(e2e_ms.max()) if e2e_ms.size else float("nan"),
        "sample_to_onmessage_p50_ms": _pct(to_js_ms, 50),
        "sample_to_onmessage_p95_ms": _pct(to_js_ms, 95),
        "clock_offset_uncertainty_ms": offset_err_ns / 1e6,
    }


def server_cpu(h: Any, browsers: list[Any], srv: Any, seg: Any, seconds: float) -> dict[str, Any]:
    """Phase 3: server CPU with no client, then with two browser clients (full panel, one page
    in each of the two browsers ``browsers``), and the control loop's timing while they stream
    (every tick of the phase, from the ring)."""
    from server.bench.loop import RingTiming

    idle_s = max(1.0, seconds / 3)
    c0 = h.proc_cpu_s(srv.pid)
    t0 = time.monotonic()
    time.sleep(idle_s)
    idle_pct = 100.0 * (h.proc_cpu_s(srv.pid) - c0) / (time.monotonic() - t0)
    # two browsers (a second tab of one browser would be a throttled background tab)
    pages = [ctx.new_page() for ctx in browsers]
    try:
        for p in pages:
            p.goto(f"{srv.url}?viser=0")
        for p in pages:
            _wait_filled(p)
        c0 = h.proc_cpu_s(srv.pid)
        t0 = time.monotonic()
        timing = RingTiming(seg)
        while time.monotonic() - t0 < seconds:  # drain every second: the ring holds 32 s
            time.sleep(min(1.0, max(0.0, seconds - (time.monotonic() - t0))))
            timing.drain()
        busy_pct = 100.0 * (h.proc_cpu_s(srv.pid) - c0) / (time.monotonic() - t0)
        fps = [p.evaluate("window.__sealab.summary().redraw_fps") for p in pages]
    finally:
        for p in pages:
            p.close()
    loop = timing.figures()
    return {"server_cpu_idle_pct": idle_pct, "server_cpu_2_clients_pct": busy_pct,
            "two_clients_redraw_fps": fps, **{f"loop_2_clients_{k}": v for k, v in loop.items()}}


def bench_panel(*, seconds: float = 60.0) -> dict[str, Any]:
    """All figures of the panel issue (see the module docstring), over ``seconds`` s in all
    (three phases of at least 5 s)."""
    h = _helpers()
    reason = h.chromium_missing()
    if reason:
        raise RuntimeError(f"bench panel needs a browser: {reason}")
    from server.ipc.shm import StateSegment

    phase = max(1.0, float(seconds) / 3)
    out: dict[str, Any] = {"phase_s": phase}
    with tempfile.TemporaryDirectory(prefix="sealab-bench-panel-") as logs, \
            h.sealab_server(log_dir=Path(logs)) as srv:  # its log and recordings, removed after
        # the browsers stand in for the users' computers: keep their rendering (software
        # WebGL/canvas here) off the loop's CPU; what they ask of the server is unchanged
        from server.rt import default_loop_cpu, keep_off_cpus

        out["browsers_on_cpus"] = keep_off_cpus({default_loop_cpu()})
        srv.post("/api/presets/fig4b")
        seg = StateSegment.attach(srv.shm)
        # both browsers start once, before the phases; a browser with no page of the panel
        # open asks nothing of the server
        try:
            with h.chromium(2) as browsers:
                out.update(ws_latency(srv.url, seg, phase))
                out.update(browser_figures(browsers[0], srv, seg, phase))
                out.update(server_cpu(h, browsers, srv, seg, phase))
        finally:
            seg.close()
    out["target_latency_p95_le_50ms"] = out["sample_to_browser_p95_ms"] <= TARGET_LATENCY_P95_MS
    out["target_redraw_ge_30fps"] = out["browser_redraw_fps"] >= TARGET_FPS
    out["target_server_cpu_le_30pct"] = out["server_cpu_2_clients_pct"] <= TARGET_SERVER_CPU_PCT
    return out
