"""Browser tests of the panel (web/): a real ``sealab serve`` driven through Debian's chromium.

Each test checks an effect inside the loop through the REST API, not only in the page, and
starts from a clean loop (the ``clean`` fixture: no fault, idle, enabled, no preset, no
disturbance, free motion, default weight, parameters and references, the link at rest
hanging straight down) with the panel's 3D view hidden.  Files go to the tests' tmp folders.
Skipped (with the reason) when /usr/bin/chromium or playwright is missing.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from control_core.scenario import PRESETS, apply_settings, simulate
from server.testing.browser import (
    VIEWPORT,
    chromium,
    chromium_missing,
    plot_areas,
    plot_contents,
    read_png,
    sealab_server,
    warm_up,
)
from server.testing.waiting import wait_until
from tests.state_helpers import clean_status, ok
from tests.web.panel_helpers import QUIET, HeldAnswer, changes, record_changes

#: (one worker runs the module: its server and page are made once, and one panel streams at a time)
pytestmark = [pytest.mark.xdist_group("panel-browser"), pytest.mark.browser,
              pytest.mark.skipif(chromium_missing() is not None, reason=chromium_missing() or "")]

HANG_RAD = -math.pi / 2  #: the link hanging straight down: at rest with zero torque (idle)
WAIT_S = 30.0  #: timeout of a wait for the page or the loop, s (generous: the machine may be loaded)
WAIT_MS = int(WAIT_S * 1000)  #: the same for playwright, ms
VISER_MS = 60_000  #: viser's client renders with software WebGL in headless chromium: slow, ms
PLOT_IDS = ("position", "error", "motor", "spring", "dob", "timing")  #: the panel's plots


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """``sealab serve`` for the module, with ``loop_status()``: the loop's own published
    state, read from its shared-memory segment (a reader; what the REST API does not show)."""
    from server.ipc.shm import StateSegment

    with sealab_server(log_dir=tmp_path_factory.mktemp("serve")) as srv:
        warm_up(srv.http)
        seg = StateSegment.attach(srv.shm)
        try:
            srv.loop_status = seg.read_status
            params = ok(srv.http.get("/api/params"), "initial params")["values"]
            srv.initial_params = {k: v for k, v in params.items() if v is not None}
            srv.initial_references = {k: seg.read_status()["reference"][k] for k in ("position", "force")}
            yield srv
        finally:
            seg.close()


@pytest.fixture(scope="module")
def panel(server):
    """The panel open in one page for the whole module; collects page errors and websockets.

    It starts with the 3D view hidden (?viser=0): in headless chromium viser renders with
    software WebGL on the panel's own main thread (same origin), which would slow every
    other test; test_viser_view_connects shows it."""
    with chromium() as ctx:
        page = ctx.new_page()
        page.errors = []
        page.sockets = []
        page.on("pageerror", lambda e: page.errors.append(str(e)))
        page.on("websocket", lambda ws: page.sockets.append(ws.url))
        page.goto(server.url + "?" + QUIET)
        page.wait_for_function("window.__sealab !== undefined", timeout=WAIT_MS)
        yield page


def _state(server) -> dict[str, Any]:
    return server.get("/api/state")


@pytest.fixture
def clean(server, panel) -> dict[str, Any]:
    """The known state every test starts from (asserted): a clean loop, the link at rest
    hanging, the panel streaming with its 3D view hidden."""
    try:
        st = clean_status(server.http, q0_rad=HANG_RAD, params=server.initial_params,
                          references=server.initial_references)
        wait_until(lambda: abs(_state(server)["q_rad"] - HANG_RAD) < 1e-3 and abs(_state(server)["q_dot_rad_s"]) < 1e-3,
                   timeout_s=WAIT_S, what="the link at rest, hanging", describe=lambda: _state(server))
    except AssertionError as exc:
        raise AssertionError(f"{exc}\nsealab serve log:\n{server.log()}") from None
    if panel.locator("#viser[data-state=hidden]").count() == 0:  # a test showed the 3D view
        panel.click("#viser-toggle")
        panel.wait_for_selector("#viser[data-state=hidden]", timeout=WAIT_MS)
    panel.wait_for_selector("#h-stream[data-state=open]", timeout=WAIT_MS)
    return st


#: the reference editor shows the preview of what it holds and Apply is enabled (an Apply
#: enabled by the answer to an older edit's preview would only re-request the preview)
PREVIEW_CURRENT = """() => { const r = window.__sealab.reference;
    return !document.querySelector('#ref-apply').disabled && r.previewKey ===
        JSON.stringify({kind: r.kind, reference: r.reference(), duration_s: r.previewDuration()}); }"""


def diag(page) -> str:
    """What the page says (toasts, field errors) for an assertion message."""
    return page.evaluate("""() => ({toasts: document.querySelector('#toasts').innerText,
        errors: [...document.querySelectorAll('.field-error')].map(e => e.innerText).filter(Boolean)})""")


def summary(page):
    return page.evaluate("window.__sealab.summary()")


def test_panel_loads_and_plots_advance(server, panel, clean):
    """test that the panel loads, a preset runs from the picker, and every plot's data advances."""
    page = panel
    wait_until(lambda: page.locator("#preset-select option").count() > 1, timeout_s=WAIT_S, what="presets listed")
    page.select_option("#preset-select", "fig4b")
    page.click("#preset-run")
    wait_until(lambda: (server.get("/api/status")["preset"] or {}).get("name") == "fig4b", timeout_s=WAIT_S,
               what="preset fig4b running", describe=lambda: (server.get("/api/status"), diag(page)))
    page.wait_for_selector("#health[data-state=ok]", timeout=WAIT_MS)
    first = wait_until(lambda: (s := summary(page)) and all(p["points"] > 10 for p in s["plots"].values()) and s,
                       timeout_s=WAIT_S, what="plots drawn", describe=lambda: summary(page))
    # every plot's newest drawn time moves on by 0.3 s (loop time) and more frames arrive
    second = wait_until(lambda: (s := summary(page))
                        and all(p["lastT"] > first["plots"][k]["lastT"] + 0.3 for k, p in s["plots"].items())
                        and s["stream"]["frames"] > first["stream"]["frames"] and s,
                        timeout_s=WAIT_S, what="every plot advanced by 0.3 s", describe=lambda: (first, summary(page)))
    assert set(second["plots"]) == set(PLOT_IDS)
    assert all(p["points"] > 10 for p in second["plots"].values())
    assert page.locator(".plot").count() == 6
    assert page.locator("#mode-switch [data-mode=position][aria-pressed=true]").count() == 1
    assert server.get("/api/status")["mode"] == "position"
    assert page.errors == []


