"""Browser tests of the panel (web/): a real ``sealab serve`` driven through Debian's chromium.

Each test checks an effect inside the loop through the REST API, not only in the page.
Skipped (with the reason) when /usr/bin/chromium or playwright is missing.
"""

from __future__ import annotations

import shutil
import time

import pytest

from tests.browser_helpers import REPO, chromium, chromium_missing, sealab_server, wait_until

pytestmark = pytest.mark.skipif(chromium_missing() is not None, reason=chromium_missing() or "")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with sealab_server(log_dir=tmp_path_factory.mktemp("serve")) as srv:
        yield srv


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
        page.goto(server.url + "?viser=0")
        page.wait_for_function("window.__sealab !== undefined", timeout=15000)
        yield page


def diag(page) -> str:
    """What the page says (toasts, field errors) for an assertion message."""
    return page.evaluate("""() => ({toasts: document.querySelector('#toasts').innerText,
        errors: [...document.querySelectorAll('.field-error')].map(e => e.innerText).filter(Boolean)})""")


def summary(page):
    return page.evaluate("window.__sealab.summary()")


def test_panel_loads_and_plots_advance(server, panel):
    """test that the panel loads, a preset runs from the picker, and every plot's data advances."""
    page = panel
    wait_until(lambda: page.locator("#preset-select option").count() > 1, what="presets listed")
    page.select_option("#preset-select", "fig4b")
    page.click("#preset-run")
    wait_until(lambda: (server.get("/api/status").get("preset") or {}).get("name") == "fig4b"
               if isinstance(server.get("/api/status").get("preset"), dict)
               else server.get("/api/status").get("preset") == "fig4b", what="preset fig4b running")
    page.wait_for_selector("#health[data-state=ok]", timeout=10000)
    first = wait_until(lambda: (s := summary(page)) and all(p["points"] > 10 for p in s["plots"].values()) and s,
                       timeout_s=15, what="plots drawn")
    time.sleep(1.0)
    second = summary(page)
    for pid, p in second["plots"].items():
        assert p["lastT"] > first["plots"][pid]["lastT"] + 0.3, f"plot {pid} did not advance"
        assert p["points"] > 10
    assert second["stream"]["frames"] > first["stream"]["frames"]
    assert page.locator(".plot").count() == 6
    assert page.locator("#mode-switch [data-mode=position][aria-pressed=true]").count() == 1
    assert page.errors == []


def test_slider_changes_gain_in_loop(server, panel):
    """test that moving a gain slider and applying it changes the loop's parameter, and that
    an out-of-range typed value shows the server's field error next to the field."""
    page = panel
    name = "observer.g_dob_rad_s"
    slider = page.locator(f'.gain[data-name="{name}"] input[type=range]')
    slider.fill("800")
    assert page.locator(f'.gain[data-name="{name}"].dirty').count() == 1
    assert page.input_value(f'.gain[data-name="{name}"] input[type=number]') == "800"
    page.click("#gains-apply")
    wait_until(lambda: server.get("/api/params")["values"][name] == 800, what=f"{name} = 800 in the loop")
    wait_until(lambda: page.locator(f'.gain[data-name="{name}"].dirty').count() == 0, what="field clean")
    # a typed value beyond the limit: 422, the field says why, the loop keeps 800
    num = page.locator(f'.gain[data-name="{name}"] input[type=number]')
    num.fill("5000")
    num.press("Enter")
    err = page.locator(f'.field-error[data-field="{name}"]')
    err.wait_for(state="visible", timeout=5000)
    assert "2000" in err.inner_text()
    assert server.get("/api/params")["values"][name] == 800
    num.press("Escape")  # revert the field
    assert page.input_value(f'.gain[data-name="{name}"] input[type=number]') == "800"


def test_reference_edit_applies(server, panel):
    """test that a reference edited in the panel is previewed, then applied to the loop."""
    page = panel
    page.select_option("#ref-kind", "position")
    page.click('#reference .seg-btn[data-type=constant]')
    page.fill("#ref-value", "0.25")
    page.wait_for_function("!document.querySelector('#ref-apply').disabled", timeout=10000)
    assert "rad/s" in page.inner_text("#ref-peak-velocity")
    assert "N·m" in page.inner_text("#ref-peak-torque")
    v0 = server.get("/api/status")["cmd_version"]
    page.click("#ref-apply")
    try:
        wait_until(lambda: server.get("/api/status")["cmd_version"] > v0, what="reference command applied")
    except AssertionError as exc:
        raise AssertionError(f"{exc}; page: {diag(page)}") from None
    wait_until(lambda: abs(server.get("/api/state")["q_des_rad"] - 0.25) < 1e-3, timeout_s=10,
               what="q_des_rad = 0.25 rad in the loop")


