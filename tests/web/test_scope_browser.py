"""The oscilloscope card of the panel in Chromium, on a real ``sealab serve``: pause keeps the
ring (and a recording) filling while the view stays; scrolling back reaches the paused time
at full rate; hover, cursors (statistics equal numpy's on the API's samples), spectrum (peak
at an injected sine), a trigger captured at the step's tick and shown with its mark (drawn
from the status's long-poll answer, which brings the capture's view), a ghost
with the RMS of the difference, the XY view — and screenshots checked by what they show.

One server and one page for the module (browser tests are expensive); each test puts the
loop and the card back to live, idle, free motion first.  Screenshots: sealab-scope-*.png in the
system's temporary folder.
"""

from __future__ import annotations

import math
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.testing.browser import chromium, chromium_missing, colour_stats, read_png, sealab_server, warm_up
from server.testing.waiting import wait_until
from tests.state_helpers import ok
from tests.web.panel_helpers import WITH_SCOPE

#: (one worker runs the module: its server and page are made once)
pytestmark = [pytest.mark.xdist_group("scope-browser"), pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(chromium_missing() is not None, reason=chromium_missing() or "")]

WAIT_S = 30.0
SHOTS = Path(tempfile.gettempdir())
TRACE_COLOURS = ["#4fc3f7", "#ffb74d", "#ba68c8"]  #: the scope's first three signals (scope.js COLORS)
SCOPE = "window.__sealab.scope"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with sealab_server(log_dir=tmp_path_factory.mktemp("scope-serve")) as srv:
        warm_up(srv.http)
        yield srv


@pytest.fixture(scope="module")
def page(server):
    with chromium() as ctx:
        pg = ctx.new_page()
        pg.errors = []
        pg.on("pageerror", lambda e: pg.errors.append(str(e)))
        pg.goto(server.url + "?" + WITH_SCOPE)
        pg.wait_for_function(f"window.__sealab !== undefined && {SCOPE}.ready && {SCOPE}.fetches > 2",
                             timeout=int(WAIT_S * 1000))
        pg.locator("#scope").scroll_into_view_if_needed()
        yield pg
        assert not pg.errors, pg.errors


@pytest.fixture
def live(server, page) -> Any:
    """The loop idle in free motion, no trigger armed, the card live with no cursors or ghost."""
    http = server.http
    ok(http.put("/api/sim/environment", json={"type": "free"}))
    ok(http.post("/api/scope/disarm"))
    ok(http.put("/api/mode", json={"mode": "idle"}))
    page.evaluate(f"{SCOPE}.clearCursors(); {SCOPE}.clearGhost(); {SCOPE}.goLive()")
    page.mouse.move(5, 5)
    n = page.evaluate(f"{SCOPE}.fetches")
    wait_js(page, f"{SCOPE}.fetches > {n} + 1 && {SCOPE}.live")
    return page


