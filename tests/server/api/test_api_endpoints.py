"""Every REST endpoint's success and error answers (docs/api.md) against a real control
process: 200 with the effect read back, 404 for unknown names, 409 when the loop (or the
server) refuses in its current state, 422 for invalid bodies — and a refusal changes nothing.

Each test starts from the rig's clean initial state (:func:`tests.state_helpers.reset_api_rig`)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.testing.waiting import wait_until
from tests.state_helpers import ApiRig, api_rig, ok, reset_api_rig, ring_records

CLIENT_A = {"X-SEALab-Client": "panel-a"}
CLIENT_B = {"X-SEALab-Client": "panel-b"}


@pytest.fixture(scope="module")
def api(tmp_path_factory) -> ApiRig:
    """A control process and the app on it, recordings into the test's tmp folder."""
    with api_rig(tmp_path_factory.mktemp("endpoint-recordings")) as rig:
        yield rig


@pytest.fixture(autouse=True)
def clean_api(request) -> None:
    """Every test using ``api`` starts from the rig's clean initial state."""
    if "api" in request.fixturenames:
        reset_api_rig(request.getfixturevalue("api"))


def status(rig: ApiRig) -> dict[str, Any]:
    return ok(rig.tc.get("/api/status"))


def records_from(rig: ApiRig, seq0: int, n: int) -> np.ndarray:
    """The ``n`` records from seq ``seq0`` on (waits until they exist)."""
    return ring_records(rig.hub.seg, seq0, n)


def estop(rig: ApiRig) -> None:
    st = ok(rig.tc.post("/api/estop"))
    assert "ESTOP" in st["fault"]["names"]


def refused_409(resp: Any, *words: str) -> None:
    assert resp.status_code == 409, (resp.status_code, resp.text[:300])
    detail = resp.json()["detail"]
    assert isinstance(detail, str) and all(w in detail for w in words), detail


def invalid_422(resp: Any, loc: list[Any] | None = None) -> list[dict[str, Any]]:
    assert resp.status_code == 422, (resp.status_code, resp.text[:300])
    detail = resp.json()["detail"]
    assert isinstance(detail, list) and detail and all({"loc", "msg", "type"} <= set(d) for d in detail), detail
    if loc is not None:
        assert [d["loc"] for d in detail][0] == loc, detail
    return detail


# -- state ---------------------------------------------------------------------------------

def test_signals_and_params_describe_themselves(api):
    """test that /api/signals lists every record field with a unit and a doc, and /api/params gives
    a value and a limit or choices for each tunable"""
    tc = api.tc
    from server.protocol.layout import RECORD_FIELDS

    sig = ok(tc.get("/api/signals"))
    assert [s["name"] for s in sig] == [f.name for f in RECORD_FIELDS]
    assert {s["name"]: s["unit"] for s in sig}["q_rad"] == "rad" and all(s["doc"] for s in sig)
    p = ok(tc.get("/api/params"))
    assert set(p["values"]) == set(p["limits"]) | set(p["choices"])
    for name, lim in p["limits"].items():
        assert lim["min"] <= p["values"][name] <= lim["max"], name
    for name, choices in p["choices"].items():
        assert p["values"][name] in choices, name


# -- enable / disable ----------------------------------------------------------------------

