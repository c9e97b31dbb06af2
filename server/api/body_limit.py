"""The request-body size limit, enforced before anything reads or parses a body.

:class:`BodySizeLimit` is a pure ASGI middleware, the outermost of the app: a request that
declares a ``Content-Length`` over :data:`MAX_BODY_BYTES` is answered ``413`` at once,
unread; any other body is read up to the limit while the bytes are counted (a chunked
upload without ``Content-Length``, or one longer than it declared, is cut off at the limit
and answered 413), then handed to the app.  Nothing of a refused request reaches a route.

FastAPI's own ``max_body_size`` is not used: it counts only while a route reads its body,
so a route without a body runs first and its answer is then replaced by a plain-text 413.
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["MAX_BODY_BYTES", "BodySizeLimit"]

MAX_BODY_BYTES = 256 * 1024
"""Largest request body, bytes.  The largest legitimate body is an experiment with a
reference of ``MAX_WAYPOINTS`` (512) waypoints written with 17 significant digits (≈ 26 kB),
32 disturbances (≈ 7 kB), its settings and gains (≈ 20 kB) and notes of 10,000 characters
(40 kB in UTF-8, up to 120 kB if every character is \\u-escaped): ≈ 200 kB at worst, ≈ 70 kB
as clients write it."""

ASGIApp = Any


class BodySizeLimit:
    """Refuse HTTP request bodies over ``max_bytes`` with ``413 {"detail": ...}`` before the
    app sees them (see the module's docstring)."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await self._refuse(send, f"the body is {declared} bytes; at most {self.max_bytes} are accepted")
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away while sending
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(send, f"the body is more than {self.max_bytes} bytes (the limit)")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> dict[str, Any]:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: the disconnect, when it comes

        await self.app(scope, replay, send)

    @staticmethod
    async def _refuse(send: Any, detail: str) -> None:
        payload = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": payload})


def _content_length(scope: dict[str, Any]) -> int | None:
    """The declared body length, or None if absent or not a number (the body is then counted)."""
    for name, value in scope.get("headers", ()):
        if name.lower() == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
