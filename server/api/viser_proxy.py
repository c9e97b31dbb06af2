"""Serve the viser view through the FastAPI address: ``/viser/`` proxies viser's own server.

    app.include_router(viser_proxy_router(view.port))      # then <iframe src="/viser/">

What viser's client (1.1.x) needs, checked against its build:

* HTTP: ``index.html`` is one self-contained file (script, styles, WASM and workers are
  inlined), so the only request is ``GET /viser/``; any other path is forwarded as well
  (GET only: viser's HTTP server answers nothing else).  Bodies are relayed byte for byte
  with their ``Content-Encoding`` (viser gzips when asked).  Nothing is rewritten.
* WebSocket: the client derives its URL from the page address, dropping the query and the
  trailing slash: a page at ``http://host/viser/`` connects to ``ws://host/viser``.  Both
  ``/viser`` and ``/viser/...`` are relayed to ``ws://127.0.0.1:<port>``.  The client asks
  for subprotocol ``viser-v<version>`` and viser refuses other versions (close code 1002):
  the requested subprotocols are passed upstream and the one viser picks is accepted
  downstream; close codes and reasons are passed back.  Frames are binary (msgpack+zstd)
  both ways; text frames are relayed too.
* ``GET /viser`` (no slash) redirects to ``/viser/`` so relative URLs resolve the same.
* Browser messages asking viser for a share URL (a public tunnel) are dropped; the view
  also hides the share button.

Errors: ``502`` when viser does not answer.  A WebSocket whose upstream cannot be reached
is accepted and closed at once with code 1011 and the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import httpx
import msgspec
import websockets
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect

from server.api.security import origin_allowed, url_host

__all__ = ["viser_proxy_router"]

#: upstream response headers passed on (hop-by-hop and length are the proxy's own)
_PASS_HEADERS = ("content-type", "content-encoding", "last-modified", "etag")
#: close codes that may not be sent in a close frame (RFC 6455 §7.4.1)
_RESERVED_CLOSE = {1005, 1006, 1015}


def _is_share_request(data: bytes | str) -> bool:
    """A browser's request for a viser share URL (a public tunnel to this server): dropped."""
    if not isinstance(data, bytes) or b"ShareUrl" not in data:
        return False
    try:
        return str(msgspec.msgpack.decode(data).get("type", "")).startswith("ShareUrl")
    except Exception:  # noqa: BLE001 - not ours to judge; let viser handle it
        return False


def viser_proxy_router(target_port: int, prefix: str = "/viser", *, target_host: str = "127.0.0.1",
                       timeout_s: float = 10.0) -> APIRouter:
    """An :class:`~fastapi.APIRouter` serving viser (running on ``target_host:target_port``)
    under ``prefix``: HTTP GETs and the WebSocket, see the module docstring.

    Raises:
        ValueError: ``prefix`` does not start with "/" or ends with "/".
    """
    if not prefix.startswith("/") or prefix.endswith("/"):
        raise ValueError(f"prefix must look like '/viser', got {prefix!r}")
    http_base = f"http://{url_host(target_host)}:{int(target_port)}"
    ws_base = f"ws://{url_host(target_host)}:{int(target_port)}"
    router = APIRouter(prefix=prefix, tags=["viser"])

    @router.get("", include_in_schema=False)
    async def viser_no_slash(request: Request) -> Response:
        query = request.url.query
        return RedirectResponse(f"{prefix}/" + (f"?{query}" if query else ""), status_code=307)

    @router.get("/{path:path}", include_in_schema=False)
    async def viser_http(path: str, request: Request) -> Response:
        url = f"{http_base}/{path}"
        headers = {}
        if "accept-encoding" in request.headers:
            headers["Accept-Encoding"] = request.headers["accept-encoding"]
        try:
            async with httpx.AsyncClient(timeout=timeout_s) as client:
                async with client.stream("GET", url, params=request.query_params, headers=headers) as up:
                    body = b"".join([chunk async for chunk in up.aiter_raw()])
                    out = {k: v for k, v in up.headers.items() if k.lower() in _PASS_HEADERS}
                    status = up.status_code
        except httpx.HTTPError as exc:
            return Response(f"viser is not answering on port {target_port}: {exc}", status_code=502,
                            media_type="text/plain")
        # a viser upgrade changes the client; never let a browser keep a stale one
        out["Cache-Control"] = "no-cache"
        return Response(content=body, status_code=status, headers=out)

    async def relay(ws: WebSocket, path: str) -> None:
        # the HTTP middleware does not see websockets: apply the app's token and origin rules
        guard = getattr(ws.app.state, "token_ok", None)
        if (guard is not None and not guard(ws.headers, ws.query_params, ws.cookies)) or not origin_allowed(
                ws.headers.get("origin"), ws.headers.get("host"), getattr(ws.app.state, "cors_origins", ())):
            await ws.close(code=1008)
            return
        query = ws.url.query
        url = f"{ws_base}/{path}" + (f"?{query}" if query else "")
        subprotocols = list(ws.scope.get("subprotocols") or [])
        try:
            upstream = await websockets.connect(url, subprotocols=subprotocols or None, max_size=None,
                                                compression=None, open_timeout=timeout_s,
                                                ping_interval=None)
        except Exception as exc:  # noqa: BLE001 - refused, timed out, bad handshake
            await ws.accept(subprotocol=subprotocols[0] if subprotocols else None)
            await ws.close(code=1011, reason=f"viser not reachable: {exc}"[:120])
            return
        await ws.accept(subprotocol=upstream.subprotocol)

        async def downstream_to_upstream() -> None:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                data: Any = msg.get("bytes")
                if data is None:
                    data = msg.get("text")
                if data is None or _is_share_request(data):
                    continue
                await upstream.send(data)

        async def upstream_to_downstream() -> None:
            with contextlib.suppress(websockets.ConnectionClosed):
                async for data in upstream:
                    if isinstance(data, bytes):
                        await ws.send_bytes(data)
                    else:
                        await ws.send_text(data)

        tasks = [asyncio.create_task(downstream_to_upstream()), asyncio.create_task(upstream_to_downstream())]
        try:
            done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, websockets.ConnectionClosed,
                                         RuntimeError):
                    await t
        upstream_closed = upstream.close_code is not None  # else the browser left first
        code = upstream.close_code if upstream.close_code is not None else 1000
        reason = upstream.close_reason or ""
        await upstream.close()
        if upstream_closed:  # tell the browser why viser closed (e.g. 1002 version mismatch)
            if code in _RESERVED_CLOSE:
                code, reason = 1011, reason or "viser closed the connection"
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                await ws.close(code=code, reason=reason[:120])

    @router.websocket("")
    async def viser_ws_root(ws: WebSocket) -> None:
        await relay(ws, "")

    @router.websocket("/{path:path}")
    async def viser_ws(ws: WebSocket, path: str) -> None:
        await relay(ws, path)

    return router
