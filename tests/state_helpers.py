"""Put a live loop (through its REST API) into a known, clean state and prove it.

Works with an ``httpx.Client`` or a FastAPI ``TestClient`` (same request methods).  Every
call is checked: a setup step that fails is the test's failure, reported with the answer.

:func:`clean_status` cleans any live loop; :func:`api_rig` starts a control process with the
app in-process (a ``TestClient``) and :func:`reset_api_rig` puts that rig back exactly to its
start (configuration, references, no ρ schedule, nothing running) before each test.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from control_core.approach import ApproachSettings
from control_core.params import PlantParams, flatten
from server.testing.waiting import wait_until

DEFAULT_WEIGHT_KG = PlantParams().weight_kg


def ok(resp: Any, what: str = "") -> Any:
    """Assert a 2xx answer and return its JSON body (or None)."""
    assert 200 <= resp.status_code < 300, (
        f"{what or resp.request.method + ' ' + str(resp.request.url)}: {resp.status_code} {resp.text[:500]}")
    return resp.json() if resp.content else None


def live_status(client: Any, url: str = "/api/status", timeout_s: float = 10.0, **request: Any) -> dict[str, Any]:
    """``GET url`` (the status; ``request``: more arguments of the GET, e.g. headers) once it
    reports the loop alive (within ``timeout_s`` s).

    ``alive`` is a moment's view (a heartbeat in the last 0.2 s): on a loaded machine a loop
    held back that long reads "not alive" for an instant though it runs, so a test that needs
    a live loop waits for it instead of reading once."""
    seen: list[dict[str, Any]] = []

    def alive() -> dict[str, Any] | None:
        st = ok(client.get(url, **request), "status")
        seen[:] = [st]
        return st if st["alive"] else None

    return wait_until(alive, timeout_s=timeout_s, what="the status shows the loop alive",
                      describe=lambda: seen[0] if seen else None)


def ring_records(seg: Any, seq0: int, n: int, timeout_s: float = 30.0) -> Any:
    """The ``n`` records of segment ``seg`` from seq ``seq0`` on, waiting until they are
    written; asserts they are all there, in order (none overwritten)."""
    import numpy as np

    wait_until(lambda: seg.write_count >= seq0 + n, timeout_s=timeout_s, what=f"{n} records from seq {seq0}",
               describe=lambda: f"write_count {seg.write_count}")
    recs = seg.since(seq0 - 1, max_records=n).records
    assert recs.size == n and np.all(np.diff(recs["seq"].astype(np.int64)) == 1) and int(recs["seq"][0]) == seq0, (
        recs.size, recs["seq"][:3], seq0)
    return recs


def free_simulator(client: Any) -> None:
    """Simulator back to its defaults: no disturbance, no human hold, free motion, the
    default weight (accepted while a fault is latched)."""
    ok(client.delete("/api/sim/disturbances"), "clear disturbances")
    ok(client.put("/api/sim/human", json={"q_rad": None}), "release human")
    ok(client.put("/api/sim/environment", json={"type": "free"}), "free environment")
    ok(client.put("/api/sim/weight", json={"weight_kg": DEFAULT_WEIGHT_KG}), "default weight")


#: ApproachSettings as the loop starts with them (control_core/approach.py)
APPROACH_DEFAULTS: dict[str, Any] = flatten(ApproachSettings())


def clean_status(client: Any, *, q0_rad: float = 0.0, sim: bool = True,
                 params: dict[str, Any] | None = None,
                 references: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Clear faults, go idle, enable the backend, (simulator) remove disturbances, the human
    hold and the environment, restore the default weight and reset the actuator at rest at
    ``q0_rad``; optionally restore ``params`` (tunable ``{dotted name: value}``) and
    ``references`` (``{"position" | "force": reference JSON}``).

    Returns the status after asserting it is clean: loop alive, no fault, idle, enabled, no
    preset running, the given parameters read back; with the simulator, no disturbance,
    free motion, the default weight, and the newest sample finite, inside the position limits,
    with zero torque applied (idle: the link then swings under its weight)."""
    if sim:  # first (the simulator takes commands while a fault is latched): a fault whose
        # cause is in the simulated world (a wall, a disturbance) would re-latch when cleared
        free_simulator(client)
    ok(client.post("/api/fault/clear"), "clear fault")
    ok(client.put("/api/mode", json={"mode": "idle"}), "mode idle")
    ok(client.post("/api/enable"), "enable")
    approach = client.get("/api/approach")
    if approach.status_code == 200 and approach.json()["settings"] != APPROACH_DEFAULTS:
        ok(client.patch("/api/approach", json={"set": APPROACH_DEFAULTS}), "approach settings back to their defaults")
    if sim:
        ok(client.post("/api/sim/reset", json={"q0_rad": q0_rad}), "sim reset")
    if params:
        ok(client.patch("/api/params", json={"set": params}), "restore params")
    for kind, ref in (references or {}).items():
        ok(client.put("/api/reference", json={"kind": kind, "reference": ref}), f"restore the {kind} reference")
    ok(client.post("/api/fault/clear"), "clear fault")

    def is_clean() -> dict[str, Any] | None:
        st = client.get("/api/status").json()
        if not (st["alive"] and st["fault"]["bits"] == 0 and st["mode"] == "idle" and st["enabled"]
                and st["preset"] is None and st["approach"]["phase"] == "idle"):
            return None
        if params:
            values = client.get("/api/params").json()["values"]
            if any(values.get(k) != v for k, v in params.items()):
                return None
        if sim:
            s = client.get("/api/state").json()
            if not (math.isfinite(s["q_rad"]) and abs(s["q_rad"]) < 3.0 and s["tau_m_applied_Nm"] == 0.0):
                return None
            simst = client.get("/api/sim").json()
            if not (simst["disturbances"] == [] and simst["environment"] == {"type": "free"}
                    and simst["weight_kg"] == DEFAULT_WEIGHT_KG):
                return None
        return st

    def seen() -> Any:
        out: dict[str, Any] = {"status": client.get("/api/status").json()}
        if sim:
            out["state"] = client.get("/api/state").json()
            out["sim"] = client.get("/api/sim").json()
        if params:
            out["params"] = client.get("/api/params").json()["values"]
        return out

    return wait_until(is_clean, timeout_s=10.0, what="clean loop state", describe=seen)