def test_disable_zeroes_the_torque_without_a_fault_and_enable_rearms(api):
    """test that POST /api/disable stops a running controller with zero torque and no fault, keeps
    the torque at zero even if a controller runs, and POST /api/enable re-arms it"""
    tc, hub = api.tc, api.hub
    ok(tc.post("/api/presets/fig4b"))
    wait_until(lambda: np.any(np.abs(hub.client.window(100)["tau_m_applied_Nm"]) > 0.05), timeout_s=20,
               what="torque applied by fig4b", describe=lambda: status(api))
    st = ok(tc.post("/api/disable"))
    assert st["enabled"] is False and st["mode"] == "idle" and st["fault"]["bits"] == 0
    assert hub.loop_status()["backend_state"] == "safe_stopped"
    recs = records_from(api, hub.seg.write_count, 100)
    assert np.all(recs["tau_m_applied_Nm"] == 0.0) and np.all(recs["fault"] == 0)
    # disabled: a controller may run, but no torque reaches the actuator
    ok(tc.post("/api/sim/reset", json={"q0_rad": 0.0}))
    assert ok(tc.put("/api/mode", json={"mode": "position"}))["enabled"] is False
    recs = records_from(api, hub.seg.write_count, 200)
    assert np.all(recs["mode"] == 1) and np.any(np.abs(recs["tau_m_Nm"]) > 0.05)
    assert np.all(recs["tau_m_applied_Nm"] == 0.0)
    ok(tc.put("/api/mode", json={"mode": "idle"}))
    st = ok(tc.post("/api/enable"))
    assert st["enabled"] is True and st["mode"] == "idle" and st["fault"]["bits"] == 0  # enabling starts nothing
    assert hub.loop_status()["backend_state"] == "active"
    ok(tc.post("/api/sim/reset", json={"q0_rad": 0.0}))
    ok(tc.put("/api/mode", json={"mode": "position"}))
    seq = hub.seg.write_count
    recs = records_from(api, seq, 400)
    assert np.any(np.abs(recs["tau_m_applied_Nm"]) > 0.05)
    # the command clamped reaches the actuator; where it does not, an engagement's torque-rate
    # limit held it (50 ms after the mode's entry and after the approach's end, at most
    # 100 N·m/s · 0.5 ms per tick)
    held = np.abs(recs["tau_m_applied_Nm"] - np.clip(recs["tau_m_Nm"], -8.0, 8.0)) > 1e-9
    steps = np.abs(np.diff(recs["tau_m_applied_Nm"]))
    assert np.all(steps[held[1:]] <= 100.0 * 0.0005 + 1e-12)
    assert np.count_nonzero(held) <= 200


def test_enable_is_refused_while_faulted_and_disable_is_not(api):
    """test that POST /api/enable answers 409 while a fault is latched and POST /api/disable is
    accepted, both keeping the fault"""
    tc = api.tc
    estop(api)
    refused_409(tc.post("/api/enable"), "fault latched", "ESTOP")
    st = ok(tc.post("/api/disable"))
    assert st["enabled"] is False and st["fault"]["names"] == ["ESTOP"]
    assert status(api)["fault"]["names"] == ["ESTOP"]
    assert ok(tc.post("/api/fault/clear"))["fault"]["bits"] == 0
    assert ok(tc.post("/api/enable"))["enabled"] is True


# -- mode ----------------------------------------------------------------------------------

def test_mode_answers(api):
    """test that PUT /api/mode switches the mode, refuses bad bodies (422), a latched fault (409)
    and a link outside the position limits (409) without latching"""
    tc, hub = api.tc, api.hub
    ok(tc.post("/api/sim/reset", json={"q0_rad": 0.0}))
    assert ok(tc.put("/api/mode", json={"mode": "force"}))["mode"] == "force"
    assert hub.loop_status()["mode"] == "force"
    assert ok(tc.put("/api/mode", json={"mode": "idle"}))["mode"] == "idle"
    invalid_422(tc.put("/api/mode", json={"mode": "fast"}), ["body", "mode"])
    invalid_422(tc.put("/api/mode", json={}), ["body", "mode"])
    invalid_422(tc.put("/api/mode", json={"mode": "idle", "extra": 1}), ["body", "extra"])
    estop(api)
    refused_409(tc.put("/api/mode", json={"mode": "position"}), "ESTOP")
    assert status(api)["mode"] == "idle"
    ok(tc.post("/api/fault/clear"))
    # the link falls past the +3 rad limit from 2.9 rad (idle, under its weight)
    ok(tc.post("/api/sim/reset", json={"q0_rad": 2.9}))
    wait_until(lambda: tc.get("/api/state").json()["q_rad"] > 3.05, timeout_s=30, what="the link beyond +3 rad",
               describe=lambda: tc.get("/api/state").json())
    refused_409(tc.put("/api/mode", json={"mode": "position"}), "outside the position limits")
    st = status(api)
    assert st["mode"] == "idle" and st["fault"]["bits"] == 0  # refused, nothing latched
    ok(tc.post("/api/sim/reset", json={"q0_rad": 0.0}))
    assert ok(tc.put("/api/mode", json={"mode": "position"}))["mode"] == "position"


# -- parameters, reference -----------------------------------------------------------------

def test_params_refused_while_faulted(api):
    """test that PATCH /api/params answers 409 while a fault is latched and the value stays"""
    tc, hub = api.tc, api.hub
    estop(api)
    refused_409(tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.05}}), "fault latched")
    assert hub.loop_status()["config"]["position.rho_Nm"] == api.initial_params["position.rho_Nm"]