def wait_js(page, cond: str) -> None:
    """Wait until the JS expression ``cond`` holds; on time-out say what the card held."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(cond, timeout=int(WAIT_S * 1000))
    except PlaywrightTimeout as exc:
        raise AssertionError(f"{cond!r} not met in {WAIT_S} s: {str(exc)[:200]}; scope: {scope(page)}") from None


def scope(page) -> dict[str, Any]:
    return page.evaluate(f"{SCOPE}.summary()")


def ring(server, seq0: int, seq1: int, signals: str) -> dict[str, Any]:
    """Every sample of [seq0, seq1) through the API (waits until the ring has them)."""
    wait_until(lambda: server.get("/api/scope/status")["newest_seq"] >= seq1, timeout_s=WAIT_S, what="samples")
    r = server.http.get("/api/scope/range", params={"signals": signals, "seq0": seq0, "seq1": seq1,
                                                     "max_points": 200000})
    return ok(r)


def shot(page, name: str) -> tuple[np.ndarray, dict[str, list[float]]]:
    """A screenshot of the card and the boxes of its plot areas in it (device pixels)."""
    path = SHOTS / f"sealab-scope-{name}.png"
    page.locator("#scope").screenshot(path=str(path))
    boxes = page.evaluate("""() => { const c = document.querySelector('#scope').getBoundingClientRect();
        const box = (sel) => { const e = document.querySelector(sel); if (!e) return null;
            const r = e.getBoundingClientRect(); return [r.x - c.x, r.y - c.y, r.width, r.height]; };
        return {plot: box('#scope-plot .u-over'), spectrum: box('#scope-spectrum-plot .u-over'),
                xy: box('#scope-xy-canvas'), dpr: devicePixelRatio}; }""")
    return read_png(path), boxes


def region(img: np.ndarray, box: list[float], dpr: float) -> np.ndarray:
    x, y, w, h = (round(v * dpr) for v in box)
    return img[y:y + h, x:x + w]


PAUSE_S = 10.0  #: how long the view stays paused (the issue's check), s


def test_paused_for_10_s_while_recording_the_recording_has_every_sample_and_scrolling_shows_them(server, live):
    """test that while the card is paused for 10 s the ring's seq advances and a recording gets
    every sample, the view does not move; scrolling into the paused time and zooming in shows
    the samples written while paused at full rate, equal to the ring's and the recording's;
    hover reads a sample's exact value"""
    page = live
    rec = ok(server.http.post("/api/recordings/start", json={"name": "scope-pause"}))
    page.keyboard.press("s")
    wait_js(page, f"!{SCOPE}.live && {SCOPE}.inflight === null")  # the frozen view's samples fetched
    paused = scope(page)
    seq_paused = paused["meta"]["newest_seq"]
    view = paused["view"]
    n = paused["fetches"]
    paused_ticks = int(PAUSE_S * 2000)
    wait_until(lambda: server.get("/api/scope/status")["newest_seq"] > seq_paused + paused_ticks + 200,
               timeout_s=WAIT_S + PAUSE_S, what="the ring filling for 10 s while paused")
    now = scope(page)
    assert now["view"] == view and now["fetches"] == n and now["meta"]["newest_seq"] == seq_paused
    stop = ok(server.http.post("/api/recordings/stop"))
    assert stop["drops"] == 0 and stop["samples"] > paused_ticks, stop
    # every sample of the paused time is in the recording: no gap in its seq
    from server.recording.mcap_io import load_recording

    recs = load_recording(Path(server.log_path.parent) / "recordings" / rec["name"]).records
    seq = recs["seq"].astype(np.int64)
    assert np.all(np.diff(seq) == 1) and seq[0] <= seq_paused and seq[-1] > seq_paused + paused_ticks
    # scroll forward into the paused time (three whole windows: 4–6 s after the pause), zoom in
    # to 1/8 of a window: full rate, the samples written while the view was paused
    for _ in range(3):
        page.keyboard.press("Shift+ArrowRight")
    for _ in range(3):
        page.keyboard.press("+")
    wait_js(page, f"{SCOPE}.meta && !{SCOPE}.meta.decimated && {SCOPE}.inflight === null"
                  f" && {SCOPE}.view.x0 > {view['x1'] + 4}")
    s = scope(page)
    meta = s["meta"]
    assert meta["samples"] == meta["seq1"] - meta["seq0"] and meta["samples"] >= 400
    # 4–6 s after the frozen view's right edge (the view's times are seq / 2000 Hz; seq_paused is
    # newer: the ring's newest when the frozen view's samples were fetched)
    edge_seq = view["x1"] * 2000
    assert edge_seq + 8000 <= meta["seq0"] + 1 and meta["seq1"] <= edge_seq + 12000, (meta, view)
    data = page.evaluate(f"Array.from({SCOPE}.data.min.q_true_rad)")
    expect = ring(server, meta["seq0"], meta["seq1"], "q_true_rad")
    assert data == expect["values"]["q_true_rad"]
    i0 = int(np.searchsorted(seq, meta["seq0"]))
    assert data == recs["q_true_rad"][i0:i0 + meta["samples"]].tolist()  # the recording's samples too
    # each sample a point; hover at the middle: the exact value of the nearest sample
    box = page.locator("#scope-plot .u-over").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    wait_js(page, "document.querySelector('#scope-readout').dataset.seq !== undefined")
    seq_h = int(page.locator("#scope-readout").get_attribute("data-seq"))
    text = page.locator("#scope-readout").inner_text()
    v = expect["values"]["q_true_rad"][seq_h - meta["seq0"]]
    shown = re.search(r"q_true_rad (\S+) rad", text)
    assert shown and float(shown.group(1)) == pytest.approx(v, rel=1e-6, abs=1e-12), (text, v)  # 7 digits
    seen: list = []

    def drawn() -> dict | None:  # the trace across the plot (a slow machine draws it a frame later)
        img, boxes = shot(page, "paused-full-rate")
        st = colour_stats(region(img, boxes["plot"], boxes["dpr"]), TRACE_COLOURS[:1])
        seen[:] = [st]
        return st if st["width"] > 0.8 and st["pixels"] > 200 else None

    wait_until(drawn, timeout_s=WAIT_S, interval_s=0.5, what="the paused trace drawn across the plot",
               describe=lambda: seen)


