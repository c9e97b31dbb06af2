"""The session's one Chromium (server/testing/browser.py: shared_chromium): each use a fresh
context, and asyncio usable between uses (playwright's sync API marks its loop running)."""

from __future__ import annotations

import asyncio

import pytest

from server.testing.browser import chromium, chromium_missing

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(chromium_missing() is not None, reason=chromium_missing() or "")]


async def _answer() -> int:
    await asyncio.sleep(0)
    return 42


def test_uses_of_the_shared_browser_are_separate_and_asyncio_runs_between_them() -> None:
    """test that two uses of chromium() in a session share no storage, and that asyncio.run
    works after each (an async client's test after a browser test)"""
    page_url = "data:text/html,<p>x</p>"
    with chromium() as ctx:
        page = ctx.new_page()
        page.goto(page_url)
        ctx.add_cookies([{"name": "seen", "value": "1", "url": "http://127.0.0.1/"}])
        assert [c["name"] for c in ctx.cookies("http://127.0.0.1/")] == ["seen"]
    assert asyncio.run(_answer()) == 42
    with chromium(2) as (a, b):
        assert a.cookies("http://127.0.0.1/") == [] and b.cookies("http://127.0.0.1/") == []
        page = b.new_page()
        page.goto(page_url)
        assert page.inner_text("p") == "x"
    assert asyncio.run(_answer()) == 42


def test_a_use_opened_inside_another_leaves_the_outer_one_working() -> None:
    """test that a use of chromium() inside another (a test's own context beside a module's
    panel) ends without breaking the outer use, and asyncio works once both ended (the
    inner one's end marked playwright's loop idle while the outer page was in use, and
    playwright's connection closed)"""
    page_url = "data:text/html,<p>outer</p>"
    with chromium() as outer:
        page = outer.new_page()
        page.goto(page_url)
        with chromium() as inner:
            other = inner.new_page()
            other.goto("data:text/html,<p>inner</p>")
            assert other.inner_text("p") == "inner"
        assert page.inner_text("p") == "outer"  # still usable
        assert page.evaluate("() => new Promise((r) => requestAnimationFrame(() => r(1)))") == 1
    assert asyncio.run(_answer()) == 42
