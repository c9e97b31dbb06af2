"""``GET /api/status``, ``/api/state``, ``/api/signals``: what the loop is doing."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException

from server.api.hub import HubDep
from server.api.responses import SignalOut, StateOut, StatusOut, api_doc
from server.protocol.layout import RECORD_FIELDS

__all__ = ["record_to_dict", "router"]

router = APIRouter(prefix="/api", tags=["state"])


def record_to_dict(rec: np.void) -> dict[str, Any]:
    """A record as JSON-able ``{field: value}`` (NaN → None)."""
    out: dict[str, Any] = {}
    for f in RECORD_FIELDS:
        v = rec[f.name].item()
        out[f.name] = None if isinstance(v, float) and not math.isfinite(v) else v
    return out


@router.get("/status", summary="mode, fault, loop timing", **api_doc(StatusOut))
def get_status(h: HubDep) -> dict[str, Any]:
    return h.status()


@router.get("/state", summary="the newest state record", **api_doc(StateOut, 503))
def get_state(h: HubDep) -> dict[str, Any]:
    rec = h.client.latest()
    if rec is None:
        raise HTTPException(503, "no sample yet")
    return record_to_dict(rec)


@router.get("/signals", summary="the record fields, with units", **api_doc(list[SignalOut]))
def get_signals() -> list[dict[str, str]]:
    return [{"name": f.name, "unit": f.unit, "doc": f.doc} for f in RECORD_FIELDS]
