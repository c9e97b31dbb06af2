"""Who may call the API: the token, the origin check and the one-panel control lease.

* With a token (``sealab serve --token``, ``SEALAB_TOKEN``, or generated when binding
  beyond loopback) every ``/api`` call, the ``/viser`` view and the stream need it
  (``Authorization: Bearer …``, ``?token=…``, or the cookie the ``/viser`` page sets).
* Mutating calls and the stream from another origin are refused unless listed in the app's
  ``cors_origins`` (CORS is closed by default).
* One panel holds control at a time (:class:`ControlLease`).

:func:`add_guard` installs the HTTP middleware that applies all three to every request.
"""

from __future__ import annotations

import hmac
import re
import threading
import time
from collections.abc import Mapping
from typing import Any
from urllib.parse import urlsplit

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

__all__ = ["TOKEN_COOKIE", "ControlLease", "TokenCheck", "add_guard", "client_id", "origin_allowed", "same_origin",
           "url_host"]

#: the cookie that carries the token for the 3D view's own requests (path /viser)
TOKEN_COOKIE = "sealab_token"

_CLIENT_RE = re.compile(r"^[A-Za-z0-9_-]{4,64}$")


def client_id(value: str | None) -> str | None:
    """A panel's id from ``X-SEALab-Client`` (or the stream's ``?client=``); None if absent
    or not 4–64 letters, digits, ``_`` or ``-``."""
    return value if value and _CLIENT_RE.fullmatch(value) else None


def url_host(host: str) -> str:
    """``host`` as the host part of a URL: an IPv6 address in brackets (``http://[::1]:8000/``;
    unbracketed, ``http://::1:8000/`` is no URL a browser opens), anything else as it is."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def same_origin(origin: str, host: str | None) -> bool:
    """The ``Origin`` header names the host the request was sent to."""
    try:
        return urlsplit(origin).netloc == (host or "")
    except ValueError:
        return False


def origin_allowed(origin: str | None, host: str | None, cors_origins: tuple[str, ...]) -> bool:
    """No origin (not a browser), the same origin, or one listed in ``cors_origins``."""
    return not origin or same_origin(origin, host) or origin in cors_origins


class TokenCheck:
    """``check(headers, query, cookies)``: the request carries the token (always true
    without one)."""

    def __init__(self, token: str | None) -> None:
        self.token = token or None

    def __call__(self, headers: Mapping[str, str], query: Mapping[str, str],
                 cookies: Mapping[str, str] | None = None) -> bool:
        if not self.token:
            return True
        auth = headers.get("authorization", "")
        given = auth[7:] if auth.lower().startswith("bearer ") else (
            query.get("token") or (cookies or {}).get(TOKEN_COOKIE, ""))
        return hmac.compare_digest(given.encode(), self.token.encode())


class ControlLease:
    """Which panel holds control.  Panels identify themselves with the ``X-SEALab-Client``
    header (and ``?client=`` on the stream); while one holds control, mutating calls from
    other panels are refused (409) until they take over explicitly.  The emergency stop is
    never refused.  Requests without the header (scripts) are not subject to the lease.
    The lease ends when its panel releases it or closes its stream."""

    def __init__(self) -> None:
        self.holder: str | None = None
        self.since: float = 0.0
        self._lock = threading.Lock()
        self._streams: dict[str, int] = {}

    def check(self, client: str | None) -> str | None:
        """None if ``client`` may act (claiming a free lease), else the refusal text."""
        if client is None:
            return None
        with self._lock:
            if self.holder is None:
                self.holder, self.since = client, time.time()
                return None
            if self.holder == client:
                return None
            return (f"another panel holds control (since {time.strftime('%H:%M:%S', time.localtime(self.since))}); "
                    "take over explicitly (POST /api/control/take) to act")

    def take(self, client: str) -> None:
        with self._lock:
            self.holder, self.since = client, time.time()

    def release(self, client: str) -> None:
        with self._lock:
            if self.holder == client:
                self.holder = None

    def stream_opened(self, client: str) -> None:
        with self._lock:
            self._streams[client] = self._streams.get(client, 0) + 1

    def stream_closed(self, client: str) -> None:
        """A panel's stream closed: its lease ends unless it has another stream open (a
        reconnect, a second tab of the same panel)."""
        with self._lock:
            n = self._streams.get(client, 0) - 1
            if n > 0:
                self._streams[client] = n
                return
            self._streams.pop(client, None)
            if self.holder == client:
                self.holder = None

    def describe(self, client: str | None) -> dict[str, Any]:
        return {"holder": self.holder, "since": self.since if self.holder else None,
                "you": client, "you_hold": client is not None and client == self.holder}


def add_guard(app: FastAPI) -> None:
    """The HTTP middleware of ``app`` that refuses, for ``/api`` and ``/viser``: a missing
    token (401), a mutating call from a foreign origin (403), a mutating ``/api`` call from
    a panel that does not hold control (409; ``/api/control/*`` and ``/api/estop`` excepted).
    Reads ``app.state.token_ok``, ``cors_origins`` and ``lease``."""

    @app.middleware("http")
    async def guard(request: Request, call_next: Any) -> Any:
        path = request.url.path
        if not (path.startswith("/api") or path.startswith("/viser")):
            return await call_next(request)
        state = request.app.state
        if not state.token_ok(request.headers, request.query_params, request.cookies):
            return JSONResponse(status_code=401, content={"detail": "a valid token is required "
                                                          "(Authorization: Bearer <token> or ?token=)"},
                                headers={"WWW-Authenticate": "Bearer"})
        mutating = request.method not in ("GET", "HEAD", "OPTIONS")
        origin = request.headers.get("origin")
        if mutating and not origin_allowed(origin, request.headers.get("host"), state.cors_origins):
            return JSONResponse(status_code=403, content={"detail": f"cross-origin request from {origin} refused"})
        if mutating and path.startswith("/api") and not path.startswith("/api/control") and path != "/api/estop":
            refusal = state.lease.check(client_id(request.headers.get("x-sealab-client")))
            if refusal:
                return JSONResponse(status_code=409, content={"detail": refusal})
        token = state.token_ok.token
        if token and path.startswith("/viser") and request.query_params.get("token"):
            # the 3D view's own client loads assets and opens its websocket without the
            # query string: hand it the token as a same-site cookie
            response = await call_next(request)
            response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict", path="/viser")
            return response
        return await call_next(request)