def test_slider_changes_gain_in_loop(server, panel, clean):
    """test that moving a gain slider and applying it changes the loop's parameter, and that
    an out-of-range typed value shows the server's field error next to the field."""
    page = panel
    name = "observer.g_dob_rad_s"
    assert server.get("/api/params")["values"][name] != 800
    slider = page.locator(f'.gain[data-name="{name}"] input[type=range]')
    slider.fill("800")
    assert page.locator(f'.gain[data-name="{name}"].dirty').count() == 1
    assert page.input_value(f'.gain[data-name="{name}"] input[type=number]') == "800"
    page.click("#gains-apply")
    wait_until(lambda: server.get("/api/params")["values"][name] == 800, timeout_s=WAIT_S,
               what=f"{name} = 800 in the loop", describe=lambda: diag(page))
    wait_until(lambda: page.locator(f'.gain[data-name="{name}"].dirty').count() == 0, timeout_s=WAIT_S,
               what="field clean")
    # a typed value beyond the limit: 422, the field says why, the loop keeps 800
    num = page.locator(f'.gain[data-name="{name}"] input[type=number]')
    num.fill("5000")
    num.press("Enter")
    err = page.locator(f'.field-error[data-field="{name}"]')
    err.wait_for(state="visible", timeout=WAIT_MS)
    assert "2000" in err.inner_text()
    assert server.get("/api/params")["values"][name] == 800
    num.press("Escape")  # revert the field
    assert page.input_value(f'.gain[data-name="{name}"] input[type=number]') == "800"


