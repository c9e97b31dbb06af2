"""The control lease: ``GET /api/control``, ``POST /api/control/take|release``
(:class:`server.api.security.ControlLease`)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from server.api.errors import invalid
from server.api.responses import ControlOut, api_doc
from server.api.security import client_id

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["control"])


def _client(request: Request) -> str | None:
    return client_id(request.headers.get("x-sealab-client"))


@router.get("/control", summary="which panel holds control", **api_doc(ControlOut))
def get_control(request: Request) -> dict[str, Any]:
    return request.app.state.lease.describe(_client(request))


@router.post("/control/take", summary="take control from another panel", **api_doc(ControlOut, 403, 413, 422))
def take_control(request: Request) -> dict[str, Any]:
    client = _client(request)
    if client is None:
        raise invalid(("header", "x-sealab-client"), "send X-SEALab-Client: <4–64 letters, digits, _ or ->")
    request.app.state.lease.take(client)
    return request.app.state.lease.describe(client)


@router.post("/control/release", summary="give control up", **api_doc(ControlOut, 403, 413, 422))
def release_control(request: Request) -> dict[str, Any]:
    client = _client(request)
    if client is not None:
        request.app.state.lease.release(client)
    return request.app.state.lease.describe(client)
