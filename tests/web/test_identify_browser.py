"""The identification card of the panel in Chromium, on a real ``sealab serve`` (simulator): a
short chirp run from the card (the progress bar advancing), the Bode plots drawn (checked by
what the screenshot shows: the measured and the model's curves across each plot, the
resonance marked), the fit table equal to the REST API's answer, "Use as nominal" (cancel
changes nothing; confirmed, ``GET /api/nominal`` holds the fit), bad settings refused at
their field with nothing started, and a profile saved, loaded and deleted from the card.

One server and one page for the module (browser tests are expensive); the identification is
run once (module fixture ``identified``).  Screenshots: sealab-identify-*.png in the system's temporary folder.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

from server.testing.browser import chromium_missing, plot_contents, sealab_server, warm_up
from server.testing.waiting import wait_until
from tests.state_helpers import ok
from tests.web.panel_helpers import panel_page
from tests.web.panel_helpers import wait_js as panel_wait

#: (one worker runs the module: its server, page and runs are made once)
pytestmark = [pytest.mark.xdist_group("identify-browser"), pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(chromium_missing() is not None, reason=chromium_missing() or "")]

WAIT_S = 40.0
SHOTS = Path(tempfile.gettempdir())
CARD = "window.__sealab.identify"
MEASURED, MODEL, RESONANCE, BANDWIDTH = "#4fc3f7", "#ffb74d", "#e57373", "#ba68c8"  #: identify.js COLORS
PAPER = {"J_m": 8.8e-4, "J_l": 1.6e-3, "k": 56.0}  #: the paper's nominal model
NOMINAL_KEYS = ("J_m", "J_l", "k", "b_m", "b_l")
#: a short chirp: the test checks behaviour, not accuracy
SHORT = {"#ident-duration_s": "4", "#ident-f0_hz": "2", "#ident-amplitude": "0.6", "#ident-validation_s": "1.5"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("identify-serve")
    mp = pytest.MonkeyPatch()
    mp.setenv("SEALAB_PROFILES", str(base / "profiles"))  # inherited by `sealab serve`
    try:
        with sealab_server(log_dir=base) as srv:
            warm_up(srv.http)
            yield srv
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def page(server):
    # ?rate=10: fewer stream frames (less CPU on a shared machine)
    with panel_page(server.url + "?viser=0&rate=10", f"window.__sealab !== undefined && {CARD}.previews > 0",
                    "#identify", WAIT_S) as pg:
        yield pg


def wait_js(page, cond: str) -> None:
    panel_wait(page, cond, WAIT_S, f"{CARD}.summary()")


def fill(page, values: dict[str, str]) -> None:
    """Set form fields and wait for the preview of the new settings."""
    n = page.evaluate(f"{CARD}.previews")
    for sel, v in values.items():
        page.fill(sel, v)
    wait_js(page, f"{CARD}.previews > {n}")


@pytest.fixture(scope="module")
def identified(server, page) -> dict[str, Any]:
    """A short identification run from the card; what the progress bar showed meanwhile."""
    ok(server.http.put("/api/nominal", json={"model": PAPER}))
    fill(page, SHORT)
    page.uncheck("#ident-record")  # (the recording path is tests/server/api/test_identify_api.py's)
    page.click("#ident-run")
    seen: list[tuple[str, float, str]] = []
    end = time.monotonic() + WAIT_S + 20
    while time.monotonic() < end:
        state = page.evaluate("""() => { const b = document.querySelector('#ident-progress-box');
            return [b.dataset.state || '', +document.querySelector('#ident-progress').value,
                    document.querySelector('#ident-progress-text').textContent]; }""")
        seen.append(tuple(state))
        if state[0] in ("done", "failed"):
            break
        time.sleep(0.1)
    if seen[-1][0] != "done":  # what the server says of the run
        run = page.evaluate(f"{CARD}.run && {CARD}.run.id")
        raise AssertionError(f"{seen[-8:]}; the run: {server.http.get(f'/api/identify/{run}').text[:2000]}")
    wait_js(page, f"{CARD}.summary().lines > 0")
    run_id = page.evaluate(f"{CARD}.run.id")
    return {"seen": seen, "run": ok(server.http.get(f"/api/identify/{run_id}")),
            "frf": ok(server.http.get(f"/api/identify/{run_id}/frf"))}


def shot(page, name: str, colours: tuple[str, ...] = (MEASURED, MODEL, RESONANCE)) -> dict[str, Any]:
    """A screenshot of the viewport and what each Bode plot's area shows, by colour."""
    page.locator("#identify").scroll_into_view_if_needed()
    page.wait_for_timeout(150)  # a frame for the plots' resize
    path = SHOTS / f"sealab-identify-{name}.png"
    page.screenshot(path=str(path))
    boxes = page.evaluate("""() => Object.fromEntries(['mag', 'phase', 'coh'].map((k) => {
        const r = document.querySelector(`#ident-${k} .u-over`).getBoundingClientRect();
        return [k, [r.x, r.y, r.width, r.height]]; }))""")
    areas = [{"id": f"{k}:{c}", "box": box, "colours": [c]} for k, box in boxes.items()
             for c in colours]
    return plot_contents(path, areas, page.viewport_size["width"])