def test_reference_edit_applies(server, panel, clean):
    """test that a reference edited in the panel is previewed, then applied to the loop."""
    page = panel
    page.select_option("#ref-kind", "position")
    page.click('#reference .seg-btn[data-type=constant]')
    page.fill("#ref-value", "0.25")
    page.wait_for_function(PREVIEW_CURRENT, timeout=WAIT_MS)
    assert page.evaluate("JSON.parse(window.__sealab.reference.previewKey).reference") == {
        "type": "constant", "value": 0.25}
    assert "rad/s" in page.inner_text("#ref-peak-velocity")
    assert "N·m" in page.inner_text("#ref-peak-torque")
    v0 = server.get("/api/status")["cmd_version"]
    page.click("#ref-apply")
    wait_until(lambda: server.get("/api/status")["cmd_version"] > v0, timeout_s=WAIT_S,
               what="reference command applied", describe=lambda: diag(page))
    assert server.loop_status()["reference"]["position"] == {"type": "constant", "value": 0.25}
    # idle: q_des follows q; in position control it is the applied reference
    ok(server.http.put("/api/mode", json={"mode": "position"}), "position mode")
    wait_until(lambda: abs(_state(server)["q_des_rad"] - 0.25) < 1e-3, timeout_s=WAIT_S,
               what="q_des_rad = 0.25 rad in the loop", describe=lambda: _state(server))


def test_waypoints_are_edited_on_the_chart(server, panel, clean):
    """test that waypoints are added, dragged and deleted with the mouse, and the preview follows."""
    page = panel
    page.click('#reference .seg-btn[data-type=waypoints]')
    page.wait_for_function(PREVIEW_CURRENT, timeout=WAIT_MS)
    n0 = page.evaluate("window.__sealab.reference.points.length")
    box = page.locator("#reference .ref-chart .u-over").bounding_box()
    # add: click on an empty spot (upper right of the plotting area)
    page.mouse.click(box["x"] + box["width"] * 0.9, box["y"] + box["height"] * 0.1)
    assert page.evaluate("window.__sealab.reference.points.length") == n0 + 1
    # drag point 1 upwards
    x, y = page.evaluate("""(() => { const r = window.__sealab.reference, p = r.points[1];
        return [r.u.valToPos(p[0], 'x'), r.u.valToPos(p[1], 'y')]; })()""")
    before = page.evaluate("window.__sealab.reference.points[1]")
    page.mouse.move(box["x"] + x, box["y"] + y)
    page.mouse.down()
    page.mouse.move(box["x"] + x + 5, box["y"] + y - 30, steps=5)
    page.mouse.up()
    after = page.evaluate("window.__sealab.reference.points[1]")
    assert after[1] > before[1] and after[0] > before[0]
    # delete it with the keyboard (it is selected)
    page.keyboard.press("Delete")
    assert page.evaluate("window.__sealab.reference.points.length") == n0
    page.wait_for_function(PREVIEW_CURRENT, timeout=WAIT_MS)
    pts = page.evaluate("window.__sealab.reference.points")
    prev = page.evaluate("window.__sealab.reference.preview")
    assert max(prev["t_s"]) >= pts[-1][0]  # the preview covers every waypoint


