"""The panel in Chromium for one card's browser tests: a page on ``sealab serve`` that keeps
the page's JavaScript errors (the test fails on any), and waits on a JavaScript condition
that say what the card held when they time out."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from server.testing.browser import chromium

QUIET = "viser=0&scope=0&rate=10"
"""The panel's query for tests: the 3D view hidden (viser renders with software WebGL in
headless Chromium), the scope card hidden (live, it fetches and draws the ring 8 times a
second) and 10 stream frames/s.  A panel's Chromium costs this machine about a core at the
default 60 frames/s (113 %, measured with the 3D view hidden), 67 % at 20 and 57 % at 10 (a
third of it the page's fixed cost: 32 % at 1 frame/s); at 10 frames/s the scope's live view
takes a third of the page's and its server's CPU (Chromium 55 → 33 %, the server and loop
36 → 30 % of a core): the browser tests of two workers then leave the loops and servers
they test some CPU.  The scope card's own tests show it (:data:`WITH_SCOPE`)."""
WITH_SCOPE = "viser=0&scope=1&rate=10"
""":data:`QUIET` with the scope card shown (whatever a page of the test's browser chose)."""


@contextlib.contextmanager
def panel_page(url: str, ready_js: str, card: str, timeout_s: float) -> Iterator[Any]:
    """A Chromium page on the panel at ``url``, once ``ready_js`` holds, scrolled to the card
    ``card`` (a CSS selector); on exit, no JavaScript error was raised in it."""
    with chromium() as ctx:
        pg = ctx.new_page()
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(url)
        pg.wait_for_function(ready_js, timeout=int(timeout_s * 1000))
        pg.locator(card).scroll_into_view_if_needed()
        yield pg
        assert not errors, errors


def wait_js(page: Any, cond: str, timeout_s: float, describe: str) -> None:
    """Wait until the JavaScript expression ``cond`` holds; on time-out, fail with the value
    of the JavaScript expression ``describe`` (what the card held)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(cond, timeout=int(timeout_s * 1000))
    except PlaywrightTimeout:
        raise AssertionError(f"{cond!r} not met in {timeout_s} s; card: {page.evaluate(describe)}") from None


class HeldAnswer:
    """The answer to one request of the page, answered by the server when the page sent it
    (the state from then) but handed to the page only on :meth:`release`: a request under way
    while the user acts, whose answer arrives after the action's own."""

    def __init__(self, page: Any, url_glob: str) -> None:
        self.page, self.url_glob = page, url_glob
        self.held: list[tuple[Any, Any]] = []  # (route, the server's answer)
        page.route(url_glob, self._route)

    def _route(self, route: Any) -> None:
        if self.held:
            route.continue_()  # the requests after it pass
        else:
            self.held.append((route, route.fetch()))

    def wait(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Wait until the page has sent the request; the server's answer (JSON)."""
        from server.testing.waiting import wait_until

        # (playwright's sync API hands over the page's events only within its own calls)
        wait_until(lambda: self.page.wait_for_timeout(50) or self.held, timeout_s=timeout_s,
                   what=f"a request to {self.url_glob} from the page")
        return self.held[0][1].json()

    def release(self) -> None:
        """Hand the held answer to the page; later requests are no longer intercepted."""
        route, answer = self.held[0]
        route.fulfill(response=answer)
        self.page.unroute(self.url_glob)


def record_changes(page: Any, selector: str, value_js: str) -> None:
    """From now on, note ``value_js`` (a JavaScript expression of the element ``e``) each time
    the element ``selector`` or what it holds changes: :func:`changes` reads the notes."""
    page.evaluate("""([sel, body]) => { const e = document.querySelector(sel); const value = new Function('e', body);
        (window.__changes ||= {})[sel] = [value(e)];
        new MutationObserver(() => window.__changes[sel].push(value(e)))
            .observe(e, {attributes: true, childList: true, subtree: true, characterData: true}); }""",
                  [selector, f"return ({value_js});"])


def changes(page: Any, selector: str) -> list[Any]:
    """The values :func:`record_changes` noted for ``selector``, the first one when it began."""
    return page.evaluate("(sel) => window.__changes[sel]", selector)