def test_cursor_statistics_equal_numpy_on_the_apis_samples_and_the_spectrum_peaks_at_an_injected_sine(server, live):
    """test that two cursors give Δt, 1/Δt and per-signal statistics equal to numpy's on the ring's
    samples between them, and the spectrum of the torque of a 23 Hz 'human' hand peaks there"""
    page = live
    ok(server.http.put("/api/sim/environment", json={"type": "human", "amplitudes_rad": [0.02],
                                                     "frequencies_hz": [23.0], "phases_rad": [0.0]}))
    start = server.get("/api/scope/status")["newest_seq"]
    wait_until(lambda: server.get("/api/scope/status")["newest_seq"] > start + 4400, timeout_s=WAIT_S,
               what="2 s of the hand")
    page.select_option("#scope-spec-signal", "tau_env_Nm")
    page.evaluate(f"{SCOPE}.toggleSignal('tau_env_Nm', true)")
    page.keyboard.press("s")
    t1 = scope(page)["meta"]["newest_seq"] / 2000.0
    page.evaluate(f"{SCOPE}.setView({t1 - 2.2}, {t1})")
    page.evaluate(f"{SCOPE}.placeCursor('a', {t1 - 2.05}); {SCOPE}.placeCursor('b', {t1 - 0.05})")
    wait_js(page, f"{SCOPE}.stats && {SCOPE}.stats.samples > 3000")
    wait_js(page, "document.querySelector('#scope-spectrum-info').dataset.peakHz !== undefined")
    s = scope(page)["stats"]
    assert s["samples"] == 4001 and s["dt_s"] == pytest.approx(2.0) and s["inv_dt_hz"] == pytest.approx(0.5)
    data = ring(server, s["seq0"], s["seq1"], ",".join(s["signals"]))
    for name, st in s["signals"].items():
        v = np.array([math.nan if x is None else x for x in data["values"][name]])
        assert st["at_a"] == v[0] and st["at_b"] == v[-1] and st["min"] == v.min() and st["max"] == v.max()
        assert st["mean"] == pytest.approx(v.mean(), rel=1e-12, abs=1e-15)
        assert st["rms"] == pytest.approx(np.sqrt(np.mean(v * v)), rel=1e-12)
        assert st["std"] == pytest.approx(v.std(), rel=1e-12, abs=1e-15)
    assert page.locator("#scope-stats tr[data-signal=tau_env_Nm] td[data-stat=rms]").inner_text() != "–"
    assert "Δt 2000 ms" in page.locator("#scope-dt").inner_text()
    info = page.locator("#scope-spectrum-info")
    peak = float(info.get_attribute("data-peak-hz"))
    assert abs(peak - 23.0) <= 2000 / 1024, (peak, info.inner_text())
    img, boxes = shot(page, "cursors-spectrum")
    spec = region(img, boxes["spectrum"], boxes["dpr"])
    trace = colour_stats(spec, ["#4fc3f7"])
    mark = colour_stats(spec, ["#ffb74d"], tol=0.15)  # the peak's line, dot and label
    assert trace["width"] > 0.8 and mark["pixels"] > 100 and mark["height"] > 0.7, (trace, mark)
    page.evaluate(f"{SCOPE}.toggleSignal('tau_env_Nm', false)")


