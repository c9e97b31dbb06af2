"""Oscilloscope figures on a real ``sealab serve`` (the simulator running fig5a: chattering),
with the panel in headless Chromium for the figures the user sees.

``bench_scope(seconds=...)`` waits until the ring holds 31 s, then measures and prints, each
with the oscilloscope issue's target (``target_*`` says whether it was met; the sizes, also
printed, are those of the targets: ``--quick`` takes a tenth of them and fewer repetitions,
and gives no ``target_*``, ``None``: every part run once, in ≈ 30 s):

1. **scroll-back request**: 10 s of 3 signals at full rate (20 000 samples, binary), ms,
   p50 / p99 / max of 40 (target ≤ 100 ms);
2. **statistics over 60 000 samples** (4 signals): the ``GET /api/scope/stats`` request, ms,
   p50 / p99 / max of 60 (target ≤ 20 ms); also the computation alone (``signal_matrix`` +
   ``window_stats_rows`` on the same records, in this process) and the spectrum request;
3. **trigger → capture shown in the panel**: a setpoint trigger armed, then a reference step;
   from the end of the capture's post-trigger time (the wake-up of its last tick, the ring's
   ``t_ns``) to the frame after the panel drew the capture (``requestAnimationFrame`` after
   its redraw, ``performance.timeOrigin + performance.now()``; the browser-to-Python clock
   offset is measured and subtracted, as ``sealab bench panel`` does), ms, p50 / max of 8
   (target ≤ 150 ms).  The panel keeps a long poll of ``GET /api/scope/status`` outstanding
   that brings a new capture with its view; the parts: when the page had that answer
   (``seen``, ``view_answered``: the same answer now), and, before the page is opened, the same
   long poll from this process alone (``trigger_to_capture_in_long_poll``, 4 captures: the
   server's part);
4. **pan and zoom of a 60 000-sample capture in the panel**: a 30 s capture shown whole, then
   for ``seconds`` s (at least 3), in the page, on every animation frame one scripted action on
   the plot: mouse-wheel zooms about the middle, a drag-selection (zoom to a span), scrolls,
   the whole capture again; the page's ``requestAnimationFrame`` rate meanwhile, fps (target
   ≥ 30 fps), its longest frame and p99, the views redrawn and fetched per second;
5. the loop's **lateness** p99 / max over ``seconds`` without a trigger and with a normal-mode
   trigger armed that takes captures all along (they should not differ beyond noise): either
   edge of the chattering motor torque about its median of the last 0.5 s, a quarter of its
   10–90 % spread as hysteresis, 0.25 s captures.

The browser runs on the CPUs the control loop does not use, as a user's computer would; the
page is the panel with the 3D view hidden and one live plot (``?viser=0&plots=position``).
Usage: ``sealab bench scope [--seconds S] [--quick] [--json]``; needs playwright and /usr/bin/chromium.
"""

from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["bench_scope"]

TARGET_SCROLL_BACK_MS = 100.0
TARGET_STATS_MS = 20.0
TARGET_TRIGGER_TO_SHOWN_MS = 150.0
TARGET_PAN_ZOOM_FPS = 30.0
SCOPE = "window.__sealab.scope"
STATS_SIGNALS = "q_rad,tau_m_applied_Nm,e_q_rad,tau_s_Nm"


@dataclass(frozen=True)
class Sizes:
    """What the benchmark measures on: samples (at 2 kHz) and repetitions."""

    scroll_samples: int = 20_000
    """The scroll-back window (10 s of 3 signals), ending as many samples ago."""
    scroll_reps: int = 40
    stats_samples: int = 60_000
    stats_reps: int = 60
    spectrum_reps: int = 10
    long_polls: int = 4
    shown_captures: int = 8
    pan_zoom_capture_s: float = 30.0
    min_seconds: float = 3.0
    """The shortest pan/zoom and lateness phases, s."""

    @property
    def ring_samples(self) -> int:
        """The samples the ring must hold before the requests: their windows, 2000 to spare."""
        return max(2 * self.scroll_samples, self.stats_samples) + 2_000