def test_waypoints_are_edited_on_the_chart(server, panel):
    """test that waypoints are added, dragged and deleted with the mouse, and the preview follows."""
    page = panel
    page.click('#reference .seg-btn[data-type=waypoints]')
    page.wait_for_function("!document.querySelector('#ref-apply').disabled", timeout=10000)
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
    page.wait_for_function("!document.querySelector('#ref-apply').disabled", timeout=10000)
    pts = page.evaluate("window.__sealab.reference.points")
    prev = page.evaluate("window.__sealab.reference.preview")
    assert max(prev["t_s"]) >= pts[-1][0]  # the preview covers every waypoint


def test_viser_view_connects(server, panel):
    """test that the embedded 3D view loads viser's client and opens its websocket."""
    page = panel
    assert page.locator("#viser[data-state=hidden]").count() == 1
    page.click("#viser-toggle")
    page.wait_for_selector("#viser[data-state=loaded]", timeout=20000)
    frame = wait_until(lambda: next((f for f in page.frames if "/viser/" in f.url), None), what="viser frame")
    wait_until(lambda: frame.title() == "Viser", what="viser client page")
    frame.wait_for_function("document.querySelector('#root') && document.querySelector('#root').children.length > 0",
                            timeout=20000)
    wait_until(lambda: [u for u in page.sockets if "/ws/stream" not in u], timeout_s=20,
               what="the viser client's websocket")


def test_panel_screenshot(server, panel, tmp_path_factory):
    """test that the panel renders a screenshot (saved under the tmp dir and recordings/panel.png)."""
    page = panel
    page.wait_for_timeout(500)
    path = tmp_path_factory.mktemp("screens") / "panel.png"
    page.screenshot(path=str(path))
    assert path.stat().st_size > 20_000
    dest = REPO / "recordings" / "panel.png"
    dest.parent.mkdir(exist_ok=True)
    shutil.copyfile(path, dest)
    page.click("#viser-toggle")  # hide the 3D view again (CPU)
    page.wait_for_selector("#viser[data-state=hidden]", timeout=5000)


def test_emergency_stop_stops(server, panel):
    """test that the STOP button latches ESTOP (shown in the panel), zeroes the torque, and
    that the fault can be cleared from the panel; Esc stops too."""
    page = panel
    page.click("#estop")
    page.wait_for_selector("#fault-banner:not([hidden])", timeout=5000)
    assert "ESTOP" in page.inner_text("#fault-names")
    st = server.get("/api/status")
    assert st["fault"]["bits"] and "ESTOP" in st["fault"]["names"]
    time.sleep(0.05)
    state = server.get("/api/state")
    assert state["tau_m_applied_Nm"] == 0.0
    assert state["fault"] != 0 and state["mode"] == 0
    page.click("#fault-clear")
    wait_until(lambda: server.get("/api/status")["fault"]["bits"] == 0, what="fault cleared")
    page.wait_for_selector("#fault-banner[hidden]", state="attached", timeout=5000)
    # the keyboard: Esc outside a text field is the emergency stop
    page.locator("body").click(position={"x": 5, "y": 990})
    page.keyboard.press("Escape")
    wait_until(lambda: "ESTOP" in server.get("/api/status")["fault"]["names"], what="ESTOP by Esc")
    page.click("#fault-clear")
    wait_until(lambda: server.get("/api/status")["fault"]["bits"] == 0, what="fault cleared again")
    assert page.errors == []