def test_viser_view_connects(server, panel, clean):
    """test that the panel's Show button loads viser's client in the embedded 3D view and that
    it opens its websocket.  In a browser context of its own: software WebGL may keep a page
    busy for long on a loaded machine, the page is closed (not its Hide button clicked) at the
    end, and closed as a tab of the panel's context it stopped the panel drawing for seconds
    (the next test's click then waited 30 s for a frame)."""
    with chromium() as ctx:
        page = ctx.new_page()
        sockets: list[str] = []
        page.on("websocket", lambda ws: sockets.append(ws.url))
        page.goto(server.url + "?" + QUIET)
        page.wait_for_function("window.__sealab !== undefined", timeout=WAIT_MS)
        page.wait_for_selector("#viser[data-state=hidden]", timeout=WAIT_MS)
        page.click("#viser-toggle")
        page.wait_for_selector("#viser[data-state=loaded]", timeout=VISER_MS)
        frame = wait_until(lambda: next((f for f in page.frames if "/viser/" in f.url), None), timeout_s=WAIT_S,
                           what="viser frame", describe=lambda: [f.url for f in page.frames])
        wait_until(lambda: frame.title() == "Viser", timeout_s=WAIT_S, what="viser client page")
        frame.wait_for_function("document.querySelector('#root')"
                                " && document.querySelector('#root').children.length > 0", timeout=VISER_MS)
        wait_until(lambda: [u for u in sockets if "/viser" in u], timeout_s=VISER_MS / 1000,
                   what="the viser client's websocket", describe=lambda: sockets)


_LAYOUT_JS = """() => {
  const out = {scrollWidth: document.documentElement.scrollWidth, innerWidth: window.innerWidth,
               outside: [], widths: {}};
  for (const c of document.querySelectorAll("canvas")) {
    const card = c.closest(".card");
    const r = c.getBoundingClientRect();
    if (!card || r.width === 0) continue;
    const k = card.getBoundingClientRect();
    const id = c.closest("[id]").id;
    out.widths[id] = Math.round(r.width);
    if (r.left < k.left - 1 || r.right > k.right + 1) out.outside.push([id, Math.round(r.right), Math.round(k.right)]);
  }
  // what reaches beyond the window (the outermost such elements), to say what widened the page
  const right = (e) => e.getBoundingClientRect().right;
  out.beyond = [...document.querySelectorAll("body *")]
    .filter((e) => right(e) > innerWidth + 1 && !(e.parentElement && right(e.parentElement) > innerWidth + 1))
    .slice(0, 5).map((e) => [e.tagName, e.closest("[id]")?.id, e.className, Math.round(right(e))]);
  const cards = [...document.querySelectorAll("#layout .card, #layout .plot")]
    .filter((c) => c.getBoundingClientRect().height > 0);
  out.overlapping = [];
  for (const a of cards) for (const b of cards) {
    if (a === b || a.contains(b) || b.contains(a)) continue;
    const r = a.getBoundingClientRect(), q = b.getBoundingClientRect();
    if (r.left < q.right - 1 && q.left < r.right - 1 && r.top < q.bottom - 1 && q.top < r.bottom - 1 && a.id < b.id)
      out.overlapping.push([a.id || a.className, b.id || b.className]);
  }
  return out;
}"""


@pytest.mark.parametrize("width", [VIEWPORT["width"], 1000, 700])
def test_every_layout_keeps_cards_apart_and_plots_inside_their_cards(server, panel, clean, width):
    """test that in the three-column layout and in a window narrower (two columns at 1000 px,
    one column at 700 px) no card or plot overlaps another, every plot stays inside its card
    and the page is as wide as the window, also after the plots redrew for 2 s (a card sized
    by its plot grew with it, step after step, while the plot resized to its card; the plots'
    column ran over the 3D view and the reference below it; an experiments table, and the
    closed list of keys, widened the page)."""
    page = panel
    try:
        page.set_viewport_size({"width": width, "height": 700})
        first = wait_until(lambda: (s := summary(page)) and all(p["points"] > 10 for p in s["plots"].values()) and s,
                           timeout_s=WAIT_S, what="plots drawn", describe=lambda: summary(page))
        # the plots resize to the new width in their ResizeObservers' next callbacks: the
        # layout first settles (the same widths 0.3 s apart), then it must stay so
        seen = [page.evaluate(_LAYOUT_JS)]

        def settled() -> bool:
            page.wait_for_timeout(300)
            seen.append(page.evaluate(_LAYOUT_JS))
            return seen[-1]["widths"] == seen[-2]["widths"]

        wait_until(settled, timeout_s=WAIT_S, what="the layout settled at the new width",
                   describe=lambda: [x["widths"] for x in seen[-3:]])
        before = seen[-1]
        wait_until(lambda: all(p["lastT"] > first["plots"][k]["lastT"] + 2.0
                               for k, p in summary(page)["plots"].items()),
                   timeout_s=WAIT_S, what="every plot advanced by 2 s", describe=lambda: summary(page))
        after = page.evaluate(_LAYOUT_JS)
    finally:
        page.set_viewport_size(VIEWPORT)
    for seen in (before, after):
        assert seen["scrollWidth"] <= seen["innerWidth"] and not seen["outside"] and not seen["overlapping"], (
            seen["beyond"], seen)
    assert after["widths"] == before["widths"], (before, after)
    assert page.errors == []


