"""The 3D view (viser) in Chromium on a real ``sealab serve``: it starts with viser's control
panel out of the way, so the actuator is in sight.

viser lays its control panel out by the width of its page: narrower than 576 px (the panel's
embedded view) a sheet at the bottom right, which holds one collapsed folder; wider (the view
opened in a tab) a floating window, which starts minimized to its title bar.  Both are looked
at here in the real client; the embedded one also in a screenshot (in the test's tmp folder):
the motor and the weight are drawn above the sheet.
"""

from __future__ import annotations

import pytest

from server.api.viser_view import GUI_FOLDER
from server.testing.browser import chromium, chromium_missing, colour_stats, read_png, sealab_server, warm_up
from server.testing.waiting import wait_until
from tests.web.panel_helpers import QUIET

#: (one worker runs the module: its server is made once, and one software-WebGL view renders at a time)
pytestmark = [pytest.mark.xdist_group("viser-browser"), pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(chromium_missing() is not None, reason=chromium_missing() or "")]

VISER_MS = 90_000  #: viser renders with software WebGL in headless chromium: slow, ms
ROOT_READY = "document.querySelector('#root') && document.querySelector('#root').children.length > 0"
#: the GUI as viser's client shows it: sliders shown, the folder's title, the sheet's box (CSS px)
GUI_JS = """(folder) => {
    const shown = (e) => e.getClientRects().length > 0 && getComputedStyle(e).visibility !== 'hidden'
        && e.getBoundingClientRect().height > 0;
    const sliders = Array.from(document.querySelectorAll('[role=slider]')).filter(shown).length;
    const titles = Array.from(document.querySelectorAll('*')).filter((e) => shown(e)
        && Array.from(e.childNodes).some((n) => n.nodeType === 3 && n.textContent.trim() === folder)).length;
    const sheet = Array.from(document.querySelectorAll('.mantine-Paper-root'))
        .find((e) => getComputedStyle(e).position === 'fixed' && e.textContent.includes(folder));
    const r = sheet ? sheet.getBoundingClientRect() : null;
    return {sliders, titles, width: innerWidth, height: innerHeight,
            sheet: r && [r.x, r.y, r.width, r.height],
            minimized: document.querySelectorAll('[data-dock-collapsed=true]').length};
}"""
NO_TOASTS = "document.querySelectorAll('.mantine-Notification-root').forEach((e) => e.remove())"


def gui_state(frame) -> dict:
    return frame.evaluate(GUI_JS, GUI_FOLDER)


def settled_gui_state(frame) -> dict:
    """The GUI once two looks 0.3 s apart see it the same (viser's sheet and folder open with
    transitions: a look in the middle of one sees a box still changing)."""
    last: dict = {}

    def same() -> dict | None:
        st = gui_state(frame)
        before, last["st"] = last.get("st"), st
        return st if st == before else None

    return wait_until(same, timeout_s=VISER_MS / 1000, interval_s=0.3, what="viser's GUI at rest",
                      describe=lambda: last.get("st"))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with sealab_server(log_dir=tmp_path_factory.mktemp("viser-serve")) as srv:
        warm_up(srv.http)
        yield srv


def test_the_embedded_3d_view_starts_with_the_gui_collapsed_and_the_actuator_in_sight(server, tmp_path):
    """test that the panel's 3D view shows viser's sheet with only the collapsed folder (no slider),
    at most the lower 40 % of the view, and the motor and the weight drawn above it"""
    with chromium() as ctx:
        page = ctx.new_page()
        page.goto(server.url + "?" + QUIET)
        page.wait_for_selector("#viser[data-state=hidden]", timeout=VISER_MS)
        page.click("#viser-toggle")
        page.wait_for_selector("#viser[data-state=loaded]", timeout=VISER_MS)
        frame = wait_until(lambda: next((f for f in page.frames if "/viser/" in f.url), None), timeout_s=30,
                           what="the viser frame", describe=lambda: [f.url for f in page.frames])
        frame.wait_for_function(ROOT_READY, timeout=VISER_MS)
        frame.wait_for_function(f"document.body.innerText.includes({GUI_FOLDER!r})", timeout=VISER_MS)
        st = settled_gui_state(frame)
        assert st["width"] < 576, st  # viser's narrow layout: the sheet
        assert st["sliders"] == 0 and st["titles"] == 1 and st["sheet"], st
        x, y, w, h = st["sheet"]
        assert h <= 0.4 * st["height"], st
        seen: list = []

        def drawn() -> bool:  # the scene above the sheet (software WebGL draws it late)
            frame.evaluate(NO_TOASTS)  # viser's note on software WebGL, over the scene here only
            shot = tmp_path / "viser-embedded.png"
            page.locator("#viser-frame").screenshot(path=str(shot), timeout=30_000, animations="disabled")
            img = read_png(shot)
            scale = img.shape[1] / st["width"]
            above = img[: int(y * scale)]
            motor = colour_stats(above, ["#1f3075", "#36478b", "#8c9ede"], tol=0.1)  # lit and shaded sides
            weight = colour_stats(above, ["#c83c32", "#f36d5d", "#8b171d"], tol=0.12)
            seen[:] = [motor["pixels"], weight["pixels"]]
            return motor["pixels"] > 300 and weight["pixels"] > 20

        wait_until(drawn, timeout_s=VISER_MS / 1000, interval_s=1.0, what="motor and weight above the sheet",
                   describe=lambda: seen)
        page.close()


def test_the_3d_view_in_a_tab_starts_with_the_control_panel_minimized(server):
    """test that viser's page at full width shows its floating control panel minimized to its title
    bar (no slider shown), and one click on the bar opens the folder's title"""
    # a smaller window than the others' (still wider than viser's 576 px sheet layout): its
    # software WebGL draws a third of the pixels, and a click waited 30 s for the busy page
    with chromium(viewport={"width": 1000, "height": 600}) as ctx:
        page = ctx.new_page()
        page.goto(server.url + "viser/")
        page.wait_for_function(ROOT_READY, timeout=VISER_MS)
        page.wait_for_function("document.querySelectorAll('[data-dock-collapsed=true]').length > 0", timeout=VISER_MS)
        st = gui_state(page)
        assert st["width"] > 576 and st["minimized"] >= 1 and st["sliders"] == 0 and st["titles"] == 0, st
        page.get_by_label("Expand panel").first.click(timeout=VISER_MS)
        page.wait_for_function("document.querySelectorAll('[data-dock-collapsed=true]').length === 0",
                               timeout=VISER_MS)
        wait_until(lambda: gui_state(page)["titles"] == 1, timeout_s=30, what="the folder shown",
                   describe=lambda: gui_state(page))
        assert gui_state(page)["sliders"] == 0  # the folder itself starts collapsed
        page.close()
