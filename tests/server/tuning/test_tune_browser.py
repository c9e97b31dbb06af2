"""The Tuning card in Chromium on a real `sealab serve`: a study started from the form runs
with its progress, its front is drawn and listed, a picked point previews beside the live
gains and, once confirmed, is applied to the live loop; a refused question shows at its field."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from server.testing.browser import chromium_missing, colour_stats, read_png, sealab_server
from server.testing.waiting import wait_until
from tests.web.panel_helpers import QUIET, HeldAnswer, changes, panel_page, record_changes, wait_js

pytestmark = [pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(chromium_missing() is not None, reason=str(chromium_missing()))]


def test_a_study_from_the_panel_and_its_point_applied_after_confirmation(tmp_path, monkeypatch):
    """test that the card starts a study, shows progress and the front, previews a picked
    point, applies it only after the dialog's OK (GET /api/params shows its gains), and shows a
    refused space at the space field; that a status answer older than the one shown is dropped;
    that it asks the study's status every 0.5 s while the
    study runs and every 3 s once it is done (a panel left open does not poll twice a second)"""
    monkeypatch.setenv("SEALAB_STUDIES", str(tmp_path / "studies"))
    monkeypatch.setenv("SEALAB_PROFILES", str(tmp_path / "profiles"))
    with sealab_server(log_dir=tmp_path) as srv:
        with panel_page(srv.url + "?" + QUIET, "window.__sealab && window.__sealab.tune", "#tune", 30) as pg:
            asked: list[float] = []  # when the card asked GET /api/tune/status (s since the epoch, the browser's)
            pg.on("requestfinished", lambda r: asked.append(r.timing["startTime"] / 1000)
                  if r.url.endswith("/api/tune/status") else None)
            pg.fill("#tune-space", "g_dob=10:5000")
            pg.click("#tune-start")
            wait_js(pg, "document.querySelector('#tune-space-error').textContent.includes('live limits')", 10,
                    "document.querySelector('#tune-error').textContent")
            pg.fill("#tune-space", "g_dob=50:1000:log\nrho=0.005:0.1:log")
            pg.fill("#tune-minimize", "rms_error, hf_torque_rms")
            pg.fill("#tune-trials", "4")
            pg.fill("#tune-duration_s", "1.5")
            pg.fill("#tune-name", "panel")
            # a poll under way when Start is pressed: its answer (from before the press) arrives
            # after the study's own and must not show the card idle again
            held = HeldAnswer(pg, "**/api/tune/status")
            record_changes(pg, "#tune-progress-box", "e.dataset.state")
            pg.evaluate("window.__sealab.tune.pollSoon()")
            assert held.wait()["state"] == "idle"
            started = time.time()
            pg.click("#tune-start")
            wait_js(pg, "window.__changes['#tune-progress-box'].includes('running')", 10, "window.__changes")
            held.release()
            wait_js(pg, "document.querySelector('#tune-progress-box').dataset.state === 'done'"
                        " && document.querySelectorAll('#tune-points tr[data-trial]').length > 0", 120,
                    "document.querySelector('#tune-progress-text').textContent")
            done = time.time()
            states = changes(pg, "#tune-progress-box")
            assert "idle" not in states[states.index("running"):], states  # the late answer was dropped
            running = [t for t in asked if started <= t <= done]
            gaps = np.diff(running)
            # 0.5 s + the answers (the list of studies too, when a trial ended): well under the idle 3 s
            assert len(running) >= 3 and np.median(gaps) <= 2.0, (done - started, gaps)
            assert "4/4" in pg.inner_text("#tune-progress-text")
            pg.locator("#tune-points tr[data-trial]").first.click()
            wait_js(pg, "document.querySelector('#tune-preview-info').textContent.includes('live gains → point')", 60,
                    "document.querySelector('#tune-preview-info').textContent")
            # the point the card previews: the table may be drawn again between reading a row
            # and clicking it (its last refresh after "done"), so the card says which
            number = int(re.search(r"trial (\d+)", pg.inner_text("#tune-preview-info")).group(1))
            before = srv.get("/api/params")["values"]["observer.g_dob_rad_s"]
            pg.click("#tune-apply")
            pg.click("#tune-confirm-cancel")
            assert srv.get("/api/params")["values"]["observer.g_dob_rad_s"] == before
            pg.click("#tune-apply")
            pg.click("#tune-confirm-ok")
            wait_js(pg, "document.querySelector('#tune-result').textContent.startsWith('applied')", 20,
                    "document.querySelector('#tune-result').textContent")
            assert pg.inner_text("#tune-result").startswith(f"applied trial {number}:"), pg.inner_text("#tune-result")
            point = srv.get("/api/tune/studies/panel/trials")
            g = next(t for t in point if t["number"] == number)["params"]["g_dob"]
            assert srv.get("/api/params")["values"]["observer.g_dob_rad_s"] == pytest.approx(g)
            # (playwright's sync API hands over the page's events only within its own calls)
            wait_until(lambda: pg.wait_for_timeout(250) or len([t for t in asked if t > done]) >= 3, timeout_s=30,
                       what="three status requests after the study", describe=lambda: np.diff(asked).round(2))
            idle = np.diff([t for t in asked if t > done])
            assert idle.min() >= 2.9, idle  # every 3 s once no study runs
            # the front as drawn: its points (red, the picked one larger) and the preset's own gains (a star)
            pg.locator("#tune-front").screenshot(path=str(tmp_path / "tune-front.png"))
            img = read_png(tmp_path / "tune-front.png")
            front, star = colour_stats(img, ["#e57373"]), colour_stats(img, ["#ffd54f"], tol=0.15)
            assert front["pixels"] >= 60 and star["pixels"] >= 15, (front["pixels"], star["pixels"])