def test_a_short_identification_from_the_card_shows_progress_bode_plots_and_the_apis_fit(server, page, identified):
    """test that the run started from the card moves its progress bar up (the experiment's share),
    draws the Bode plots (measured and model curves across magnitude and phase, coherence, the
    resonance marked) and fills the fit table with the REST API's values and intervals"""
    seen = identified["seen"]
    running = [p for s, p, _ in seen if s == "running"]
    moving = sorted(set(running) - {0.0})
    assert running == sorted(running) and len(moving) >= 2 and 0 < moving[0] < moving[-1] <= 1, seen
    assert any(text.startswith("safe start:") for _, _, text in seen), seen  # the start phase shown first
    assert any("% of" in text for s, _, text in seen if s == "running"), seen
    shown = shot(page, "bode")
    for k in ("mag", "phase"):
        for c in (MEASURED, MODEL):
            tr = shown[f"{k}:{c}"]["traces"]
            assert tr["width"] > 0.85 and tr["pixels"] > 150, (k, c, tr)
        assert shown[f"{k}:{RESONANCE}"]["traces"]["height"] > 0.8, shown[f"{k}:{RESONANCE}"]  # the mark
    coh = shown[f"coh:{MEASURED}"]
    assert coh["traces"]["width"] > 0.85 and coh["std"] > 0.02, coh
    assert shown[f"coh:{MODEL}"]["traces"]["pixels"] < 20  # no model coherence
    # the table: the API's fit, exactly (data-value) and as shown (4 digits)
    fit = identified["run"]["result"]["fit"]
    for k in ("J_m", "J_l", "k", "b_m", "b_l", "b_s"):
        row = page.locator(f"#ident-fit tr[data-param={k}]")
        cells = row.locator("td[data-value]")
        values = [float(cells.nth(i).get_attribute("data-value")) for i in range(3)]
        assert values == [fit["params"][k], *fit["ci95"][k]], (k, values, fit["params"][k], fit["ci95"][k])
        assert float(cells.nth(0).inner_text()) == pytest.approx(fit["params"][k], rel=5e-4)
    extra = page.locator("#ident-fit-extra")
    for key, v in (("resonance_hz", fit["resonance_hz"]), ("antiresonance_hz", fit["antiresonance_hz"]),
                   ("vaf_theta", fit["vaf"]["theta"]), ("vaf_q", fit["vaf"]["q"])):
        assert float(extra.locator(f"dd[data-key={key}]").get_attribute("data-value")) == v
    n_lines = len(identified["frf"]["frfs"]["theta"]["f_hz"])
    assert page.locator("#ident-bode-info").get_attribute("data-lines") == str(n_lines)
    # every response of the API can be shown
    options = page.locator("#ident-response option").evaluate_all("os => os.map((o) => o.value)")
    assert options == list(identified["frf"]["frfs"])