def test_second_panel_takes_control(server, panel):
    """test that a second panel is refused while the first holds control, says so, and can
    take control explicitly (the server's control lease)."""
    first = panel
    # the fig4b preset's random torque may still be acting on the free (idle) link and have
    # spun it beyond the position limits: remove it and put the link back
    server.http.delete("/api/sim/disturbances").raise_for_status()
    server.post("/api/sim/reset", {"q0_rad": 0.0})
    first.click("#mode-switch [data-mode=idle]")  # the first panel acts: it holds the lease
    wait_until(lambda: server.get("/api/status")["mode"] == "idle", what="mode idle")
    second = first.context.new_page()
    try:
        second.toasts = []
        second.on("console", lambda m: second.toasts.append(m.text) if "toast" in m.text else None)
        second.goto(server.url + "?viser=0")
        second.wait_for_function("window.__sealab !== undefined", timeout=15000)
        second.evaluate("""() => new MutationObserver((ms) => ms.forEach((m) => m.addedNodes.forEach((n) =>
            console.log('toast: ' + n.textContent)))).observe(document.querySelector('#toasts'), {childList: true})""")
        second.wait_for_selector("#h-control[data-state=other]", timeout=10000)
        second.click("#mode-switch [data-mode=position]")
        second.wait_for_selector("#take-control:not([hidden])", timeout=5000)
        assert server.get("/api/status")["mode"] == "idle"  # refused
        second.click("#take-control")
        second.wait_for_selector("#h-control[data-state=you]", timeout=5000)
        second.click("#mode-switch [data-mode=position]")
        wait_until(lambda: server.get("/api/status")["mode"] == "position",
                   what=lambda: (f"mode position from panel 2 ({diag(second)}; toasts seen {second.toasts}; "
                                 f"control {server.get('/api/control')}; status {server.get('/api/status')})"))
    finally:
        second.close()  # its stream closes: the lease is released
    first.wait_for_selector("#h-control:not([data-state=other])", timeout=10000)


def test_panel_with_token(panel, tmp_path_factory):
    """test that a panel opened as http://host/?token=... (a token-protected server) streams
    and acts with the token."""
    with sealab_server("--token", "sealab-test-token", "--no-viser", auth_token="sealab-test-token",
                       log_dir=tmp_path_factory.mktemp("serve-token")) as srv:
        assert srv.http.get("/api/status", headers={"Authorization": ""}).status_code == 401
        page = panel.context.new_page()  # one playwright per process: a new tab of the same browser
        try:
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(srv.url + "?token=sealab-test-token")
            page.wait_for_selector("#h-stream[data-state=open]", timeout=15000)
            page.wait_for_selector("#health[data-state=ok]", timeout=10000)
            page.click("#mode-switch [data-mode=position]")
            wait_until(lambda: srv.get("/api/status")["mode"] == "position", what="mode set with the token")
            page.wait_for_selector("#viser[data-state=missing]", timeout=10000)  # --no-viser: placeholder
            assert errors == []
        finally:
            page.close()


def test_recording_and_experiment_from_the_panel(server, panel):
    """test that Record/Stop in the panel makes a listed recording and Run executes a preset whose metrics appear."""
    page = panel
    if server.get("/api/status")["fault"]["bits"]:  # not this test's subject: start clean
        server.post("/api/fault/clear")
    page.fill("#recordings input[aria-label='recording name']", "panel rec")
    page.click("#rec-toggle")
    wait_until(lambda: server.get("/api/recordings")["active"] == "panel_rec.mcap", what="recording started")
    time.sleep(1.0)
    page.click("#rec-toggle")
    wait_until(lambda: server.get("/api/recordings")["active"] is None, what="recording stopped")
    rec = {r["name"]: r for r in server.get("/api/recordings")["recordings"]}["panel_rec.mcap"]
    assert rec["samples"] > 1000 and rec["drops"] == 0
    wait_until(lambda: page.locator("#rec-list tr[data-name='panel_rec.mcap'] a").count() == 1,
               what="recording listed with a download link")
    page.select_option("#experiments select", "fig6a")
    page.fill("#experiments input[type='number']", "2")
    page.click("#exp-run")
    wait_until(lambda: server.get("/api/experiments") and server.get("/api/experiments")[0]["state"] == "done",
               timeout_s=60, what=lambda: f"experiment done ({server.get('/api/experiments')[:1]})")
    run = server.get("/api/experiments")[0]
    assert run["metrics"]["rms_error"] > 0
    wait_until(lambda: "done" in page.locator(f"#exp-list tr[data-id='{run['id']}']").inner_text(),
               what="experiment listed as done")
    assert not page.errors, page.errors