# -- an in-process app (FastAPI TestClient) on a real control process ---------------------

@dataclass
class ApiRig:
    """A real control process, the app around it (in-process) and what it started with."""

    tc: Any  #: fastapi.testclient.TestClient
    hub: Any  #: server.api.hub.Hub
    app: Any  #: fastapi.FastAPI
    proc: Any  #: the control process (subprocess.Popen)
    recordings_dir: Path  #: the app's recordings folder (inside the test's tmp folder)
    initial_config: dict[str, Any]  #: the loop's full controller configuration at start
    initial_params: dict[str, Any]  #: GET /api/params values at start (the tunable ones)
    initial_references: dict[str, dict[str, Any]]  #: {"position"|"force": reference JSON} at start


@contextlib.contextmanager
def api_rig(recordings_dir: Path) -> Iterator[ApiRig]:
    """Start a control process and the app on it (recordings into ``recordings_dir``);
    on exit wait for a running experiment, stop a running recording, stop everything."""
    from fastapi.testclient import TestClient

    from server.api.app import create_app
    from server.api.hub import Hub

    from .loop_helpers import control_process

    with control_process() as (proc, client):
        hub = Hub(client.seg.name)
        try:
            app = create_app(hub, recordings_dir=recordings_dir)
            with TestClient(app) as tc:
                loop = hub.loop_status()
                rig = ApiRig(tc=tc, hub=hub, app=app, proc=proc, recordings_dir=Path(recordings_dir),
                             initial_config=dict(loop["config"]),
                             initial_params=ok(tc.get("/api/params"), "initial params")["values"],
                             initial_references={k: loop["reference"][k] for k in ("position", "force")})
                try:
                    yield rig
                finally:
                    _finish_background_work(rig)
        finally:
            hub.close()


def _experiments_idle(rig: ApiRig) -> bool:
    return not any(r["state"] in ("starting", "running") for r in list(rig.app.state.experiments.runs.values()))


def _finish_background_work(rig: ApiRig) -> None:
    wait_until(lambda: _experiments_idle(rig), timeout_s=120.0, what="no experiment running",
               describe=lambda: [(r["id"], r["state"], r["progress"]) for r in rig.app.state.experiments.runs.values()])
    if rig.app.state.recordings.active is not None:
        ok(rig.tc.post("/api/recordings/stop"), "stop the running recording")


def reset_api_rig(rig: ApiRig) -> dict[str, Any]:
    """Put the rig back to its start: no experiment or recording running, no control lease,
    a fresh control stack without a ρ schedule (loading a preset replaces the stack), then
    :func:`clean_status` with the initial parameters and references.  Asserts the loop's
    whole configuration and references equal those at start; returns the clean status."""
    _finish_background_work(rig)
    lease = rig.app.state.lease
    if lease.holder is not None:
        ok(rig.tc.post("/api/control/release", headers={"X-SEALab-Client": lease.holder}), "release control")
    free_simulator(rig.tc)
    ok(rig.tc.post("/api/fault/clear"), "clear fault")
    ok(rig.tc.post("/api/presets/fig4b"), "a fresh control stack (preset)")
    st = clean_status(rig.tc, params=rig.initial_params, references=rig.initial_references)
    loop = rig.hub.loop_status()
    assert loop["config"] == rig.initial_config, {k: (v, loop["config"].get(k)) for k, v in rig.initial_config.items()
                                                  if loop["config"].get(k) != v}
    assert {k: loop["reference"][k] for k in ("position", "force")} == rig.initial_references, loop["reference"]
    assert loop["rho_scale"] == 1.0 and loop["backend_state"] == "active", loop
    assert rig.app.state.recordings.active is None and lease.holder is None
    return st
