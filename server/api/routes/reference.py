"""``PUT /api/reference`` (apply) and ``POST /api/reference/preview`` (sample, not applied)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from fastapi import APIRouter

from control_core.params import NominalModel, PlantParams, SafetyLimits
from control_core.preview import default_duration_s, preview
from control_core.references import Reference, ReferenceError, reference_from_dict
from server.api.errors import invalid
from server.api.hub import HubDep
from server.api.models import PreviewBody, ReferenceBody
from server.api.responses import PreviewOut, ReferenceAppliedOut, api_doc

__all__ = ["build_reference", "router"]

router = APIRouter(prefix="/api", tags=["reference"])


def build_reference(body: ReferenceBody) -> Reference:
    """The reference of ``body``, checked by ``control_core`` (e.g. waypoint times increasing
    by at least 1 ms); a 422 at the offending field otherwise."""
    try:
        return reference_from_dict(body.reference_dict())
    except ReferenceError as exc:
        raise invalid(("body", "reference", *([exc.field] if exc.field else [])), str(exc)) from None


@router.put("/reference", summary="apply a reference (t = 0 is now)", **api_doc(ReferenceAppliedOut, mutating=True))
def put_reference(body: ReferenceBody, h: HubDep) -> dict[str, Any]:
    build_reference(body)
    ref = body.reference_dict()
    h.command({"op": "reference", "kind": body.kind, "reference": ref}, loc=("body", "reference"))
    return {"applied": True, "kind": body.kind, "reference": ref}


@router.post("/reference/preview", summary="sample a reference, peaks and torque (not applied)",
             **api_doc(PreviewOut, mutating=True))
def post_preview(body: PreviewBody, h: HubDep) -> dict[str, Any]:
    ref = build_reference(body)
    status = h.seg.read_status() or {}
    cfg = status.get("config", {})
    nom = NominalModel()
    nominal = NominalModel(J_m=cfg.get("nominal.J_m", nom.J_m), J_l=cfg.get("nominal.J_l", nom.J_l),
                           k=cfg.get("nominal.k", nom.k))
    weight = float((status.get("sim") or {}).get("weight_kg", 0.0) or 0.0)
    safety = status.get("safety", {})
    limits = SafetyLimits(q_min_rad=safety.get("q_min_rad", SafetyLimits().q_min_rad),
                          q_max_rad=safety.get("q_max_rad", SafetyLimits().q_max_rad))
    try:
        return preview(ref, body.kind, body.duration_s or default_duration_s(ref), nominal=nominal,
                       plant=replace(PlantParams(), weight_kg=weight), safety=limits,
                       tau_max_Nm=float(cfg.get("tau_max_Nm", PlantParams().tau_max_Nm)))
    except ValueError as exc:
        raise invalid(("body", "reference"), str(exc)) from None