def test_reference_answers(api):
    """test that PUT /api/reference applies each reference type (read back), refuses bad ones field
    by field (422) and while faulted (409)"""
    tc, hub = api.tc, api.hub
    for kind, ref in (("position", {"type": "sine", "amplitude": 0.05, "frequency_hz": 0.5}),
                      ("position", {"type": "step", "amplitude": 0.1, "t0_s": 0.5, "rise_s": 0.2}),
                      ("force", {"type": "constant", "value": 1.5}),
                      ("position", {"type": "waypoints", "points": [[0, 0], [1, 0.1], [2, 0]], "period_s": 2.0})):
        r = ok(tc.put("/api/reference", json={"kind": kind, "reference": ref}))
        assert r == {"applied": True, "kind": kind, "reference": ref}
        published = hub.loop_status()["reference"][kind]
        assert {k: published[k] for k in ref} == ref, published
    before = hub.loop_status()["reference"]
    invalid_422(tc.put("/api/reference", json={"kind": "position", "reference": {"type": "zigzag"}}),
                ["body", "reference"])
    invalid_422(tc.put("/api/reference", json={"kind": "torque", "reference": {"type": "constant", "value": 0}}),
                ["body", "kind"])
    invalid_422(tc.put("/api/reference", json={"kind": "position"}), ["body", "reference"])
    invalid_422(tc.put("/api/reference", json={"kind": "position",
                                               "reference": {"type": "sine", "amplitude": "big", "frequency_hz": 1}}))
    # a reference whose derivatives overflow (a preview of it answered 500) is refused at its field
    for ref, field in (({"type": "sine", "amplitude": 1.0, "frequency_hz": 1e100}, "frequency_hz"),
                       ({"type": "step", "amplitude": 0.1, "rise_s": 1e-80}, "rise_s")):
        for method, path in (("POST", "/api/reference/preview"), ("PUT", "/api/reference")):
            invalid_422(tc.request(method, path, json={"kind": "position", "reference": ref}),
                        ["body", "reference", field])
    for duration in (-1, True, "2"):
        invalid_422(tc.post("/api/reference/preview", json={"kind": "position", "duration_s": duration,
                                                            "reference": {"type": "constant", "value": 0}}),
                    ["body", "duration_s"])
    estop(api)
    refused_409(tc.put("/api/reference", json={"kind": "position", "reference": {"type": "constant", "value": 0.2}}),
                "fault latched")
    assert hub.loop_status()["reference"] == before


# -- presets -------------------------------------------------------------------------------

def test_preset_answers(api):
    """test that POST /api/presets/{name} loads a preset with settings (read back), answers 404 for
    an unknown one, 422 for a bad setting and 409 while faulted"""
    tc, hub = api.tc, api.hub
    st = ok(tc.post("/api/presets/fig4b", json={"settings": {"rho": 0.04}}))
    assert st["preset"]["name"] == "fig4b" and st["mode"] == "position"
    assert hub.loop_status()["config"]["position.rho_Nm"] == 0.04
    r = tc.post("/api/presets/fig9z")
    assert r.status_code == 404 and "fig4b" in r.json()["detail"]
    invalid_422(tc.post("/api/presets/fig4b", json={"settings": {"no_such_setting": 1}}), ["body", "settings"])
    invalid_422(tc.post("/api/presets/fig4b", json={"settings": {"rho": [1]}}))
    # settings are held to the bounds of the bodies they change (a reference, a disturbance, a gain)
    for setting, value in (("reference.amplitude", 1e4), ("disturbances.0.sample_hz", 1e6), ("g_smc", 5000),
                           ("weight_kg", 11)):
        invalid_422(tc.post("/api/presets/fig4b", json={"settings": {setting: value}}), ["body", "settings", setting])
    assert hub.loop_status()["config"]["position.rho_Nm"] == 0.04  # unchanged by the refusals
    estop(api)
    refused_409(tc.post("/api/presets/fig6a"), "fault latched")
    loop = hub.loop_status()
    assert (loop["preset"] or {}).get("name") != "fig6a" and loop["config"]["position.rho_Nm"] == 0.04


# -- simulator -----------------------------------------------------------------------------

