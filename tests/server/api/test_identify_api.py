"""Identification through the REST API on a real control process in real time (short
excitations): run, Bode data, use as nominal, profiles, the e-stop, field-level refusals."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from server.recording.mcap_io import load_recording
from server.testing.waiting import wait_until
from tests.image_checks import check_figure
from tests.state_helpers import api_rig

SHORT = {"excitation": {"duration_s": 4.0, "f0_hz": 2.0, "amplitude": 0.6}, "validation_s": 1.5}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    base = tmp_path_factory.mktemp("identify")
    rec_dir = base / "recordings"
    rec_dir.mkdir()
    mp = pytest.MonkeyPatch()
    mp.setenv("SEALAB_PROFILES", str(base / "profiles"))
    try:
        with api_rig(rec_dir) as r:
            yield r
    finally:
        mp.undo()


def _wait(tc, run_id: str, states=("done", "failed"), timeout_s: float = 60.0) -> dict:
    return wait_until(lambda: (r := tc.get(f"/api/identify/{run_id}").json())["state"] in states and r,
                      timeout_s=timeout_s, what=f"identification {run_id} in {states}",
                      describe=lambda: tc.get(f"/api/identify/{run_id}").json())


@pytest.mark.slow
def test_identify_records_fits_and_its_fit_becomes_the_nominal_and_a_profile(rig, tmp_path):
    """test that a short identification runs through the API (progress, recording with the spec),
    gives Bode data with the model over it, becomes the loop's nominal in one call (logged as a
    parameter change) and a model profile that lists, loads and deletes; `sealab report` reads it"""
    tc = rig.tc
    r = tc.post("/api/identify", json={"spec": SHORT, "name": "ident-api"})
    assert r.status_code == 200, r.text
    run = _wait(tc, r.json()["id"])
    assert run["state"] == "done", (run.get("error"), run)
    fit = run["result"]["fit"]
    assert fit["params"]["k"] == pytest.approx(53.2, rel=0.03)
    frf = tc.get(f"/api/identify/{run['id']}/frf").json()
    assert {"theta", "q", "tau_s"} <= set(frf["frfs"]) and "model_mag_db" in frf["frfs"]["theta"]
    rec = load_recording(rig.recordings_dir / run["recording"])
    assert rec.config["identification"]["excitation"]["duration_s"] == 4.0
    r = tc.post(f"/api/identify/{run['id']}/nominal", json={"save_as": "my-sea"})
    assert r.status_code == 200, r.text
    cfg = rig.hub.loop_status()["config"]
    assert cfg["nominal.k"] == pytest.approx(fit["params"]["k"])
    names = [p["name"] for p in tc.get("/api/profiles").json()]
    assert "my-sea" in names
    prof = tc.get("/api/profiles/my-sea").json()
    assert prof["kind"] == "model" and prof["source"]["kind"] == "identification"
    # back to the paper's nominal with a typed model, then the profile again
    assert tc.put("/api/nominal", json={"model": {"J_m": 8.8e-4, "J_l": 1.6e-3, "k": 56.0}}).status_code == 200
    assert rig.hub.loop_status()["config"]["nominal.k"] == 56.0
    assert tc.post("/api/profiles/my-sea/load").status_code == 200
    assert rig.hub.loop_status()["config"]["nominal.k"] == pytest.approx(fit["params"]["k"])
    assert tc.delete("/api/profiles/my-sea").status_code == 200
    assert tc.get("/api/profiles/my-sea").status_code == 404
    assert tc.put("/api/nominal", json={"model": {"J_m": 8.8e-4, "J_l": 1.6e-3, "k": 56.0}}).status_code == 200
    out = subprocess.run([sys.executable, "-m", "server.cli", "report", str(rig.recordings_dir / run["recording"]),
                          "--json", "--plot", str(tmp_path / "bode.png")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["metrics"]["k"] == pytest.approx(fit["params"]["k"], rel=1e-9)
    # magnitude, phase, coherence of the three plant responses (C0's coherent band is the narrowest)
    partly = ("C0", 0.4)
    check_figure(tmp_path / "bode.png", panels=[["C0", "C1", "C2"], [partly, "C1", "C2"], [partly, "C1", "C2"]])


@pytest.mark.slow
def test_estop_during_identification_stops_it_with_zero_torque_and_a_readable_recording(rig):
    """test that an e-stop during the excitation fails the run, leaves zero torque and a recording
    that reads back"""
    tc = rig.tc
    spec = {"excitation": {"duration_s": 10.0, "f0_hz": 2.0}, "validation_s": 0.0}
    run = tc.post("/api/identify", json={"spec": spec, "name": "ident-estop"}).json()
    wait_until(lambda: (r := tc.get(f"/api/identify/{run['id']}").json())["state"] == "running"
               and r["progress"] > 0.1, timeout_s=30, what="the excitation running")
    assert tc.post("/api/estop").status_code == 200
    done = _wait(tc, run["id"])
    assert done["state"] == "failed" and "fault" in done["error"]
    latest = rig.hub.client.window(20000)  # 10 s: the failed run's end (the recording closed) can take seconds
    first = int(np.nonzero(latest["fault"])[0][0])
    assert first > 0 and abs(latest["tau_m_applied_Nm"][first - 1]) > 0  # it was running until then
    assert np.all(latest["tau_m_applied_Nm"][first:] == 0.0)  # zero from the tick that latched on
    rec = load_recording(rig.recordings_dir / done["recording"])
    faulted = rec.records[rec.records["fault"] != 0]
    assert faulted.size and np.all(faulted["tau_m_applied_Nm"] == 0.0)
    assert tc.post("/api/fault/clear").status_code == 200


@pytest.mark.parametrize("spec, loc", [
    ({"excitation": {"f0_hz": -1.0}}, ["body", "spec", "excitation", "f0_hz"]),
    ({"excitation": {"f1_hz": 999.0, "f0_hz": 1000.0}}, ["body", "spec", "excitation", "f1_hz"]),
    ({"excitation": {"amplitude": 9.0}}, ["body", "spec", "excitation", "amplitude"]),
    ({"excitation": {"duration_s": 0.5}}, ["body", "spec", "excitation", "duration_s"]),
])
def test_bad_identification_settings_get_field_level_422s_and_nothing_starts(rig, spec, loc):
    """test that a negative band, f1 not above f0 / above Nyquist, an amplitude beyond the torque
    limit and a too short excitation are refused at their field, and nothing starts"""
    before = len(rig.app.state.identification.runs)
    r = rig.tc.post("/api/identify", json={"spec": spec})
    assert r.status_code == 422, r.text
    assert loc in [d["loc"] for d in r.json()["detail"]], r.json()
    assert len(rig.app.state.identification.runs) == before


def test_nan_amplitude_and_nyquist_are_refused_at_their_field(rig):
    """test that a NaN amplitude (a JSON NaN literal) and f1 at the loop's Nyquist frequency get 422s
    naming the field"""
    r = rig.tc.post("/api/identify/preview", content='{"excitation": {"amplitude": NaN}}',
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and any(d["loc"][-1] == "amplitude" for d in r.json()["detail"]), r.text
    r = rig.tc.post("/api/identify", json={"spec": {"excitation": {"f1_hz": 1000.0}}})
    assert r.status_code == 422
    assert [d["loc"] for d in r.json()["detail"]] == [["body", "spec", "excitation", "f1_hz"]], r.json()
    assert "Nyquist" in r.json()["detail"][0]["msg"]


POSITION = {"injection": "position", "validation_s": 1.5,
            "excitation": {"duration_s": 4.0, "f0_hz": 2.0, "f1_hz": 20.0, "amplitude": 0.02}}


@pytest.mark.slow
def test_a_position_reference_identification_gives_its_closed_loop_and_refuses_use_as_nominal_without_a_fit(
        rig, tmp_path):
    """test that a position-reference identification through the API ends done (no analysis error)
    with the closed loop q_des → q and its −3 dB bandwidth, no fit and its reason; "use as nominal"
    is refused with that reason (409) and the nominal stays; `sealab report` of its recording prints
    the bandwidth and draws the Bode figure"""
    tc = rig.tc
    tc.post("/api/fault/clear")  # (a test before may have left one)
    before = rig.hub.loop_status()["config"]["nominal.k"]
    r = tc.post("/api/identify", json={"spec": POSITION, "name": "ident-position"})
    assert r.status_code == 200, r.text
    run = _wait(tc, r.json()["id"])
    assert run["state"] == "done", (run.get("error"), run)
    res = run["result"]
    assert res["fit"] is None and res["fit_reason"]
    assert 5.0 < res["bandwidths_hz"]["position"] < 20.0
    frf = tc.get(f"/api/identify/{run['id']}/frf").json()
    assert "position" in frf["frfs"] and "model_mag_db" not in frf["frfs"]["theta"]
    r = tc.post(f"/api/identify/{run['id']}/nominal", json={})
    assert r.status_code == 409 and "no two-mass fit" in r.json()["detail"], r.text
    assert rig.hub.loop_status()["config"]["nominal.k"] == before
    out = subprocess.run([sys.executable, "-m", "server.cli", "report", str(rig.recordings_dir / run["recording"]),
                          "--json", "--plot", str(tmp_path / "bode.png")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["metrics"]["bandwidth_position_hz"] == pytest.approx(res["bandwidths_hz"]["position"], rel=1e-9)
    assert "k" not in rep["metrics"] and rep["injection"] == "position"
    # the three plant responses and the closed loop (C3, the widest line) drawn across the band
    check_figure(tmp_path / "bode.png", panels=[["C0", "C1", "C2", "C3"], ["C1", "C2", "C3"], ["C2", "C3"]])


def test_a_position_chirp_to_200_hz_is_refused_naming_the_torque_limit_and_the_torque_it_needs(rig):
    """test that the preview of a position-reference chirp to 200 Hz says what it needs (N·m) against
    the torque limit, and a run of it is refused at the amplitude with that message, nothing started"""
    spec = {"injection": "position", "excitation": {"amplitude": 0.02, "f1_hz": 200.0, "duration_s": 10.0}}
    pv = rig.tc.post("/api/identify/preview", json=spec).json()
    msg = pv["problems"]["excitation.amplitude"]
    assert not pv["ok"] and "8 N·m torque limit" in msg and f"about {pv['peak_torque_Nm']:.3g} N·m" in msg, pv
    before = len(rig.app.state.identification.runs)
    r = rig.tc.post("/api/identify", json={"spec": spec})
    assert r.status_code == 422
    assert [d["msg"] for d in r.json()["detail"] if d["loc"][-1] == "amplitude"] == [msg]
    assert len(rig.app.state.identification.runs) == before