def test_panel_screenshot_shows_every_plot(server, panel, clean, tmp_path):
    """test that a screenshot of the panel (in tmp_path) shows every plot's area drawn: not
    blank, traces in its signals' colours over most of the width, the link angle moving."""
    page = panel
    ok(server.http.put("/api/reference", json={"kind": "position", "reference": {
        "type": "sine", "amplitude": 0.3, "frequency_hz": 1.0, "offset": HANG_RAD + 0.4}}), "sine reference")
    ok(server.http.put("/api/mode", json={"mode": "position"}), "position mode")
    # the plots at the top of the viewport (a test before may have scrolled the page to a card
    # further down: the areas are measured in the viewport the screenshot shows)
    page.evaluate("window.scrollTo(0, 0)")
    areas = plot_areas(page)
    assert {a["id"] for a in areas} == set(PLOT_IDS), areas
    path = tmp_path / "panel.png"

    def drawn() -> dict[str, Any] | None:
        page.screenshot(path=str(path))
        seen = plot_contents(path, areas, VIEWPORT["width"])
        for s in seen.values():
            if not (s["std"] > 0.03 and s["traces"]["pixels"] >= 150 and s["traces"]["width"] >= 0.5):
                return None
        if seen["position"]["traces"]["height"] < 0.3:  # the sine, not a flat line
            return None
        return seen

    seen = wait_until(drawn, timeout_s=30.0, interval_s=0.5, what="every plot drawn in the screenshot",
                      describe=lambda: plot_contents(path, areas, VIEWPORT["width"]) if path.exists() else None)
    print({pid: (round(s["std"], 3), s["traces"]) for pid, s in seen.items()})
    assert page.errors == []


def test_emergency_stop_stops(server, panel, clean):
    """test that the STOP button latches ESTOP (shown in the panel), zeroes the torque, and
    that the fault can be cleared from the panel; Esc stops too."""
    page = panel
    ok(server.http.put("/api/reference", json={"kind": "position", "reference": {"type": "constant",
                                                                              "value": HANG_RAD + 0.4}}))
    ok(server.http.put("/api/mode", json={"mode": "position"}), "position mode")
    wait_until(lambda: abs(_state(server)["tau_m_applied_Nm"]) > 0.0, timeout_s=WAIT_S,
               what="torque applied under position control", describe=lambda: _state(server))
    page.click("#estop")
    page.wait_for_selector("#fault-banner:not([hidden])", timeout=WAIT_MS)
    assert "ESTOP" in page.inner_text("#fault-names")
    st = server.get("/api/status")
    assert st["fault"]["bits"] and "ESTOP" in st["fault"]["names"] and st["mode"] == "idle"
    state = wait_until(lambda: (s := _state(server))["fault"] != 0 and s, timeout_s=WAIT_S,
                       what="a record with the fault")
    assert state["tau_m_applied_Nm"] == 0.0 and state["mode"] == 0
    page.click("#fault-clear")
    wait_until(lambda: server.get("/api/status")["fault"]["bits"] == 0, timeout_s=WAIT_S, what="fault cleared")
    page.wait_for_selector("#fault-banner[hidden]", state="attached", timeout=WAIT_MS)
    # the keyboard: Esc outside a text field is the emergency stop
    page.locator("body").click(position={"x": 5, "y": 990})
    page.keyboard.press("Escape")
    wait_until(lambda: "ESTOP" in server.get("/api/status")["fault"]["names"], timeout_s=WAIT_S, what="ESTOP by Esc")
    page.click("#fault-clear")
    wait_until(lambda: server.get("/api/status")["fault"]["bits"] == 0, timeout_s=WAIT_S, what="fault cleared again")
    assert page.errors == []