def hold_position(server) -> None:
    """At rest at 0 rad (a short approach), then position mode until the reference is still."""
    ok(server.http.post("/api/sim/reset", json={"q0_rad": 0.0}))
    ok(server.http.put("/api/mode", json={"mode": "position"}))

    def still() -> bool:
        if server.get("/api/status")["approach"]["phase"] != "run":
            return False
        v = ok(server.http.get("/api/scope/range", params={"signals": "q_des_rad", "last_s": 0.1}))
        return max(v["values"]["q_des_rad"]) == min(v["values"]["q_des_rad"])

    wait_until(still, timeout_s=WAIT_S, what="holding position", describe=lambda: server.get("/api/status")["approach"])


def test_a_trigger_armed_in_the_panel_shows_the_capture_at_the_steps_tick_with_a_ghost_and_xy(server, live):
    """test that a setpoint trigger armed from the card captures a reference step at the tick the
    ring has it, shows it frozen with its mark, freezes it as a ghost over live data with the
    RMS of the difference shown, and the XY view draws the capture's points"""
    page = live
    hold_position(server)
    page.select_option("#scope-trig-source", "q_des_rad")
    page.select_option("#scope-trig-cond", "setpoint")
    page.fill("#scope-trig-level", "0.000001")
    page.fill("#scope-trig-pre", "25")
    page.fill("#scope-trig-len", "0.4")
    page.select_option("#scope-trig-mode", "single")
    page.click("#scope-arm")
    wait_until(lambda: server.get("/api/scope/status")["state"] == "armed", timeout_s=WAIT_S, what="armed")
    armed = server.get("/api/scope/status")["armed_seq"]
    ok(server.http.put("/api/reference", json={"kind": "position", "reference": {"type": "step", "amplitude": 0.1,
                                                                                 "t0_s": 0.2}}))
    wait_js(page, f"{SCOPE}.source.startsWith('capture:') && {SCOPE}.meta && {SCOPE}.meta.trigger")
    trig = scope(page)["meta"]["trigger"]
    # drawn from the status's long-poll answer itself (it brought the view): no second request
    wait_js(page, f"{SCOPE}.metrics.shown.length > 0")
    drawn = page.evaluate(f"{SCOPE}.metrics.shown.at(-1)")
    assert drawn["source"] == scope(page)["source"] and drawn["answered_ms"] == drawn["seen_ms"], drawn
    data = ring(server, armed, trig["seq"] + 10, "q_des_rad")
    q = np.array(data["values"]["q_des_rad"])
    step_seq = armed + int(np.flatnonzero(np.abs(np.diff(q)) > 1e-6)[0]) + 1
    assert trig["seq"] == step_seq and trig["pre_samples"] == 200
    assert page.locator("#scope-state").inner_text().startswith("capture")
    img, boxes = shot(page, "capture")
    plot = region(img, boxes["plot"], boxes["dpr"])
    assert colour_stats(plot, ["#ff5252"], tol=0.12)["height"] > 0.8  # the trigger mark, top to bottom
    assert colour_stats(plot, TRACE_COLOURS[:2])["width"] > 0.8
    # ghost: the capture as reference, then live data under it, aligned at its start
    page.keyboard.press("g")
    wait_js(page, f"{SCOPE}.ghost !== null")
    page.select_option("#scope-align", "start")
    page.keyboard.press("l")
    wait_js(page, f"{SCOPE}.live && {SCOPE}.meta.source === 'ring' && {SCOPE}.inflight === null"  # live data drawn
                  " && document.querySelector('#scope-ghost').textContent.includes('RMS of the difference: q')")
    text = page.locator("#scope-ghost").inner_text()
    rms = float(page.locator("#scope-ghost").get_attribute("data-rms_q_true_rad"))
    assert math.isfinite(rms) and rms >= 0, text
    img, boxes = shot(page, "ghost-live")
    plot = region(img, boxes["plot"], boxes["dpr"])
    ghost = colour_stats(plot, ["#ffffff"], tol=0.3)  # the dashed ghost: the 0.4 s capture from the view's start
    assert 0.12 < ghost["width"] < 0.4 and ghost["pixels"] > 100, ghost
    page.select_option("#scope-xy-preset", "angles")
    wait_js(page, "+document.querySelector('#scope-xy-info').dataset.points > 100")
    img, boxes = shot(page, "xy")
    xy = region(img, boxes["xy"], boxes["dpr"])
    assert colour_stats(xy, ["#4fc3f7"], tol=0.25)["pixels"] > 50