FULL = Sizes()
QUICK = Sizes(scroll_samples=2_000, scroll_reps=5, stats_samples=6_000, stats_reps=5, spectrum_reps=2,
              long_polls=1, shown_captures=1, pan_zoom_capture_s=2.0, min_seconds=1.0)


def _figures(times_ms: list[float]) -> dict[str, float]:
    """p50, p99 and max of ``times_ms``."""
    a = np.asarray(times_ms, dtype=float)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def _timed(fn: Any, n: int) -> dict[str, float]:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return _figures(times)


def _requests(http: Any, seg: Any, sz: Sizes) -> dict[str, Any]:
    """Figures 1 and 2: the scroll-back, statistics and spectrum requests (each on a window
    of the ring taken afresh, so that it is all still there)."""
    from control_core.scope import window_stats_rows
    from server.api.scope import signal_matrix

    out: dict[str, Any] = {}

    def window(n: int, back: int = 200) -> dict[str, int]:
        seq1 = seg.write_count - back
        return {"seq0": seq1 - n, "seq1": seq1}

    n = sz.scroll_samples

    def scroll() -> None:  # (10 s) ending as long ago
        r = http.get("/api/scope/range", params={
            "signals": "q_rad,tau_m_applied_Nm,e_q_rad", "format": "binary", **window(n, n),
            "max_points": 10 * n})
        r.raise_for_status()
        assert len(r.content) > n * 8 * 5

    for _ in range(3):  # warm: imports, first allocations
        scroll()
    out["scroll_back_samples"] = n
    out["scroll_back_full_rate"] = _timed(scroll, sz.scroll_reps)
    m = sz.stats_samples

    def stats() -> None:
        r = http.get("/api/scope/stats", params={"signals": STATS_SIGNALS, **window(m)})
        r.raise_for_status()
        assert r.json()["samples"] == m, r.json()["samples"]

    stats()
    out["stats_samples"] = m
    out["stats_request"] = _timed(stats, sz.stats_reps)
    recs = seg.since(seg.write_count - m - 1, max_records=m).records
    names = STATS_SIGNALS.split(",")
    out["stats_compute"] = _timed(lambda: window_stats_rows(signal_matrix(recs, names)), sz.stats_reps)

    def spectrum(timeout_s: float = 10.0) -> None:
        http.get("/api/scope/spectrum", params={"signal": "tau_m_applied_Nm", **window(m)},
                 timeout=timeout_s).raise_for_status()

    spectrum(60.0)  # the first one imports scipy.signal
    out["spectrum_request"] = _timed(spectrum, sz.spectrum_reps)
    return out


def _arm(http: Any, length_s: float, pre_fraction: float) -> None:
    http.post("/api/scope/arm", json={"condition": "setpoint", "source": "q_des_rad", "level": 1e-6,
                                      "pre_fraction": pre_fraction, "length_s": length_s,
                                      "mode": "single"}).raise_for_status()


def _reference(http: Any, reference: dict[str, Any]) -> None:
    """Put the position reference; a 503 (the loop applied it after the server's answer
    timeout, seen on a loaded machine) is not retried: the loop applies it all the same."""
    r = http.put("/api/reference", json={"kind": "position", "reference": reference})
    if r.status_code != 503:
        r.raise_for_status()


def _step(http: Any, amplitude_rad: float) -> None:
    _reference(http, {"type": "step", "amplitude": amplitude_rad})


def _arm_before_a_step(http: Any, length_s: float, pre_fraction: float, settle_s: float,
                       timeout_s: float = 60.0) -> dict[str, Any]:
    """A setpoint trigger armed on a still reference, still armed ``settle_s`` later (five
    tries); its status."""
    from server.testing.waiting import wait_until

    def still() -> bool:  # the reference has settled (a new one blends in, then steps): only our step fires
        v = http.get("/api/scope/range", params={"signals": "q_des_rad", "last_s": 1.5}).json()["values"]
        return max(v["q_des_rad"]) == min(v["q_des_rad"])

    for _ in range(5):
        wait_until(still, timeout_s=timeout_s, interval_s=0.05, what="a still reference")
        _arm(http, length_s, pre_fraction)
        time.sleep(settle_s)
        st = http.get("/api/scope/status").json()
        if st["state"] == "armed":
            return st
    raise RuntimeError(f"the trigger fired before the step, five times: {st}")


