"""The live stream, ``WebSocket /ws/stream``: decimated min/max frames of any signals.

A client subscribes with a JSON text message (signals, frame rate, buckets per second,
history); the server sends binary frames (layout in ``server/protocol/frames.py`` and
``docs/api.md``) and, twice a second, the status as JSON text.  The token and origin rules
of :mod:`server.api.security` apply; a panel's ``?client=`` id ends its control lease when
its last stream closes.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
import warnings
from typing import Any

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.api.hub import Hub
from server.api.security import client_id, origin_allowed
from server.protocol.frames import STREAM_HEADER, STREAM_MAGIC
from server.protocol.layout import RECORD_FIELDS

__all__ = ["Streamer", "stream_router"]


class Streamer:
    """One WebSocket client: subscription, decimation with min/max per bucket, pacing.

    At most ``max_backlog_s`` of unsent data is kept: a client that falls further behind
    skips ahead (``lost`` in the frame header), so a slow client costs bounded memory and
    never touches the loop.
    """

    FIELDS = {f.name for f in RECORD_FIELDS if np.dtype(f.dtype).kind in "fiu"}
    #: signals computed per record before the min/max (so a bucket's extremes are exact)
    DERIVED = {
        "e_q_rad": lambda r: r["q_des_rad"] - r["q_rad"],
        "e_q_true_rad": lambda r: r["q_des_rad"] - r["q_true_rad"],
        "e_tau_s_Nm": lambda r: r["tau_s_des_Nm"] - r["tau_s_Nm"],
        "e_tau_s_true_Nm": lambda r: r["tau_s_des_Nm"] - r["tau_s_true_Nm"],
    }
    #: longest subscription message, characters
    MAX_MESSAGE_CHARS = 65536

    def __init__(self, hub: Hub, ws: WebSocket, *, max_backlog_s: float = 1.0) -> None:
        self.hub = hub
        self.ws = ws
        self.signals: list[str] = []
        self.rate_hz = 30.0
        self.ticks_per_bucket = 5
        self.max_backlog = int(hub.seg.tick_rate_hz * max_backlog_s)
        self.seq = hub.seg.write_count
        self.lost = 0
        self._history_backlog = 0

    def subscribe(self, msg: Any) -> str | None:
        """Apply a subscription message; return an error text or None."""
        if not isinstance(msg, dict):
            return "subscription must be a JSON object"
        sig = msg.get("signals", self.signals)
        if not isinstance(sig, list) or not sig or len(sig) > 64 or not all(isinstance(s, str) for s in sig):
            return "signals must be a non-empty list of at most 64 field names"
        unknown = [s for s in sig if s not in self.FIELDS and s not in self.DERIVED]
        if unknown:
            return f"unknown signals {unknown}; see GET /api/signals"
        rate = msg.get("rate_hz", self.rate_hz)
        bps = msg.get("buckets_per_s", self.hub.seg.tick_rate_hz / self.ticks_per_bucket)
        for name, v, lo, hi in (("rate_hz", rate, 1, 120), ("buckets_per_s", bps, 1, self.hub.seg.tick_rate_hz)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                return f"{name} must be a number in [{lo}, {hi:g}]"
        hist = msg.get("history_s", 0)
        if (isinstance(hist, bool) or not isinstance(hist, (int, float)) or not math.isfinite(hist)
                or not 0 <= hist <= 30):
            return "history_s must be a number in [0, 30]"
        self.signals = list(sig)
        self.rate_hz = float(rate)
        self.ticks_per_bucket = max(1, int(round(self.hub.seg.tick_rate_hz / float(bps))))
        w = self.hub.seg.write_count
        back = min(int(hist * self.hub.seg.tick_rate_hz), w, self.hub.seg.capacity - 4096)
        self.seq = w - back
        # the first frame may carry the history: allow it past the backlog limit once
        self._history_backlog = back
        return None

    def frame(self) -> bytes | None:
        """Everything new since the last frame, as one binary frame (None if nothing)."""
        seg = self.hub.seg
        w = seg.write_count
        limit = max(self.max_backlog, self._history_backlog)
        self._history_backlog = 0
        if w - self.seq > limit:
            self.lost += w - limit - self.seq
            self.seq = w - limit
        k = self.ticks_per_bucket
        nb = (w - self.seq) // k
        if nb <= 0 or not self.signals:
            return None
        res = seg.since(self.seq, max_records=nb * k)
        recs = res.records
        self.lost += res.lost
        nb = recs.size // k
        if nb == 0:
            return None
        recs = recs[: nb * k]
        self.seq = int(recs["seq"][-1]) + 1
        t = recs["t_s"][::k].astype("<f8")
        header = STREAM_HEADER.pack(STREAM_MAGIC, len(self.signals), nb, k, int(recs["seq"][-1]), self.lost)
        parts = [header, t.tobytes()]
        self.lost = 0
        for name in self.signals:
            src = self.DERIVED[name](recs) if name in self.DERIVED else recs[name]
            x = src.astype("<f4").reshape(nb, k)
            parts.append(np.nanmin(x, axis=1).tobytes() if k > 1 else x[:, 0].tobytes())
            parts.append(np.nanmax(x, axis=1).tobytes() if k > 1 else x[:, 0].tobytes())
        return b"".join(parts)

    async def _receive(self) -> None:
        while True:
            msg = await self.ws.receive()
            if msg.get("type") == "websocket.disconnect":
                return
            text = msg.get("text")
            if text is None or len(text) > self.MAX_MESSAGE_CHARS:
                await self.ws.send_text(json.dumps({"type": "error", "detail": "send subscriptions as JSON text "
                                                    "(at most 64 KiB)"}))
                continue
            try:
                sub = json.loads(text)
            except (json.JSONDecodeError, RecursionError):
                await self.ws.send_text(json.dumps({"type": "error", "detail": "not JSON"}))
                continue
            err = self.subscribe(sub)
            if err:
                await self.ws.send_text(json.dumps({"type": "error", "detail": err}))

    async def run(self) -> None:
        recv = asyncio.create_task(self._receive())
        next_status = 0.0
        was_alive = True
        try:
            while not recv.done():
                t0 = time.monotonic()
                alive = self.hub.alive()
                if alive != was_alive:  # a dead (or restarted) control process is shown at once
                    was_alive = alive
                    next_status = 0.0
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN buckets (no truth)
                    data = self.frame()
                if data is not None:
                    await asyncio.wait_for(self.ws.send_bytes(data), timeout=5.0)
                if t0 >= next_status:
                    next_status = t0 + 0.5
                    st = await asyncio.to_thread(self.hub.status)
                    await asyncio.wait_for(self.ws.send_text(json.dumps({"type": "status", **st})), timeout=5.0)
                await asyncio.sleep(max(0.0, 1.0 / self.rate_hz - (time.monotonic() - t0)))
        except (TimeoutError, WebSocketDisconnect, RuntimeError):
            pass
        finally:
            recv.cancel()
            try:
                await recv
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - closing anyway: how the receiver ended is moot
                pass


def stream_router() -> APIRouter:
    """``WebSocket /ws/stream``."""
    r = APIRouter()

    @r.websocket("/ws/stream")
    async def stream(ws: WebSocket) -> None:
        state = ws.app.state
        if not state.token_ok(ws.headers, ws.query_params, ws.cookies) or not origin_allowed(
                ws.headers.get("origin"), ws.headers.get("host"), state.cors_origins):
            await ws.close(code=1008)  # policy violation: no token or a foreign origin
            return
        await ws.accept()
        client = client_id(ws.query_params.get("client"))
        if client is not None:
            state.lease.stream_opened(client)
        try:
            await Streamer(state.hub, ws).run()
        finally:
            if client is not None:
                state.lease.stream_closed(client)

    return r