def test_sim_answers(api):
    """test that every simulator endpoint refuses invalid bodies (422) changing nothing, and that
    simulator controls work while faulted (to bring the link back)"""
    tc = api.tc
    before = ok(tc.get("/api/sim"))
    for method, path, body, loc in (
            ("PUT", "/api/sim/weight", {"weight_kg": 11}, ["body", "weight_kg"]),
            ("PUT", "/api/sim/weight", {"weight_kg": -0.1}, ["body", "weight_kg"]),
            ("PUT", "/api/sim/weight", {}, ["body", "weight_kg"]),
            ("PUT", "/api/sim/weight", {"weight_kg": True}, ["body", "weight_kg"]),  # not 1.0
            ("PUT", "/api/sim/weight", {"weight_kg": "0.3"}, ["body", "weight_kg"]),
            ("POST", "/api/sim/reset", {"q0_rad": False}, ["body", "q0_rad"]),
            ("POST", "/api/sim/disturbances", {"type": "earthquake"}, ["body"]),
            ("POST", "/api/sim/disturbances", {"type": "step", "torque_Nm": "x", "t0_s": 0, "t1_s": 1},
             ["body", "torque_Nm"]),
            ("POST", "/api/sim/disturbances", {"type": "step", "t0_s": 1, "t1_s": 0.5}, ["body"]),  # t1 before t0
            ("PUT", "/api/sim/environment", {"type": "wall", "height": 1}, ["body", "height"]),
            ("PUT", "/api/sim/environment", {"type": "moon"}, ["body"]),
            ("POST", "/api/sim/reset", {"q0_rad": 4.0}, ["body", "q0_rad"]),
            ("POST", "/api/sim/reset", {"q0_rad": 3.1}, ["body", "q0_rad"]),  # within ±π, outside the ±3 rad limits
            ("PUT", "/api/sim/human", {"q_rad": 7}, ["body", "q_rad"]),
            ("PUT", "/api/sim/human", {}, ["body", "q_rad"]),
            ("PUT", "/api/sim/human", {"q_rad": True}, ["body", "q_rad"])):
        invalid_422(tc.request(method, path, json=body), loc)
    after = ok(tc.get("/api/sim"))
    assert {k: after[k] for k in ("weight_kg", "environment", "disturbances")} == \
        {k: before[k] for k in ("weight_kg", "environment", "disturbances")}
    estop(api)
    ok(tc.post("/api/sim/reset", json={"q0_rad": 0.5}))
    wait_until(lambda: abs(tc.get("/api/state").json()["q_true_rad"] - 0.5) < 0.05, timeout_s=10,
               what="the link reset to 0.5 rad while faulted", describe=lambda: tc.get("/api/state").json())
    assert ok(tc.put("/api/sim/weight", json={"weight_kg": 0.2}))["weight_kg"] == 0.2
    assert status(api)["fault"]["names"] == ["ESTOP"]  # still latched


# -- control lease -------------------------------------------------------------------------

def test_control_lease_answers(api):
    """test that GET /api/control describes the lease, take needs a valid client id (422) and
    release by a non-holder changes nothing"""
    tc = api.tc
    assert ok(tc.get("/api/control")) == {"holder": None, "since": None, "you": None, "you_hold": False}
    invalid_422(tc.post("/api/control/take"), ["header", "x-sealab-client"])
    invalid_422(tc.post("/api/control/take", headers={"X-SEALab-Client": "x"}))  # too short
    assert ok(tc.post("/api/control/take", headers=CLIENT_A))["you_hold"] is True
    d = ok(tc.get("/api/control", headers=CLIENT_B))
    assert d["holder"] == "panel-a" and d["you"] == "panel-b" and d["you_hold"] is False and d["since"] > 0
    refused_409(tc.put("/api/mode", json={"mode": "idle"}, headers=CLIENT_B), "take over")
    assert ok(tc.post("/api/control/release", headers=CLIENT_B))["holder"] == "panel-a"
    assert ok(tc.post("/api/control/release", headers=CLIENT_A))["holder"] is None


# -- recordings ----------------------------------------------------------------------------