def _show_capture(page: Any, http: Any, length_s: float, pre_fraction: float, amplitude_rad: float,
                  timeout_s: float = 60.0) -> tuple[dict[str, Any], dict[str, Any]]:
    """Arm a setpoint trigger, wait until the panel sees it armed, step the reference; the
    status's capture and the panel's record of drawing it."""
    page.evaluate(f"{SCOPE}.goLive()")
    n = page.evaluate(f"{SCOPE}.metrics.shown.length")
    _arm_before_a_step(http, length_s, pre_fraction, 0.3, timeout_s)  # (the page's long poll is woken by it)
    page.wait_for_function("document.querySelector('#scope-trig-state').dataset.state === 'armed'",
                           timeout=timeout_s * 1000)
    _step(http, amplitude_rad)
    page.wait_for_function(f"{SCOPE}.metrics.shown.length > {n}", timeout=timeout_s * 1000)
    shown = page.evaluate(f"{SCOPE}.metrics.shown[{n}]")
    cap = http.get("/api/scope/status").json()["last_capture"]
    assert shown["source"] == f"capture:{cap['name']}", (shown, cap)
    return cap, shown




def _long_poll_seen(http: Any, seg: Any, n: int = 4) -> dict[str, Any]:
    """The server's part of figure 3, no browser: from the capture's last tick to this
    process having the long poll's answer that names it, ms, p50 / max of ``n``."""
    wall_minus_mono = min((time.time_ns() - time.monotonic_ns() for _ in range(5)), key=abs)
    lat = []
    for i in range(n):
        st = _arm_before_a_step(http, 0.25, 0.2, 0.05)
        rev = st["revision"]
        _step(http, 0.05 if i % 2 == 0 else -0.05)
        deadline = time.monotonic() + 60.0
        while st["last_capture"] is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"no capture 60 s after the step: {st}")
            st = http.get("/api/scope/status", params={"wait_s": 5, "revision": rev}, timeout=30).json()
            rev = st["revision"]
        got_ns = time.time_ns()
        last = seg.since(st["last_capture"]["last_seq"] - 1, max_records=1).records
        lat.append((got_ns - (int(last["t_ns"][0]) + wall_minus_mono)) / 1e6)
    return {"trigger_to_capture_in_long_poll": _figures(lat)}


def _trigger_to_shown(page: Any, http: Any, seg: Any, n: int = 8) -> dict[str, Any]:
    """Figure 3 (see the module docstring)."""
    from server.bench.panel import _clock_offset_ns

    wall_minus_mono = min((time.time_ns() - time.monotonic_ns() for _ in range(5)), key=abs)
    offset_ns, offset_err_ns = _clock_offset_ns(page)
    lat: dict[str, list[float]] = {"seen_ms": [], "answered_ms": [], "wall_ms": []}
    for i in range(n):
        cap, shown = _show_capture(page, http, 0.25, 0.2, 0.05 if i % 2 == 0 else -0.05)
        last = seg.since(cap["last_seq"] - 1, max_records=1).records
        end_wall_ns = int(last["t_ns"][0]) + wall_minus_mono
        for k, v in lat.items():
            v.append((shown[k] * 1e6 - offset_ns - end_wall_ns) / 1e6)
    return {"trigger_to_capture_shown": _figures(lat["wall_ms"]),
            "trigger_to_capture_seen_in_status": _figures(lat["seen_ms"]),
            "trigger_to_capture_view_answered": _figures(lat["answered_ms"]),
            "clock_offset_uncertainty_ms": offset_err_ns / 1e6}


