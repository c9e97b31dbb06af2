"""The paper's experiments: ``GET /api/presets``, ``POST /api/presets/{name}`` (load one)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Path

from control_core.params import ParameterError
from control_core.scenario import PRESETS, apply_settings
from server.api.errors import field_error, invalid
from server.api.hub import HubDep
from server.api.models import PresetBody, settings_errors
from server.api.responses import PresetOut, StatusOut, api_doc

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["presets"])


@router.get("/presets", summary="the paper's experiments", **api_doc(list[PresetOut]))
def get_presets() -> list[dict[str, Any]]:
    return [{"name": s.name, "mode": s.mode, "description": s.description, "claim": s.claim,
             "duration_s": s.duration_s} for s in PRESETS.values()]


@router.post("/presets/{name}",
             summary="load a preset onto the live loop: it starts now (simulator reset) or through its approach",
             **api_doc(StatusOut, 404, mutating=True))
def load_preset(name: Annotated[str, Path(examples=["fig4b"], description="a preset of GET /api/presets")],
                h: HubDep, body: Annotated[PresetBody | None, Body()] = None) -> dict[str, Any]:
    if name not in PRESETS:
        raise HTTPException(404, f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    settings = dict(body.settings) if body else {}
    errors = settings_errors(PRESETS[name], settings)
    if errors:
        raise HTTPException(422, [field_error(("body", "settings", k), m) for k, m in errors.items()])
    try:
        apply_settings(PRESETS[name], settings)  # the loop applies them again; refused here first
    except (ParameterError, ValueError) as exc:
        raise invalid(("body", "settings"), str(exc)) from None
    reset = body.reset if body else None
    h.command({"op": "preset", "name": name, "settings": settings, "reset": reset}, loc=("body", "settings"))
    return h.status()
