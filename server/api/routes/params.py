"""``GET /api/params`` and ``PATCH /api/params``: the live-tunable controller parameters."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from control_core.limits import CHOICES, PARAM_LIMITS, check_updates
from server.api.errors import field_error
from server.api.hub import Hub, HubDep
from server.api.models import ParamsPatch
from server.api.responses import ParamsOut, api_doc

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["parameters"])


def params(h: Hub) -> dict[str, Any]:
    """Values, limits and choices of the tunable parameters."""
    cfg = h.loop_status()["config"]
    names = [*PARAM_LIMITS, *CHOICES]
    return {"values": {k: cfg.get(k) for k in names},
            "limits": {k: v.to_dict() for k, v in PARAM_LIMITS.items()},
            "choices": {k: list(v) for k, v in CHOICES.items()}}


@router.get("/params", summary="tunable parameters, their values and limits", **api_doc(ParamsOut, 503))
def get_params(h: HubDep) -> dict[str, Any]:
    return params(h)


@router.patch("/params", summary="change parameters (all or nothing)", **api_doc(ParamsOut, mutating=True))
def patch_params(body: ParamsPatch, h: HubDep) -> dict[str, Any]:
    updates = body.set.dotted()
    errors = check_updates(updates)  # the model holds the same limits; the one definition decides
    if errors:
        raise HTTPException(422, [field_error(("body", "set", k), m) for k, m in errors.items()])
    h.command({"op": "params", "set": updates}, loc=("body", "set"))
    return params(h)
