"""The safe start of experiments: ``GET /api/approach`` (settings and the current approach),
``PATCH /api/approach`` (change settings; control_core/approach.py)."""

from __future__ import annotations

import re
from typing import Any

from fastapi import APIRouter

from control_core.approach import ApproachSettings
from control_core.params import ParameterError, with_updates
from server.api.errors import invalid
from server.api.hub import HubDep, approach_status
from server.api.models import ApproachPatch
from server.api.responses import ApproachSettingsOut, api_doc

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["control"])


def _settings(h: Any) -> dict[str, Any]:
    st = h.loop_status()
    return {"settings": st.get("approach_settings", {}), "approach": approach_status(st, h.client.latest())}


@router.get("/approach", summary="how experiments start: the approach's settings and phase",
            **api_doc(ApproachSettingsOut))
def get_approach(h: HubDep) -> dict[str, Any]:
    return _settings(h)


@router.patch("/approach", summary="change the approach's settings (all or nothing)",
              **api_doc(ApproachSettingsOut, mutating=True))
def patch_approach(body: ApproachPatch, h: HubDep) -> dict[str, Any]:
    updates = body.updates()
    if not updates:
        raise invalid(("body", "set"), "give at least one ApproachSettings field")
    try:  # the settings' own checks (ranges, contact below impact) first, at their field
        with_updates(ApproachSettings(**{k: v for k, v in h.loop_status().get("approach_settings", {}).items()
                                         if k in ApproachSettings.__dataclass_fields__}), updates)
    except ParameterError as exc:
        msg = str(exc)
        m = re.search(r"ApproachSettings\.(\w+)", msg)
        raise invalid(("body", "set", m.group(1)) if m and m.group(1) in updates else ("body", "set"), msg) from None
    h.command({"op": "approach", "set": updates}, loc=("body", "set"))
    return _settings(h)