READOUT = "document.querySelector('#scope-cursor-readout')"
FOCUSABLE_JS = """() => Array.from(document.querySelectorAll('#scope button, #scope select, #scope input, '
    + '#scope a[href], #scope summary, #scope [tabindex]'))
    .filter((e) => !e.disabled && e.tabIndex >= 0 && e.getClientRects().length > 0 && !e.closest('[hidden]')
        && !(e.closest('details:not([open])') && e.tagName !== 'SUMMARY'))
    .map((e) => e.id || e.getAttribute('aria-label') || e.textContent.trim().slice(0, 20))"""

FOCUSED_JS = """() => { const e = document.activeElement; if (!e || !e.closest('#scope')) return null;
    const ring = (x) => { const s = getComputedStyle(x);
        return s.outlineStyle !== 'none' && parseFloat(s.outlineWidth) >= 1; };
    const span = e.querySelector(':scope > span');
    return {name: e.id || e.getAttribute('aria-label') || e.textContent.trim().slice(0, 20),
            ring: ring(e) || (span !== null && ring(span))}; }"""


def cursor_readout(page) -> dict[str, Any]:
    """The cursor readout: its text and the times and seqs it carries."""
    loc = page.locator("#scope-cursor-readout")
    data = loc.evaluate("(e) => ({...e.dataset, text: e.textContent})")
    return data


def readout_t(text: str, cursor: str) -> tuple[float, int]:
    """(t_s, seq) the readout's text gives for ``cursor`` (A or B)."""
    m = re.search(rf"{cursor} t (\S+) s · seq (\d+)", text)
    assert m, text
    return float(m.group(1)), int(m.group(2))


