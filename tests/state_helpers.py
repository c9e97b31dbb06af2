"""Put a live loop (through its REST API) into a known, clean state and prove it.

Works with an ``httpx.Client`` or a FastAPI ``TestClient`` (same request methods).  Every
call is checked: a setup step that fails is the test's failure, reported with the answer.
"""

from __future__ import annotations

import math
from typing import Any

from control_core.params import PlantParams
from server.testing.waiting import wait_until

DEFAULT_WEIGHT_KG = PlantParams().weight_kg


def ok(resp: Any, what: str = "") -> Any:
    """Assert a 2xx answer and return its JSON body (or None)."""
    assert 200 <= resp.status_code < 300, (
        f"{what or resp.request.method + ' ' + str(resp.request.url)}: {resp.status_code} {resp.text[:500]}")
    return resp.json() if resp.content else None


def clean_status(client: Any, *, q0_rad: float = 0.0, sim: bool = True,
                 params: dict[str, Any] | None = None) -> dict[str, Any]:
    """Clear faults, go idle, (simulator) remove disturbances, the human hold and the
    environment, restore the default weight and reset the actuator at rest at ``q0_rad``;
    optionally restore ``params``.  Returns the status after asserting it is clean: loop
    alive, no fault, idle, and the newest sample finite, inside the position limits, with
    zero torque applied (idle, the link then swings under its weight)."""
    ok(client.post("/api/fault/clear"), "clear fault")
    ok(client.put("/api/mode", json={"mode": "idle"}), "mode idle")
    if sim:
        ok(client.delete("/api/sim/disturbances"), "clear disturbances")
        ok(client.put("/api/sim/human", json={"q_rad": None}), "release human")
        ok(client.put("/api/sim/environment", json={"type": "free"}), "free environment")
        ok(client.put("/api/sim/weight", json={"weight_kg": DEFAULT_WEIGHT_KG}), "default weight")
        ok(client.post("/api/sim/reset", json={"q0_rad": q0_rad}), "sim reset")
    if params:
        ok(client.patch("/api/params", json={"set": params}), "restore params")
    ok(client.post("/api/fault/clear"), "clear fault")

    def is_clean() -> dict[str, Any] | None:
        st = client.get("/api/status").json()
        if not (st["alive"] and st["fault"]["bits"] == 0 and st["mode"] == "idle"):
            return None
        if sim:
            s = client.get("/api/state").json()
            if not (math.isfinite(s["q_rad"]) and abs(s["q_rad"]) < 3.0 and s["tau_m_applied_Nm"] == 0.0):
                return None
        return st

    return wait_until(is_clean, timeout_s=5.0, what="clean loop state",
                      describe=lambda: (client.get("/api/status").json(), client.get("/api/state").json()))