def test_use_as_nominal_asks_first_and_then_makes_the_fit_the_loops_nominal(server, page, identified):
    """test that "Use as nominal" opens a confirmation (Cancel: the nominal stays), and once
    confirmed GET /api/nominal holds the fitted J_m, J_l, k, b_m, b_l and the card says so"""
    ok(server.http.put("/api/nominal", json={"model": PAPER}))
    before = ok(server.http.get("/api/nominal"))
    assert before["k"] == PAPER["k"]
    page.click("#ident-use-nominal")
    wait_js(page, "document.querySelector('#ident-confirm').open")
    assert "now" in page.locator("#ident-confirm").inner_text()
    page.click("#ident-confirm-cancel")
    wait_js(page, "!document.querySelector('#ident-confirm').open")
    assert ok(server.http.get("/api/nominal")) == before
    page.click("#ident-use-nominal")
    wait_js(page, "document.querySelector('#ident-confirm').open")
    shot(page, "confirm")
    page.click("#ident-confirm-ok")
    wait_js(page, "document.querySelector('#ident-result').dataset.applied === 'true'")
    params = identified["run"]["result"]["fit"]["params"]
    now = ok(server.http.get("/api/nominal"))
    assert now == pytest.approx({k: params[k] for k in NOMINAL_KEYS}, rel=1e-12)
    assert "nominal now" in page.locator("#ident-result").inner_text()
    ok(server.http.put("/api/nominal", json={"model": PAPER}))


def test_bad_settings_are_refused_at_their_field_and_nothing_starts(server, page):
    """test that an amplitude beyond the torque limit and f1 at the loop's Nyquist frequency show
    their message next to their field (preview and run alike) and no identification starts"""
    runs = len(ok(server.http.get("/api/identify")))
    fill(page, {"#ident-amplitude": "9"})
    wait_js(page, "document.querySelector('#ident-amplitude-error').textContent.includes('torque limit')")
    assert page.locator("#ident-verdict").inner_text().startswith("refused")
    page.click("#ident-run")
    wait_js(page, "!document.querySelector('#ident-run').disabled")
    assert "torque limit" in page.locator("#ident-amplitude-error").inner_text()
    fill(page, {"#ident-amplitude": "0.6", "#ident-f1_hz": "1000"})
    wait_js(page, "document.querySelector('#ident-f1_hz-error').textContent.includes('Nyquist')")
    assert page.locator("#ident-amplitude-error").inner_text() == ""
    shot(page, "refused")
    page.click("#ident-run")
    wait_js(page, "!document.querySelector('#ident-run').disabled")
    assert "Nyquist" in page.locator("#ident-f1_hz-error").inner_text()
    assert len(ok(server.http.get("/api/identify"))) == runs
    fill(page, {"#ident-f1_hz": "200"})
    wait_js(page, "document.querySelector('#ident-f1_hz-error').textContent === ''")


def test_a_profile_is_saved_loaded_and_deleted_from_the_card(server, page, identified):
    """test that "Save as profile" writes a model profile holding the fit (listed in the card and
    by the API), "load" (confirmed) makes it the nominal, "delete" (confirmed) removes it"""
    params = identified["run"]["result"]["fit"]["params"]
    page.fill("#ident-profile-name", "bad name!")
    page.click("#ident-save-profile")
    wait_js(page, "document.querySelector('#ident-profile-name-error').textContent !== ''")
    assert ok(server.http.get("/api/profiles")) == []
    page.fill("#ident-profile-name", "panel-sea")
    page.click("#ident-save-profile")
    wait_js(page, f"{CARD}.summary().profiles.includes('panel-sea')")
    prof = ok(server.http.get("/api/profiles/panel-sea"))
    assert prof["kind"] == "model" and prof["model"] == pytest.approx(params, rel=1e-12)
    row = page.locator("#ident-profiles tr[data-profile=panel-sea]")
    assert float(row.locator("td").nth(2).inner_text()) == pytest.approx(params["k"], rel=5e-4)
    ok(server.http.put("/api/nominal", json={"model": PAPER}))
    row.locator("button[data-action=load]").click()
    wait_js(page, "document.querySelector('#ident-confirm').open")
    page.click("#ident-confirm-ok")
    wait_until(lambda: ok(server.http.get("/api/nominal"))["k"] == pytest.approx(params["k"], rel=1e-12),
               timeout_s=WAIT_S, what="the profile as nominal", describe=lambda: server.get("/api/nominal"))
    shot(page, "profiles")
    row.locator("button[data-action=delete]").click()
    wait_js(page, "document.querySelector('#ident-confirm').open")
    page.click("#ident-confirm-ok")
    wait_js(page, f"!{CARD}.summary().profiles.includes('panel-sea')")
    assert server.http.get("/api/profiles/panel-sea").status_code == 404
    assert page.locator("#ident-profiles tr[data-profile=panel-sea]").count() == 0
    ok(server.http.put("/api/nominal", json={"model": PAPER}))