def test_the_card_is_driven_by_the_keyboard_alone(server, live):
    """test that with keys only: A places cursor A and the arrows move it by exactly one sample
    period (Shift: ten), the readout showing the new time, seq and the ring's values there; N
    switches to cursor B and Δt follows; Tab visits every control of the card (the plot and
    the cursors included) in order, each with a visible focus ring; Enter and Space press the
    focused button (Space not taken by the panel's global pause of the plots); the Keys list
    names the new keys"""
    page = live
    page.keyboard.press("s")
    for _ in range(3):  # 2 s → 0.25 s: every sample drawn, several pixels apart
        page.keyboard.press("+")
    wait_js(page, f"!{SCOPE}.live && {SCOPE}.inflight === null && {SCOPE}.meta && !{SCOPE}.meta.decimated")
    page.keyboard.press("a")
    wait_js(page, f"/▸A t \\S+ s · seq \\d+ · q_true_rad/.test({READOUT}.textContent)")
    r0 = cursor_readout(page)
    t0, seq0 = readout_t(r0["text"], "A")
    assert seq0 == int(r0["seqA"]) and float(r0["tA"]) == pytest.approx(seq0 / 2000.0, abs=1e-12)
    expect = ring(server, seq0 - 20, seq0 + 20, "q_true_rad,q_des_rad")["values"]

    def value_in(text: str, name: str) -> float:
        m = re.search(rf"{name} (\S+) ", text)
        assert m, text
        return float(m.group(1))

    assert value_in(r0["text"], "q_true_rad") == pytest.approx(expect["q_true_rad"][20], rel=1e-6, abs=1e-12)
    for key, moved in (("ArrowRight", 1), ("Shift+ArrowRight", 11), ("ArrowLeft", 10), ("Shift+ArrowLeft", 0)):
        page.keyboard.press(key)
        wait_js(page, f"{READOUT}.dataset.seqA === '{seq0 + moved}'")
        r = cursor_readout(page)
        t, seq = readout_t(r["text"], "A")
        assert seq == seq0 + moved and t - t0 == pytest.approx(moved * 0.0005, abs=1e-9), (key, r["text"])
        wait_js(page, f"/seq {seq0 + moved} · q_true_rad/.test({READOUT}.textContent)")
        text = page.locator("#scope-cursor-readout").inner_text()
        assert value_in(text, "q_true_rad") == pytest.approx(expect["q_true_rad"][20 + moved], rel=1e-6, abs=1e-12)
    assert scope(page)["activeCursor"] == "a"
    page.keyboard.press("n")  # B placed (2/3 of the view) and active
    wait_js(page, f"{SCOPE}.activeCursor === 'b' && {SCOPE}.cursors.b !== null")
    seq_b = int(cursor_readout(page)["seqB"])
    page.keyboard.press("ArrowLeft")
    wait_js(page, f"{READOUT}.dataset.seqB === '{seq_b - 1}'")
    assert int(cursor_readout(page)["seqA"]) == seq0  # A stays
    wait_js(page, f"{SCOPE}.stats && {SCOPE}.stats.seq1 === {seq_b}")
    assert scope(page)["stats"]["samples"] == seq_b - seq0
    img, boxes = shot(page, "keyboard-cursors")
    plot = region(img, boxes["plot"], boxes["dpr"])
    assert colour_stats(plot, ["#ffffff"], tol=0.05)["height"] > 0.8  # the cursor lines, top to bottom
    # Tab through the card: every control, in DOM order, each with a visible focus ring
    controls = page.evaluate(FOCUSABLE_JS)
    assert {"scope-plot", "cursor A", "cursor B", "scope-pause", "scope-arm", "scope-cursor-clear"} <= set(controls)
    page.locator("#scope " + "button").first.evaluate("(e) => e.focus()")  # arriving at the card
    seen = [page.evaluate(FOCUSED_JS)]
    for _ in range(len(controls) - 1):
        page.keyboard.press("Tab")
        seen.append(page.evaluate(FOCUSED_JS))
    assert [s["name"] for s in seen] == controls
    assert all(s["ring"] for s in seen[1:]), [s for s in seen if not s["ring"]]
    # back to the clear button (Enter) and the pause button (Space)
    for target, key in (("scope-cursor-clear", "Enter"), ("scope-pause", " ")):
        for _ in range(len(controls)):
            if page.evaluate("document.activeElement.id") == target:
                break
            page.keyboard.press("Shift+Tab")
        assert page.evaluate("document.activeElement.id") == target
        page.keyboard.press(key)
    wait_js(page, f"{SCOPE}.live && {SCOPE}.cursors.a === null && {SCOPE}.cursors.b === null")
    assert page.evaluate("window.__sealab.plots.paused") is False  # Space pressed the button only
    assert page.locator("#scope-cursor-readout").inner_text().startswith("no cursors")
    # the Keys list, opened with Enter on its summary
    page.locator("#scope-keys summary").evaluate("(e) => e.focus()")
    page.keyboard.press("Enter")
    keys = page.locator("#scope-keys dl").inner_text()
    assert "switch the active cursor" in keys and "one sample" in keys and "Tab" in keys, keys
    page.keyboard.press("Enter")