def test_second_panel_takes_control(server, panel, clean):
    """test that a second panel is refused while the first holds control, says so, and can
    take control explicitly (the server's control lease)."""
    first = panel
    first.click("#mode-switch [data-mode=idle]")  # the first panel acts: it holds the lease
    wait_until(lambda: server.get("/api/control")["holder"] is not None, timeout_s=WAIT_S,
               what="the first panel holds control", describe=lambda: server.get("/api/control"))
    second = first.context.new_page()
    try:
        second.toasts = []
        second.on("console", lambda m: second.toasts.append(m.text) if "toast" in m.text else None)
        second.goto(server.url + "?" + QUIET)
        second.wait_for_function("window.__sealab !== undefined", timeout=WAIT_MS)
        second.evaluate("""() => new MutationObserver((ms) => ms.forEach((m) => m.addedNodes.forEach((n) =>
            console.log('toast: ' + n.textContent)))).observe(document.querySelector('#toasts'), {childList: true})""")
        second.wait_for_selector("#h-control[data-state=other]", timeout=WAIT_MS)
        second.click("#mode-switch [data-mode=position]")
        second.wait_for_selector("#take-control:not([hidden])", timeout=WAIT_MS)
        assert server.get("/api/status")["mode"] == "idle"  # refused
        second.click("#take-control")
        second.wait_for_selector("#h-control[data-state=you]", timeout=WAIT_MS)
        second.click("#mode-switch [data-mode=position]")
        wait_until(lambda: server.get("/api/status")["mode"] == "position", timeout_s=WAIT_S,
                   what="mode position from panel 2",
                   describe=lambda: (f"{diag(second)}; toasts seen {second.toasts}; "
                                     f"control {server.get('/api/control')}; status {server.get('/api/status')}"))
    finally:
        second.close()  # its stream closes: the lease is released
    first.wait_for_selector("#h-control:not([data-state=other])", timeout=WAIT_MS)


def test_panel_with_token(panel, clean, tmp_path):
    """test that a panel opened as http://host/?token=... (a token-protected server) streams
    and acts with the token."""
    # the link starts hanging at rest (from the default 0 rad it swings for 5 s before position control may start)
    with sealab_server("--token", "sealab-test-token", "--no-viser", "--sim-q0-rad", repr(HANG_RAD),
                       auth_token="sealab-test-token", log_dir=tmp_path) as srv:
        assert srv.http.get("/api/status", headers={"Authorization": ""}).status_code == 401
        page = panel.context.new_page()  # one playwright per process: a new tab of the same browser
        try:
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(srv.url + "?token=sealab-test-token&rate=20")  # (not QUIET: the 3D view placeholder is checked)
            page.wait_for_selector("#h-stream[data-state=open]", timeout=WAIT_MS)
            page.wait_for_selector("#health[data-state=ok]", timeout=WAIT_MS)
            # a fresh loop: idle, no fault, the link at rest where it started (position control may start)
            st = srv.get("/api/status")
            assert st["mode"] == "idle" and st["fault"]["bits"] == 0 and st["preset"] is None, st
            wait_until(lambda: abs((s := _state(srv))["q_dot_rad_s"]) < 1e-3 and abs(s["q_rad"] - HANG_RAD) < 1e-3,
                       timeout_s=WAIT_S, what="the link at rest, hanging", describe=lambda: _state(srv))
            page.click("#mode-switch [data-mode=position]")
            wait_until(lambda: srv.get("/api/status")["mode"] == "position", timeout_s=WAIT_S,
                       what="mode set with the token", describe=lambda: srv.log())
            page.wait_for_selector("#viser[data-state=missing]", timeout=WAIT_MS)  # --no-viser: placeholder
            assert errors == []
        finally:
            page.close()