def test_a_position_reference_identification_shows_its_closed_loop_and_why_there_is_no_fit(server, page, identified):
    """test that choosing the position reference switches the amplitude and f1 to a runnable
    excitation (0.02 rad to 20 Hz: 0.5 rad to 200 Hz is refused), and its run from the card shows
    the closed loop q_des → q (measured curve, coherence, the −3 dB bandwidth marked, no model
    curve), the reason there is no two-mass fit, and "Use as nominal" disabled with that reason"""
    fill(page, {"#ident-amplitude": "0.5", "#ident-f1_hz": "200"})  # the torque point's defaults
    page.select_option("#ident-injection", "position")
    try:
        assert page.input_value("#ident-amplitude") == "0.02" and page.input_value("#ident-f1_hz") == "20"
        assert page.locator("#ident-amplitude-unit").inner_text() == "rad"
        fill(page, {k: v for k, v in SHORT.items() if k != "#ident-amplitude"})
        wait_js(page, f"{CARD}.preview && {CARD}.preview.ok && {CARD}.preview.injection === 'position'")
        before = page.evaluate(f"{CARD}.run.id")
        page.click("#ident-run")
        wait_js(page, f"{CARD}.run.id !== {before!r} && {CARD}.summary().shown === {CARD}.run.id")
        summary = page.evaluate(f"{CARD}.summary()")
        assert summary["response"] == "position" and not summary["fit"] and summary["nominalDisabled"], summary
        run = ok(server.http.get(f"/api/identify/{summary['run']['id']}"))
        reason = run["result"]["fit_reason"]
        assert reason and page.locator("#ident-fit-reason").inner_text() == f"no two-mass fit: {reason}"
        assert reason in page.locator("#ident-no-fit").inner_text()
        assert reason in page.locator("#ident-use-nominal").get_attribute("title")
        bw = run["result"]["bandwidths_hz"]["position"]
        shown = page.locator("#ident-fit-extra dd[data-key=bandwidth_position]")
        assert float(shown.get_attribute("data-value")) == bw
        page.locator("#ident-fit").scroll_into_view_if_needed()
        plots = shot(page, "position", (MEASURED, MODEL, BANDWIDTH))
        for k in ("mag", "phase"):
            assert plots[f"{k}:{MEASURED}"]["traces"]["width"] > 0.85, plots[f"{k}:{MEASURED}"]
            assert plots[f"{k}:{MODEL}"]["traces"]["pixels"] < 20  # a closed loop: no model curve
            assert plots[f"{k}:{BANDWIDTH}"]["traces"]["height"] > 0.8, plots[f"{k}:{BANDWIDTH}"]  # the mark
        assert plots[f"coh:{MEASURED}"]["traces"]["width"] > 0.85
    finally:
        page.select_option("#ident-injection", "torque")
        fill(page, SHORT)
        page.evaluate(f"(run) => {CARD}.follow(run)", identified["run"])  # the torque run again
        wait_js(page, f"{CARD}.summary().shown === {identified['run']['id']!r} && !{CARD}.summary().nominalDisabled")