def test_recording_answers(api):
    """test that the recordings endpoints answer 409 without a running recording, 422 for bad names
    and an empty annotation, 404 for a missing file, and 409 (file kept) for deleting the running
    one"""
    tc = api.tc
    refused_409(tc.post("/api/recordings/stop"), "not recording")
    refused_409(tc.post("/api/recordings/annotate", json={"text": "hello"}), "not recording")
    invalid_422(tc.post("/api/recordings/start", json={"name": "///"}), ["body", "name"])
    invalid_422(tc.post("/api/recordings/start", json={"name": ""}), ["body", "name"])
    invalid_422(tc.post("/api/recordings/start", json={}), ["body", "name"])
    invalid_422(tc.post("/api/recordings/start", json={"name": "ok", "colour": "red"}), ["body", "colour"])
    r = tc.get("/api/recordings/missing.mcap")
    assert r.status_code == 404 and "missing.mcap" in r.json()["detail"]
    assert tc.delete("/api/recordings/missing.mcap").status_code == 404
    assert ok(tc.get("/api/recordings")) == {"active": None, "recordings": []}
    name = ok(tc.post("/api/recordings/start", json={"name": "running"}))["name"]
    assert name == "running.mcap"
    invalid_422(tc.post("/api/recordings/annotate", json={"text": ""}), ["body", "text"])
    refused_409(tc.delete(f"/api/recordings/{name}"), "running")
    assert (api.recordings_dir / name).is_file()
    listed = ok(tc.get("/api/recordings"))
    assert listed["active"] == name and [x["name"] for x in listed["recordings"]] == [name]
    assert listed["recordings"][0]["recording"] is True
    # a second recording with the same name gets a new file name
    stop = ok(tc.post("/api/recordings/stop"))
    assert stop["name"] == name and stop["recording"] is False
    assert ok(tc.post("/api/recordings/start", json={"name": "running"}))["name"] == "running-2.mcap"
    ok(tc.post("/api/recordings/stop"))
    for n in (name, "running-2.mcap"):
        assert ok(tc.delete(f"/api/recordings/{n}")) == {"deleted": n}
    assert ok(tc.get("/api/recordings"))["recordings"] == []


# -- experiments ---------------------------------------------------------------------------

@pytest.mark.parametrize("body,loc,words", [
    ({"preset": "fig9z"}, ["body", "preset"], "unknown preset"),
    ({"preset": "fig6a", "mode": "force"}, ["body"], "not both"),
    ({"mode": "position"}, ["body"], "needs at least"),
    ({"preset": "fig6a", "duration_s": 0}, ["body", "duration_s"], ""),
    ({"preset": "fig6a", "duration_s": 4000}, ["body", "duration_s"], ""),
    ({"preset": "fig6a", "record": False, "duration_s": 31}, ["body"], "at most 30 s"),
    ({"preset": "fig6a", "settings": {"no_such_setting": 1}}, ["body", "settings"], "no_such_setting"),
    ({"preset": "fig6a", "settings": {"rho": 5.0}}, ["body", "settings", "rho"], "less than or equal to 2"),
    ({"preset": "fig4b", "settings": {"disturbances.0.t1_s": 1e5}}, ["body", "settings", "disturbances.0.t1_s"],
     "samples"),
    ({"mode": "position", "reference": {"type": "zigzag"}}, ["body", "reference"], "zigzag"),
    ({"mode": "position", "reference": {"type": "constant"}, "gains": {"nominal.k": -1.0}}, ["body", "gains"], ""),
    ({"preset": "fig6a", "speed": 2}, ["body", "speed"], ""),
    ({"preset": "fig6a", "duration_s": True}, ["body", "duration_s"], ""),  # not 1 s
    ({"preset": "fig6a", "record": 0}, ["body", "record"], ""),
    ({"preset": "fig6a", "wait": "no"}, ["body", "wait"], ""),
])
def test_experiment_invalid_bodies(api, body, loc, words):
    """test that POST /api/experiments answers 422 at the offending field for a bad body and starts no run"""
    tc = api.tc
    n_runs = len(ok(tc.get("/api/experiments")))
    detail = invalid_422(tc.post("/api/experiments", json=body), loc)
    assert words in detail[0]["msg"], detail
    assert len(ok(tc.get("/api/experiments"))) == n_runs and status(api)["preset"] is None