def test_recording_and_experiment_from_the_panel(server, panel, clean):
    """test that Record/Stop in the panel makes a listed recording of every sample, and Run
    executes a preset whose metrics are the simulator's for the same preset; that a list asked
    for before either press and answered after it does not show the state from before."""
    page = panel
    page.fill("#recordings input[aria-label='recording name']", "panel rec")
    held = HeldAnswer(page, "**/api/recordings")
    page.evaluate("() => { window.__sealab.lower.recordings.refresh(); }")  # (not awaited: the answer is held)
    assert held.wait()["active"] is None
    record_changes(page, "#rec-toggle", "e.textContent")
    page.click("#rec-toggle")
    wait_until(lambda: server.get("/api/recordings")["active"] == "panel_rec.mcap", timeout_s=WAIT_S,
               what="recording started", describe=lambda: diag(page))
    wait_until(lambda: "Stop" in changes(page, "#rec-toggle"), timeout_s=WAIT_S, what="the button turned to Stop",
               describe=lambda: changes(page, "#rec-toggle"))
    held.release()  # (the list from before the press)

    def recorded() -> int:
        rec = {r["name"]: r for r in server.get("/api/recordings")["recordings"]}.get("panel_rec.mcap") or {}
        return rec.get("samples") or 0

    wait_until(lambda: recorded() >= 2000, timeout_s=WAIT_S, what="1 s of samples recorded",
               describe=lambda: server.get("/api/recordings"))
    shown = changes(page, "#rec-toggle")
    assert "Record" not in shown[shown.index("Stop"):], shown  # the late list was dropped
    page.click("#rec-toggle")
    wait_until(lambda: server.get("/api/recordings")["active"] is None, timeout_s=WAIT_S, what="recording stopped")
    rec = {r["name"]: r for r in server.get("/api/recordings")["recordings"]}["panel_rec.mcap"]
    assert rec["samples"] >= 2000 and rec["drops"] == 0, rec
    row = "#rec-list tr[data-name='panel_rec.mcap']"
    wait_until(lambda: page.locator(f"{row} details.dl-menu a").count() == 3, timeout_s=WAIT_S,
               what="recording listed with its download menu (MCAP, CSV, Parquet)")
    page.click(f"{row} details.dl-menu summary")
    with page.expect_download() as dl:
        page.click(f"{row} details.dl-menu[open] a[data-format=csv]")
    with open(dl.value.path(), encoding="utf-8") as f:
        header, lines = f.readline(), sum(1 for _ in f)
    assert dl.value.suggested_filename == "panel_rec.csv" and header.startswith("seq,t_s [s],"), header
    assert lines == rec["samples"]

    page.select_option("#experiments select", "fig6a")
    page.fill("#experiments input[type='number']", "2")
    # metrics from the ring: the recording path is the Record/Stop above (an experiment's
    # recording also copies the ring's backlog, whose stop can outlast the runner's 10 s
    # under coverage on a loaded machine)
    page.uncheck("#experiments input[type='checkbox']")
    held = HeldAnswer(page, "**/api/experiments")
    page.evaluate("() => { window.__sealab.lower.experiments.refresh(); }")
    n_runs = len(held.wait())
    record_changes(page, "#exp-list", "e.rows.length")
    page.click("#exp-run")
    wait_until(lambda: n_runs + 1 in changes(page, "#exp-list"), timeout_s=WAIT_S, what="the run listed",
               describe=lambda: changes(page, "#exp-list"))
    held.release()  # (the list from before the press)
    wait_until(lambda: (runs := server.get("/api/experiments")) and runs[0]["state"] in ("done", "failed"),
               timeout_s=90.0, what="experiment finished", describe=lambda: server.get("/api/experiments")[:1])
    run = server.get("/api/experiments")[0]
    assert run["state"] == "done" and run["preset"] == "fig6a" and run["duration_s"] == 2.0 and run["drops"] == 0, (
        f"{run['state']}: {run.get('error')}; {run}\n{server.log()}")
    # the live loop runs the simulator tick by tick: the same numbers as `sealab sim fig6a`
    # with the same duration (identical to 5 digits in repeated runs; 1 % allowed)
    expected = simulate(apply_settings(PRESETS["fig6a"], {"duration_s": 2.0})).metrics()
    for k in ("rms_error", "max_error", "hf_torque_rms", "peak_torque"):
        assert run["metrics"][k] == pytest.approx(expected[k], rel=0.01), (k, run["metrics"], expected)
    assert run["metrics"]["saturated_fraction"] == expected["saturated_fraction"] == 0.0
    wait_until(lambda: "done" in page.locator(f"#exp-list tr[data-id='{run['id']}']").inner_text(), timeout_s=WAIT_S,
               what="experiment listed as done")
    listed = changes(page, "#exp-list")
    assert n_runs not in listed[listed.index(n_runs + 1):], listed  # the late list was dropped
    assert not page.errors, page.errors