#: for ``duration_ms``, on every animation frame one user action on the scope's plot, in a
#: cycle of 12: four wheel zooms in about the middle, four out, a drag-selection of the middle
#: 40 % (zoom to it), a scroll back and forward, the whole capture again (as a double-click)
_DRIVE_JS = """(durationMs) => new Promise((resolve) => {
    const sc = window.__sealab.scope, over = sc.u.over, r = over.getBoundingClientRect();
    const cx = r.left + r.width / 2, cy = r.top + r.height / 2;
    const mouse = (target, type, x) => target.dispatchEvent(new MouseEvent(type, {bubbles: true, cancelable: true,
        clientX: x, clientY: cy, button: 0, buttons: type === 'mouseup' ? 0 : 1}));
    const wheel = (dy) => over.dispatchEvent(new WheelEvent('wheel', {bubbles: true, cancelable: true, deltaY: dy,
        clientX: cx, clientY: cy}));
    const frames = [];
    let k = 0, t0 = null;
    const step = (t) => {
        if (t0 === null) t0 = t;
        frames.push(t);
        const p = k % 12;
        if (p < 4) wheel(-120);
        else if (p < 8) wheel(120);
        else if (p === 8) { mouse(over, 'mousedown', cx - 0.2 * r.width); mouse(over, 'mousemove', cx);
            mouse(over, 'mousemove', cx + 0.2 * r.width); mouse(document, 'mouseup', cx + 0.2 * r.width); }
        else if (p === 9) sc.pan(-0.25);
        else if (p === 10) sc.pan(0.25);
        else sc.showSource(sc.source);
        k++;
        if (t - t0 < durationMs) requestAnimationFrame(step); else resolve({frames, events: k});
    };
    requestAnimationFrame(step);
})"""


def _pan_zoom(page: Any, http: Any, seconds: float, capture_s: float) -> dict[str, Any]:
    """Figure 4 (see the module docstring)."""
    cap, _ = _show_capture(page, http, capture_s, 0.99, 0.05)
    need = int(capture_s * 2000 * 0.98)
    page.wait_for_function(f"{SCOPE}.meta && {SCOPE}.meta.samples >= {need} && {SCOPE}.inflight === null",
                           timeout=30_000)
    samples = page.evaluate(f"{SCOPE}.meta.samples")
    f0, r0 = page.evaluate(f"[{SCOPE}.fetches, {SCOPE}.metrics.redraws]")
    t0 = time.monotonic()
    res = page.evaluate(_DRIVE_JS, seconds * 1000.0)
    dt = time.monotonic() - t0
    f1, r1 = page.evaluate(f"[{SCOPE}.fetches, {SCOPE}.metrics.redraws]")
    frames = np.asarray(res["frames"], dtype=float)
    gaps = np.diff(frames)
    span_s = (frames[-1] - frames[0]) / 1e3 if frames.size > 1 else float("nan")
    return {"pan_zoom_capture_samples": samples, "pan_zoom_events_per_s": res["events"] / span_s,
            "pan_zoom_fps": float((frames.size - 1) / span_s),
            "pan_zoom_longest_frame_ms": float(gaps.max()) if gaps.size else float("nan"),
            "pan_zoom_frame_p99_ms": float(np.percentile(gaps, 99)) if gaps.size else float("nan"),
            "pan_zoom_views_redrawn_per_s": (r1 - r0) / dt, "pan_zoom_views_fetched_per_s": (f1 - f0) / dt,
            "pan_zoom_capture": cap["name"]}