def test_a_live_card_out_of_sight_fetches_no_view_and_is_live_again_in_sight(server, live):
    """test that a live card scrolled out of sight asks the server for no view for 1 s of loop
    time (the ring's seq as the clock) and, scrolled back, fetches and draws views again"""
    page = live
    try:
        page.locator("#recordings").scroll_into_view_if_needed()
        wait_js(page, f"!{SCOPE}.onScreen && !{SCOPE}.inflight")
        n = page.evaluate(f"{SCOPE}.fetches")
        seq = server.get("/api/scope/status")["newest_seq"]
        wait_until(lambda: server.get("/api/scope/status")["newest_seq"] >= seq + 2000, timeout_s=WAIT_S,
                   what="1 s of loop time")
        assert page.evaluate(f"{SCOPE}.fetches") == n, scope(page)
        assert page.evaluate(f"{SCOPE}.live"), scope(page)  # still live: only not fetching
    finally:
        page.locator("#scope").scroll_into_view_if_needed()
    wait_js(page, f"{SCOPE}.onScreen && {SCOPE}.fetches > {n} + 1")


def test_a_hidden_card_asks_nothing_ignores_its_keys_and_is_remembered_until_shown(server):
    """test that "Hide" leaves the card's header and a message, the page asks no view (no
    ``/api/scope/range`` request, XY included) for 1 s of loop time and the card's keys do
    nothing; a reload keeps it hidden (``?scope=1`` shows it for that page only); "Show"
    brings it back live, fetching again"""
    seq = lambda: server.get("/api/scope/status")["newest_seq"]  # noqa: E731 - the ring's seq as the clock

    def none_asked_for_1s(asked: list[str]) -> None:
        del asked[:]
        s0 = seq()
        wait_until(lambda: seq() >= s0 + 2000, timeout_s=WAIT_S, what="1 s of loop time")
        assert asked == [], asked

    with chromium() as ctx:
        pg = ctx.new_page()
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        asked: list[str] = []
        pg.on("request", lambda r: asked.append(r.url) if "/api/scope/range" in r.url else None)
        plain = server.url + "?viser=0&rate=10"  # no scope= : the page's stored choice decides
        pg.goto(plain)
        wait_js(pg, f"window.__sealab !== undefined && {SCOPE}.ready && {SCOPE}.fetches > 2")
        assert pg.locator("#scope-toggle").inner_text() == "Hide"
        pg.click("#scope-toggle")
        assert pg.locator("#scope-body").is_hidden() and pg.locator("#scope-hidden-msg").is_visible()
        assert pg.locator("#scope-toggle").inner_text() == "Show"
        assert pg.locator("#scope-toggle").get_attribute("aria-pressed") == "false"
        wait_js(pg, f"!{SCOPE}.inflight")
        none_asked_for_1s(asked)
        pg.keyboard.press("s")  # the card's pause key: off while hidden
        assert pg.evaluate(f"{SCOPE}.live"), scope(pg)
        pg.reload()
        wait_js(pg, f"window.__sealab !== undefined && {SCOPE}.ready")
        assert pg.evaluate(f"{SCOPE}.hidden") and pg.locator("#scope-body").is_hidden()
        assert pg.evaluate(f"{SCOPE}.fetches") == 0, scope(pg)
        none_asked_for_1s(asked)
        pg.goto(server.url + "?" + WITH_SCOPE)  # ?scope=1: shown, for this page only
        wait_js(pg, f"{SCOPE}.ready && {SCOPE}.fetches > 2")
        pg.goto(plain)
        wait_js(pg, f"window.__sealab !== undefined && {SCOPE}.ready")
        assert pg.evaluate(f"{SCOPE}.hidden"), scope(pg)
        pg.click("#scope-toggle")
        assert pg.locator("#scope-body").is_visible() and pg.locator("#scope-hidden-msg").is_hidden()
        wait_js(pg, f"{SCOPE}.live && {SCOPE}.fetches > 2")
        assert any("/api/scope/range" in u for u in asked)
        pg.reload()  # "Show" remembered
        wait_js(pg, f"window.__sealab !== undefined && {SCOPE}.ready && {SCOPE}.fetches > 2")
        assert not errors, errors