def test_preset_keeping_the_state_shows_its_approach(server, panel, clean, tmp_path):
    """test that "keep state" runs a preset from where the link hangs: the health bar shows the
    approach's phase and progress while the loop brings the link to the start, then hides it
    when the experiment runs (its bar, screenshot, drawn to the progress)"""
    page = panel
    assert page.is_visible("#preset-keep-label")  # the simulator: the choice is offered
    page.check("#preset-keep")
    page.select_option("#preset-select", "fig4c")
    page.click("#preset-run")
    page.wait_for_selector("#h-phase:not([hidden])", timeout=WAIT_MS)
    seen = set()

    def phase_shown() -> Any:
        name = page.inner_text("#h-phase-name")
        seen.add(name)
        progress = float(page.eval_on_selector("#h-phase-progress", "e => e.value"))
        return ("moving to start" in name and 0.15 < progress < 1.0) and (name, progress)

    wait_until(phase_shown, timeout_s=WAIT_S, what="the approach's phase and progress shown",
               describe=lambda: (seen, server.get("/api/status")["approach"]))
    # the bar as drawn (past 15 %: a sliver hides under its rounded end): filled from
    # the left to the progress read just before and after the shot
    bar = tmp_path / "approach-progress.png"
    before = float(page.eval_on_selector("#h-phase-progress", "e => e.value"))
    page.locator("#h-phase-progress").screenshot(path=str(bar), animations="disabled")
    after = float(page.eval_on_selector("#h-phase-progress", "e => e.value"))
    img = read_png(bar)
    row = img[:, 2:-2].mean(axis=0)  # the columns' colours, the rounded ends (2 px each) left out
    filled = np.nonzero(np.abs(row - row[-1]).max(axis=1) > 0.15)[0]  # columns unlike the empty end
    drawn = (filled.max() + 1 + 2) / img.shape[1] if filled.size else 0.0
    assert filled.size and before - 0.03 <= drawn <= after + 0.03, (before, drawn, after)  # (1 px: 0.02)
    page.wait_for_selector("#h-phase[hidden][data-phase=run]", state="attached", timeout=WAIT_MS)
    assert not page.is_visible("#h-phase")
    st = server.get("/api/status")
    assert st["approach"]["phase"] == "run" and st["preset"]["name"] == "fig4c" and st["preset"]["reset"] is False
    assert st["preset"]["t0_s"] is not None and st["preset"]["approach"]["seq0"] < st["preset"]["seq0"]
    page.uncheck("#preset-keep")
    assert not page.errors, page.errors