def _lateness(http: Any, seg: Any, seconds: float) -> dict[str, Any]:
    """Figure 5: the loop's lateness without and with a normal-mode trigger armed."""
    from server.testing.waiting import wait_until

    def lateness() -> dict[str, float]:
        n0 = seg.write_count
        wait_until(lambda: seg.write_count > n0 + seconds * 2000, timeout_s=seconds * 3 + 10, interval_s=0.05)
        w = np.sort(seg.window(int(seconds * 2000))["lateness_ns"] / 1e3)
        return {"p99_us": float(w[int(0.99 * (w.size - 1))]), "max_us": float(w[-1])}

    out: dict[str, Any] = {}
    http.post("/api/scope/disarm").raise_for_status()
    out["lateness_no_trigger"] = lateness()
    # either edge of the chattering torque about its own median (the holding torque against
    # gravity is not 0), with a quarter of its 10–90 % spread as hysteresis: captures all along
    tau = seg.window(1000)["tau_m_applied_Nm"].astype(float)  # the last 0.5 s
    lo, mid, hi = np.percentile(tau, [10, 50, 90])
    out["trigger_level_Nm"], out["trigger_hysteresis_Nm"] = float(mid), float(max(1e-6, 0.25 * (hi - lo)))
    http.post("/api/scope/arm", json={"condition": "either", "source": "tau_m_applied_Nm",
                                      "level": out["trigger_level_Nm"], "hysteresis": out["trigger_hysteresis_Nm"],
                                      "length_s": 0.25, "mode": "normal", "max_captures": 1000}).raise_for_status()
    out["lateness_trigger_armed"] = lateness()
    out["captures_taken_meanwhile"] = http.get("/api/scope/status").json()["captures"]
    http.post("/api/scope/disarm").raise_for_status()
    return out


def bench_scope(seconds: float = 5.0, quick: bool = False) -> dict[str, Any]:
    """Run the measurements above (``quick``: on :data:`QUICK`'s sizes, no targets); returns
    the figures (also printed by ``sealab bench scope``)."""
    from server.ipc.shm import StateSegment
    from server.rt import default_loop_cpu, keep_off_cpus
    from server.testing import browser as h
    from server.testing.waiting import wait_until

    reason = h.chromium_missing()
    if reason:
        raise RuntimeError(f"bench scope needs a browser: {reason}")
    sz = QUICK if quick else FULL
    seconds = max(sz.min_seconds, float(seconds))
    out: dict[str, Any] = {"quick": quick}
    with tempfile.TemporaryDirectory(prefix="sealab-bench-scope-") as logs, \
            h.sealab_server(log_dir=Path(logs)) as srv:
        http = srv.http
        h.warm_up(http)
        out["browser_on_cpus"] = keep_off_cpus({default_loop_cpu()})
        seg = StateSegment.attach(srv.shm)
        try:
            http.post("/api/presets/fig5a").raise_for_status()
            need = sz.ring_samples
            print(f"bench scope: filling the ring ({need / 2000:.0f} s)…", file=sys.stderr, flush=True)
            wait_until(lambda: seg.write_count > need, timeout_s=need / 500 + 60, what=f"{need} samples in the ring")
            out.update(_requests(http, seg, sz))
            _reference(http, {"type": "constant", "value": 0.0})
            out.update(_long_poll_seen(http, seg, sz.long_polls))
            with h.chromium() as ctx:
                page = ctx.new_page()
                page.goto(srv.url + "?viser=0&plots=position")  # the scope and one live plot
                page.wait_for_function(f"window.__sealab && {SCOPE}.ready && {SCOPE}.fetches > 2", timeout=60_000)
                page.evaluate("document.querySelector('#scope').scrollIntoView()")
                _reference(http, {"type": "constant", "value": 0.0})
                out.update(_trigger_to_shown(page, http, seg, sz.shown_captures))
                out.update(_pan_zoom(page, http, seconds, sz.pan_zoom_capture_s))
                page.close()
            out.update(_lateness(http, seg, seconds))
        finally:
            seg.close()
    met = {"target_scroll_back_le_100ms": out["scroll_back_full_rate"]["max_ms"] <= TARGET_SCROLL_BACK_MS,
           "target_stats_le_20ms": out["stats_request"]["p99_ms"] <= TARGET_STATS_MS,
           "target_trigger_to_shown_le_150ms": out["trigger_to_capture_shown"]["max_ms"] <= TARGET_TRIGGER_TO_SHOWN_MS,
           "target_pan_zoom_ge_30fps": out["pan_zoom_fps"] >= TARGET_PAN_ZOOM_FPS}
    out.update({k: None if quick else v for k, v in met.items()})  # the targets hold for the full sizes
    return out
