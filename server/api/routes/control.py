"""Mode and safety: ``PUT /api/mode``, ``POST /api/enable|disable|estop|fault/clear``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server.api.hub import HubDep
from server.api.models import ModeBody
from server.api.responses import StatusOut, api_doc

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["control"])


@router.put("/mode", summary="idle, position or force control", **api_doc(StatusOut, mutating=True))
def put_mode(body: ModeBody, h: HubDep) -> dict[str, Any]:
    h.command({"op": "mode", "mode": body.mode}, loc=("body", "mode"))
    return h.status()


@router.post("/enable", summary="re-arm a disabled backend", **api_doc(StatusOut, mutating=True))
def enable(h: HubDep) -> dict[str, Any]:
    h.command({"op": "enable"})
    return h.status()


@router.post("/disable", summary="zero torque, no fault", **api_doc(StatusOut, mutating=True))
def disable(h: HubDep) -> dict[str, Any]:
    h.command({"op": "disable"})
    return h.status()


@router.post("/estop", summary="emergency stop: latch a fault, zero torque", **api_doc(StatusOut, mutating=True))
def estop(h: HubDep) -> dict[str, Any]:
    h.command({"op": "estop"})
    return h.status()


@router.post("/fault/clear", summary="clear latched faults", **api_doc(StatusOut, mutating=True))
def clear_fault(h: HubDep) -> dict[str, Any]:
    h.command({"op": "clear_fault"})
    return h.status()