@pytest.mark.slow
def test_experiment_refused_while_faulted_or_busy_and_polled(api):
    """test that POST /api/experiments answers 409 while a fault is latched or another run is going,
    and a run started with wait=false can be polled to done"""
    tc = api.tc
    r = tc.get("/api/experiments/0000-nope")
    assert r.status_code == 404 and "0000-nope" in r.json()["detail"]
    n_runs = len(ok(tc.get("/api/experiments")))
    estop(api)
    refused_409(tc.post("/api/experiments", json={"preset": "fig6a", "duration_s": 1, "record": False}),
                "fault latched", "ESTOP")
    assert len(ok(tc.get("/api/experiments"))) == n_runs  # no run was started
    ok(tc.post("/api/fault/clear"))
    run = ok(tc.post("/api/experiments", json={"preset": "fig6a", "duration_s": 1.5, "record": False, "wait": False}))
    assert run["state"] in ("starting", "running") and run["metrics"] is None
    refused_409(tc.post("/api/experiments", json={"preset": "fig6b", "duration_s": 1, "record": False}),
                "already running")
    done = wait_until(lambda: (g := tc.get(f"/api/experiments/{run['id']}").json())["state"] not in
                      ("starting", "running") and g, timeout_s=60, what="the experiment finishing",
                      describe=lambda: tc.get(f"/api/experiments/{run['id']}").json())
    assert done["state"] == "done" and done["progress"] == 1.0 and done["error"] is None, done
    assert done["samples"] == 3000 and done["drops"] == 0 and done["metrics"]["rms_error"] > 0
    assert done["finished_at"] >= done["started_at"]
    runs = ok(tc.get("/api/experiments"))
    assert runs[0]["id"] == run["id"] and len(runs) == n_runs + 1
    assert "scenario" not in runs[0]  # the public view


@pytest.mark.parametrize("path,body,loc", [
    ("/api/sim/environment", {"type": "wall", "q_wall_rad": "near"}, ["body", "q_wall_rad"]),
    ("/api/sim/environment", {"type": "wall", "stiffness_Nm_rad": -5.0}, ["body", "stiffness_Nm_rad"]),
    ("/api/sim/environment", {"type": "wall", "side": True}, ["body", "side"]),
    ("/api/sim/environment", {"type": "human", "stiffness_Nm_rad": "stiff"}, ["body", "stiffness_Nm_rad"]),
    ("/api/sim/environment", {"type": "human", "amplitudes_rad": [0.1, 0.2], "frequencies_hz": [1.0]}, ["body"]),
    ("/api/sim/environment", {"type": "human", "phases_rad": [0.0, 1e4]}, ["body", "phases_rad", 1]),
    ("/api/sim/disturbances", {"type": "step", "torque_Nm": 0.1, "t0_s": "now", "t1_s": 1}, ["body", "t0_s"]),
    ("/api/sim/disturbances", {"type": "random", "t0_s": 0, "t1_s": 5000, "sample_hz": 1000}, ["body"]),
    ("/api/sim/disturbances", {"type": "set", "items": [{"type": "step", "torque_Nm": 1e3}]},
     ["body", "items", 0, "torque_Nm"]),
])
def test_ill_typed_simulator_fields_are_refused(api, path, body, loc):
    """test that an environment or disturbance with an ill-typed or out-of-range field is refused
    with 422 at that field and breaks nothing in the loop"""
    tc = api.tc
    before = ok(tc.get("/api/sim"))
    r = tc.request("PUT" if path.endswith("environment") else "POST", path, json=body)
    try:
        invalid_422(r, loc)
        assert {k: ok(tc.get("/api/sim"))[k] for k in ("environment", "disturbances")} == \
            {k: before[k] for k in ("environment", "disturbances")}
    finally:
        # whatever was accepted must not latch a fault in the loop
        recs = records_from(api, api.hub.seg.write_count, 50)
        assert np.all(recs["fault"] == 0), status(api)["fault"]


@pytest.mark.parametrize("q0_rad", [0.5, -0.5])
def test_position_switch_in_the_tick_of_a_sim_reset_holds_the_link(api, q0_rad):
    """test that position control switched on in the tick of a simulator reset holds the link at the reset angle"""
    tc, hub = api.tc, api.hub
    ok(tc.put("/api/reference", json={"kind": "position", "reference": {"type": "constant", "value": q0_rad}}))
    seq0 = hub.seg.write_count
    # both in one command: applied in the same tick, whatever the machine's timing (velocity
    # filters that kept the jump made the reference blend swing the link ~1.5 rad off)
    hub.command({"ops": [{"op": "sim", "action": "reset", "q0_rad": q0_rad}, {"op": "mode", "mode": "position"}]})
    recs = records_from(api, seq0, 2000)
    recs = recs[recs["mode"] == 1]
    assert recs.size >= 1900 and np.all(recs["fault"] == 0)
    assert np.max(np.abs(recs["q_true_rad"] - q0_rad)) < 0.01, np.max(np.abs(recs["q_true_rad"] - q0_rad))
