"""The oscilloscope's REST API (/api/scope) against a real control process: ring windows equal
to the ring's own records, statistics equal to numpy's, triggers exact to the tick, captures
as MCAP files read back with the mcap library, kept across a restart of ``sealab serve`` (a
new process on the same folders)."""

from __future__ import annotations

import io
import json
import struct
import threading
import time

import numpy as np
import pytest

from control_core.metrics import step_metrics
from server.testing.waiting import wait_until
from tests.state_helpers import ApiRig, api_rig, ok, reset_api_rig, ring_records

RATE_HZ = 2000.0


@pytest.fixture(scope="module")
def api(tmp_path_factory) -> ApiRig:
    base = tmp_path_factory.mktemp("scope")
    rec_dir = base / "lab" / "recordings"
    rec_dir.mkdir(parents=True)
    with api_rig(rec_dir) as rig:
        try:
            yield rig
        finally:
            rig.app.state.scope.close()


@pytest.fixture
def rig(api) -> ApiRig:
    """The rig, clean, with no trigger armed."""
    api.app.state.scope.disarm()
    reset_api_rig(api)
    return api


def decode_binary(data: bytes) -> tuple[dict, np.ndarray]:
    """A binary range answer (docs/scope.md): its header and the float64 arrays after it."""
    (n,) = struct.unpack_from("<I", data, 0)
    meta = json.loads(data[4:4 + n])
    off = 4 + n + (-(4 + n)) % 8
    return meta, np.frombuffer(data, "<f8", offset=off)


def wait_status(tc, state: str, timeout_s: float = 20.0) -> dict:
    return wait_until(lambda: (s := tc.get("/api/scope/status").json())["state"] == state and s,
                      timeout_s=timeout_s, what=f"scope {state}", describe=lambda: tc.get("/api/scope/status").json())


def hold_position(rig: ApiRig) -> None:
    """Position mode, the approach done and the reference still (its last 200 samples equal)."""
    ok(rig.tc.put("/api/mode", json={"mode": "position"}))
    wait_until(lambda: rig.tc.get("/api/status").json()["approach"]["phase"] == "run"
               and np.ptp(rig.hub.seg.window(200)["q_des_rad"]) == 0, timeout_s=20, what="holding position",
               describe=lambda: (rig.tc.get("/api/status").json()["approach"],
                                 rig.hub.seg.window(200)["q_des_rad"][-3:]))


def test_range_answers_the_rings_samples_at_full_rate_and_min_max_per_bucket(rig):
    """test that a ring window at full rate is the ring's records exactly (JSON and binary), and a
    decimated one is numpy's min/max per bucket of them, derived signals included"""
    tc, seg = rig.tc, rig.hub.seg
    seq0 = max(1, seg.write_count - 3000)  # from the past where the ring has it
    recs = ring_records(seg, seq0, 3000)
    q = {"signals": "q_rad,tau_s_Nm,e_q_rad", "seq0": seq0, "seq1": seq0 + 3000, "max_points": 5000}
    r = ok(tc.get("/api/scope/range", params=q))
    assert r["meta"]["samples"] == 3000 and not r["meta"]["decimated"] and r["meta"]["seq0"] == seq0
    assert r["seq"] == recs["seq"].tolist() and r["t_s"] == recs["t_s"].tolist()
    assert r["values"]["q_rad"] == recs["q_rad"].tolist()
    assert r["values"]["e_q_rad"] == (recs["q_des_rad"] - recs["q_rad"]).tolist()
    b = tc.get("/api/scope/range", params={**q, "format": "binary"})
    assert b.headers["content-type"] == "application/octet-stream"
    meta, arr = decode_binary(b.content)
    assert meta["samples"] == 3000 and arr.size == 3000 * 5
    t, seq, qv = arr[:3000], arr[3000:6000], arr[6000:9000]
    assert np.array_equal(t, recs["t_s"]) and np.array_equal(seq, recs["seq"]) and np.array_equal(qv, recs["q_rad"])
    d = ok(tc.get("/api/scope/range", params={**q, "max_points": 300}))
    assert d["meta"]["decimated"] and d["meta"]["ticks_per_bucket"] == 10 and d["meta"]["buckets"] == 300
    blocks = recs["tau_s_Nm"].reshape(300, 10)
    assert d["values"]["tau_s_Nm"]["min"] == blocks.min(axis=1).tolist()
    assert d["values"]["tau_s_Nm"]["max"] == blocks.max(axis=1).tolist()
    assert d["seq"] == recs["seq"][::10].tolist()
    # the newest seconds by default, bounded by what the ring holds
    last = ok(tc.get("/api/scope/range", params={"signals": "q_rad", "last_s": 0.5, "max_points": 2}))
    assert last["meta"]["samples"] == 1000 and last["meta"]["newest_seq"] >= last["meta"]["seq1"] - 1
    assert last["meta"]["oldest_seq"] == max(0, last["meta"]["newest_seq"] - seg.capacity + 2)


def test_bad_range_requests_are_refused_field_by_field(rig):
    """test that unknown signals, a bad source, an empty range and crafted file names are refused"""
    tc = rig.tc
    r = tc.get("/api/scope/range", params={"signals": "q_rad,nope"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "signals"]
    r = tc.get("/api/scope/range", params={"signals": "q_rad", "seq0": 10, "seq1": 5})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "seq1"]
    assert tc.get("/api/scope/range", params={"signals": "q_rad", "source": "file:x"}).status_code == 422
    assert tc.get("/api/scope/range", params={"signals": "q_rad", "source": "capture:../x.mcap"}).status_code == 422
    assert tc.get("/api/scope/range", params={"signals": "q_rad", "source": "capture:..x.mcap"}).status_code == 400
    assert tc.get("/api/scope/range", params={"signals": "q_rad", "source": "recording:x.txt"}).status_code == 400
    assert tc.get("/api/scope/range", params={"signals": "q_rad", "source": "capture:none.mcap"}).status_code == 404
    r = tc.post("/api/scope/arm", json={"condition": "mode", "source": "q_rad"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body"]
    assert tc.post("/api/scope/arm", json={"length_s": 31}).status_code == 422
    assert tc.get("/api/scope/status").json()["state"] in ("idle", "done")


def test_cursor_statistics_equal_numpy_on_the_same_samples(rig):
    """test that the statistics between two cursors equal numpy's on the ring's samples from A to B
    (both included), with Δt and 1/Δt from their loop times"""
    tc, seg = rig.tc, rig.hub.seg
    ok(tc.post("/api/sim/disturbances", json={"type": "random", "t0_s": 0, "t1_s": 5, "rms_Nm": 0.5}))
    seq0 = seg.write_count + 100
    recs = ring_records(seg, seq0, 2001)
    s = ok(tc.get("/api/scope/stats", params={"signals": "q_rad,tau_dis_Nm,e_q_rad", "seq0": seq0,
                                             "seq1": seq0 + 2001}))
    assert s["samples"] == 2001 and s["dt_s"] == pytest.approx(1.0, abs=1e-9) and s["inv_dt_hz"] == pytest.approx(1.0)
    for name, v in (("q_rad", recs["q_rad"]), ("tau_dis_Nm", recs["tau_dis_Nm"]),
                    ("e_q_rad", recs["q_des_rad"] - recs["q_rad"])):
        st = s["signals"][name]
        assert st["at_a"] == v[0] and st["at_b"] == v[-1]
        assert st["min"] == v.min() and st["max"] == v.max() and st["p2p"] == v.max() - v.min()
        assert st["mean"] == pytest.approx(v.mean(), rel=1e-12, abs=1e-15)
        assert st["rms"] == pytest.approx(np.sqrt(np.mean(v ** 2)), rel=1e-12)
        assert st["std"] == pytest.approx(v.std(), rel=1e-12)
    assert s["signals"]["tau_dis_Nm"]["std"] > 0.1  # the disturbance is there


def test_a_setpoint_trigger_captures_from_the_steps_tick_with_the_pre_trigger_asked(rig):
    """test that a setpoint-change trigger armed before a reference step fires at the tick the step
    has in the ring, the capture holding the asked pre-trigger part, kept as an MCAP file whose
    records (read with the mcap library) are the ring's; its step figures are the metrics' own"""
    from mcap.reader import make_reader

    from server.recording.mcap_io import load_recording

    tc, seg = rig.tc, rig.hub.seg
    hold_position(rig)
    st = ok(tc.post("/api/scope/arm", json={"condition": "setpoint", "source": "q_des_rad", "level": 1e-6,
                                            "pre_fraction": 0.25,
                                            "length_s": 0.8, "mode": "single"}))
    assert st["state"] == "armed" and st["pre_samples"] == 400 and st["post_samples"] == 1200
    armed = st["armed_seq"]
    ok(tc.put("/api/reference", json={"kind": "position", "reference": {"type": "step", "amplitude": 0.1,
                                                                       "t0_s": 0.3}}))
    done = wait_status(tc, "done")
    cap = done["last_capture"]
    recs = ring_records(seg, armed, cap["last_seq"] - armed + 1)
    # the step's tick in the ring: the first sample more than 1 µrad from the one before (the
    # reference blends in from 1e-200 rad first)
    step_seq = int(recs["seq"][np.flatnonzero(np.abs(np.diff(recs["q_des_rad"])) > 1e-6)[0] + 1])
    assert cap["trigger_seq"] == step_seq and not cap["forced"]
    assert cap["pre_samples"] == 400 and cap["samples"] == 1600
    assert cap["first_seq"] == step_seq - 400 and cap["last_seq"] == step_seq + 1199
    # the capture's data through the API: the trigger mark and the samples of the ring
    data = ok(tc.get("/api/scope/range", params={"signals": "q_des_rad", "source": f"capture:{cap['name']}",
                                                "max_points": 5000}))
    assert data["meta"]["trigger"]["seq"] == step_seq and data["meta"]["trigger"]["pre_samples"] == 400
    assert data["seq"][400] == step_seq and data["values"]["q_des_rad"][399] != data["values"]["q_des_rad"][400]
    rig.app.state.scope.wait_written()
    listed = ok(tc.get("/api/scope/captures"))["captures"]
    assert listed[0]["name"] == cap["name"] and listed[0]["saved"]  # the newest first
    raw = tc.get(f"/api/scope/captures/{cap['name']}")
    assert raw.status_code == 200 and raw.content[:8] == b"\x89MCAP0\r\n"
    reader = make_reader(io.BytesIO(raw.content))
    summary = reader.get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert "/sealab/records" in topics and summary.statistics.message_count > 0
    meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert json.loads(meta["sealab.recording"]["capture"])["trigger_seq"] == step_seq
    path = rig.app.state.scope.path_of(cap["name"])
    back = load_recording(path).records
    ring = recs[(recs["seq"] >= cap["first_seq"]) & (recs["seq"] <= cap["last_seq"])]
    assert back.size == ring.size and all(np.array_equal(back[f], ring[f], equal_nan=back[f].dtype.kind == "f")
                                          for f in ring.dtype.names), "the file's records are not the ring's"
    # the step inside the capture: rise time, overshoot and settling by control_core.metrics
    s = ok(tc.get("/api/scope/stats", params={"signals": "q_rad", "source": f"capture:{cap['name']}"}))
    (step,) = [x for x in s["steps"] if x["reference"] == "q_des_rad"]
    resp = step["response"]
    expect = step_metrics(ring["t_s"], ring[resp], float(ring["t_s"][400]), 0.0, 0.1, None)
    assert step["t_step_s"] == float(ring["t_s"][400])
    for k, v in expect.items():
        assert step[k] == (None if np.isnan(v) else pytest.approx(v)), k
    assert step["rise_time"] is not None and step["rise_time"] > 0


def long_poll(tc, **params) -> tuple[dict, float]:
    """A long poll of the status: its answer and how long it took, s."""
    t0 = time.monotonic()
    st = ok(tc.get("/api/scope/status", params=params))
    return st, time.monotonic() - t0


def test_the_status_long_poll_answers_when_a_capture_is_taken_with_the_captures_view(rig):
    """test that a long poll of the status (wait_s, revision) is answered when the trigger fires
    and again when the capture is taken — not at its time-out — with the capture's whole view
    equal to the range answer of the capture; asked with that capture's name it brings no view,
    and asked with the revision it has it times out with the status unchanged"""
    from server.api.routes.scope import ScopeStatusOut

    tc = rig.tc
    hold_position(rig)
    st = ok(tc.post("/api/scope/arm", json={"condition": "setpoint", "source": "q_des_rad", "level": 1e-6,
                                            "pre_fraction": 0.25, "length_s": 0.4, "mode": "single"}))
    rev, seen = st["revision"], []
    ok(tc.put("/api/reference", json={"kind": "position", "reference": {"type": "step", "amplitude": 0.1,
                                                                       "t0_s": 0.3}}))
    view_q = {"signals": "q_des_rad,q_rad,e_q_rad", "max_points": 300}
    while not seen or seen[-1][0]["last_capture"] is None:
        ans, took_s = long_poll(tc, wait_s=10, revision=rev, **view_q)
        assert ans["revision"] != rev and took_s < 8, (ans, took_s)  # a change answered it, not the time-out
        assert ans["view"] is None or ans["last_capture"] is not None
        rev = ans["revision"]
        seen.append((ans, took_s))
        assert len(seen) < 10, seen
    states = [a["state"] for a, _ in seen]
    assert "triggered" in states[:-1], states  # woken by the trigger first (the capture is 0.3 s long after it)
    cap = seen[-1][0]["last_capture"]
    # answered when the capture was taken: the ring had gone on by well under a second since its last tick
    assert cap["last_seq"] <= seen[-1][0]["newest_seq"] < cap["last_seq"] + 2000, (cap, seen[-1][0]["newest_seq"])
    view = seen[-1][0]["view"]
    for a, _ in seen:  # as documented (the OpenAPI schema's model)
        ScopeStatusOut.model_validate(a)
    rng = ok(tc.get("/api/scope/range", params={**view_q, "source": f"capture:{cap['name']}"}))
    assert view == rng and view["meta"]["decimated"] and view["meta"]["trigger"]["seq"] == cap["trigger_seq"]
    assert view["meta"]["samples"] == 800 and view["meta"]["seq0"] == cap["first_seq"]
    # the capture the caller has: no view; no signals: the plain status
    ans = ok(tc.get("/api/scope/status", params={**view_q, "capture": cap["name"]}))
    assert ans["view"] is None and ans["last_capture"]["name"] == cap["name"]
    plain = ok(tc.get("/api/scope/status"))
    assert "view" not in plain and plain["last_capture"]["name"] == cap["name"]
    ScopeStatusOut.model_validate(plain)
    # nothing changes any more: the time-out, the status unchanged
    rig.app.state.scope.wait_written()
    now = wait_status(tc, "done")
    ans, took_s = long_poll(tc, wait_s=0.4, revision=now["revision"], **view_q, capture=cap["name"])
    assert took_s >= 0.4 and ans["view"] is None
    drop = ("oldest_seq", "newest_seq", "view")
    assert {k: v for k, v in ans.items() if k not in drop} == {k: v for k, v in now.items() if k not in drop}


def test_long_polls_wait_without_holding_up_other_requests_and_wake_at_arming(rig):
    """test that two long polls waiting on the status do not hold up other requests (the event
    loop is free), that arming wakes them with the new revision, that an old revision is
    answered at once, and that bad long-poll parameters are refused field by field"""
    tc = rig.tc
    rev = ok(tc.get("/api/scope/status"))["revision"]
    answers: list[dict] = []
    polls = [threading.Thread(target=lambda: answers.append(long_poll(tc, wait_s=10, revision=rev)[0]))
             for _ in range(2)]
    for t in polls:
        t.start()
    wait_until(lambda: len(rig.app.state.scope._waiters) == 2, timeout_s=10, what="two long polls waiting")
    for _ in range(3):
        assert len(ok(tc.get("/api/scope/signals"))) > 10
        assert ok(tc.get("/api/scope/range", params={"signals": "q_rad", "last_s": 0.1}))["meta"]["samples"] > 0
    assert all(t.is_alive() for t in polls) and not answers  # still waiting
    armed = ok(tc.post("/api/scope/arm", json={"condition": "rising", "level": 1e6, "length_s": 0.05}))
    for t in polls:
        t.join(timeout=10)
    assert not any(t.is_alive() for t in polls)
    assert [a["state"] for a in answers] == ["armed", "armed"] and all(a["revision"] > rev for a in answers)
    assert armed["revision"] > rev and not rig.app.state.scope._waiters
    ans, took_s = long_poll(tc, wait_s=10, revision=rev)  # an old revision: at once
    assert ans["revision"] != rev and took_s < 5
    ok(tc.post("/api/scope/disarm"))
    for bad, loc in (({"wait_s": -1}, "wait_s"), ({"wait_s": 10.5}, "wait_s"), ({"wait_s": "nan"}, "wait_s"),
                     ({"wait_s": "inf"}, "wait_s"), ({"wait_s": "soon"}, "wait_s"), ({"revision": -1}, "revision"),
                     ({"wait_s": 1, "signals": "q_rad,nope"}, "signals"), ({"signals": "q rad"}, "signals"),
                     ({"capture": "../x.mcap"}, "capture"), ({"signals": "q_rad", "max_points": 1}, "max_points")):
        r = tc.get("/api/scope/status", params=bad)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", loc], (bad, r.text)


def test_normal_mode_rearms_on_every_rising_edge_and_auto_fires_by_itself(rig):
    """test that a normal-mode rising trigger on a sine reference captures each period at the exact
    crossing sample until max_captures, and auto mode fires by itself (forced) when nothing crosses"""
    tc, seg = rig.tc, rig.hub.seg
    hold_position(rig)
    ok(tc.put("/api/reference", json={"kind": "position", "reference": {"type": "sine", "amplitude": 0.05,
                                                                       "frequency_hz": 10.0}}))
    st = ok(tc.post("/api/scope/arm", json={"condition": "rising", "source": "q_des_rad", "level": 0.01,
                                            "hysteresis": 0.02, "pre_fraction": 0.5, "length_s": 0.02,
                                            "mode": "normal", "max_captures": 3}))
    done = wait_status(tc, "done")
    assert done["captures"] == 3 and "max_captures" in done["message"]
    caps = sorted(ok(tc.get("/api/scope/captures"))["captures"], key=lambda c: c["trigger_seq"])[-3:]
    recs = ring_records(seg, st["armed_seq"] - 1, caps[-1]["trigger_seq"] - st["armed_seq"] + 2)
    # a Schmitt trigger sample by sample over the ring from the arming on: armed below
    # 0.01 − 0.02 rad, fires at the first sample ≥ 0.01 rad
    expect, armed = [], False
    for seq, v in zip(recs["seq"][1:].tolist(), recs["q_des_rad"][1:].tolist()):
        if not armed and v < -0.01:
            armed = True
        elif armed and v >= 0.01:
            expect.append(seq)
            armed = False
    assert [c["trigger_seq"] for c in caps] == expect[:3]
    assert all(c["samples"] == 40 and c["pre_samples"] == 20 for c in caps)
    assert abs(caps[2]["trigger_seq"] - caps[1]["trigger_seq"] - 200) <= 1  # one capture per 10 Hz period
    st = ok(tc.post("/api/scope/arm", json={"condition": "rising", "source": "q_des_rad", "level": 50.0,
                                            "length_s": 0.05, "mode": "auto", "max_captures": 1}))
    done = wait_status(tc, "done")
    cap = done["last_capture"]
    assert cap["forced"] and cap["trigger_seq"] == st["armed_seq"] + 100
    rig.app.state.scope.wait_written()


def test_captures_are_listed_downloaded_and_deleted_and_crafted_names_refused(rig):
    """test that a capture is listed, downloaded as MCAP and served as a source, deleted through
    the API, and that crafted names are refused without touching anything"""
    tc = rig.tc
    ok(tc.post("/api/scope/arm", json={"condition": "rising", "level": 100.0, "length_s": 0.05, "mode": "auto",
                                       "max_captures": 1}))
    name = wait_status(tc, "done")["last_capture"]["name"]
    rig.app.state.scope.wait_written()
    listed = {c["name"]: c for c in ok(tc.get("/api/scope/captures"))["captures"]}
    assert name in listed and listed[name]["samples"] == 100 and listed[name]["saved"] is True
    assert tc.get(f"/api/scope/captures/{name}").content[:5] == b"\x89MCAP"
    before = sorted(p.name for p in rig.recordings_dir.parent.rglob("*"))
    for bad in ("..%2F..%2Fetc%2Fpasswd", "x.txt", ".hidden.mcap", "a%2Fb.mcap", "..%2Frecordings%2Fx.mcap"):
        assert tc.get(f"/api/scope/captures/{bad}").status_code in (400, 404), bad
        assert tc.delete(f"/api/scope/captures/{bad}").status_code in (400, 404, 405), bad  # 405: no such route
    assert sorted(p.name for p in rig.recordings_dir.parent.rglob("*")) == before
    assert tc.delete("/api/scope/captures/nothing-here.mcap").status_code == 404
    assert ok(tc.delete(f"/api/scope/captures/{name}")) == {"deleted": name}
    assert name not in {c["name"] for c in ok(tc.get("/api/scope/captures"))["captures"]}
    assert tc.get(f"/api/scope/captures/{name}").status_code == 404


def test_the_spectrum_peaks_at_the_frequency_of_a_sine_pushed_into_the_simulator(rig):
    """test that the Welch spectrum of the torque of a 'human' hand moving the link by a 23 Hz sine
    peaks within one bin of 23 Hz, and equals scipy's on the ring's samples"""
    tc, seg = rig.tc, rig.hub.seg
    ok(tc.put("/api/sim/environment", json={"type": "human", "amplitudes_rad": [0.02], "frequencies_hz": [23.0],
                                            "phases_rad": [0.0], "stiffness_Nm_rad": 20.0}))
    seq0 = seg.write_count + 200
    recs = ring_records(seg, seq0, 2000)
    p = ok(tc.get("/api/scope/spectrum", params={"signal": "tau_env_Nm", "seq0": seq0, "seq1": seq0 + 2000}))
    assert p["samples"] == 2000 and p["nperseg"] == 512 and p["resolution_hz"] == pytest.approx(2000 / 512)
    assert abs(p["peak_hz"] - 23.0) <= p["resolution_hz"], p["peak_hz"]
    from scipy.signal import welch  # (here: scipy.signal costs every worker a second at collection)

    f, psd = welch(recs["tau_env_Nm"], fs=RATE_HZ, window="hann", nperseg=512)
    assert np.allclose(p["f_hz"], f) and np.allclose(p["psd"], psd, rtol=1e-9, atol=0)


def test_a_finished_recording_is_a_source_and_a_running_one_is_refused(rig):
    """test that the samples of a finished recording are served (source=recording:NAME) exactly as
    the file holds them, and a recording still running is refused with 409"""
    from server.recording.mcap_io import load_recording

    tc, seg = rig.tc, rig.hub.seg
    name = ok(tc.post("/api/recordings/start", json={"name": "scope-source"}))["name"]
    src = {"signals": "q_rad", "source": f"recording:{name}"}
    assert tc.get("/api/scope/range", params=src).status_code == 409
    n0 = seg.write_count
    wait_until(lambda: seg.write_count > n0 + 600, timeout_s=20, what="some samples recorded")
    ok(tc.post("/api/recordings/stop"))
    recs = load_recording(rig.recordings_dir / name).records
    d = ok(tc.get("/api/scope/range", params={**src, "max_points": 200000}))
    assert d["meta"]["samples"] == recs.size > 600 and d["seq"] == recs["seq"].tolist()
    assert d["values"]["q_rad"] == recs["q_rad"].tolist() and d["meta"]["trigger"] is None
    part = ok(tc.get("/api/scope/range", params={**src, "seq0": int(recs["seq"][10]), "seq1": int(recs["seq"][20])}))
    assert part["seq"] == recs["seq"][10:20].tolist()


@pytest.mark.slow
def test_a_capture_survives_a_restart_of_sealab_serve(tmp_path):
    """test that a capture taken by one ``sealab serve`` process is listed again by a new one on
    the same recordings folder (its description read from the file), downloadable byte for
    byte as it was, and served as a source with its trigger mark"""
    from tests.serve_helpers import serve

    recordings = tmp_path / "lab" / "recordings"
    with serve("--no-viser", recordings=str(recordings)) as (_proc, api, _shm, _port):
        ok(api.post("/api/scope/arm", json={"condition": "rising", "level": 100.0, "length_s": 0.05,
                                            "mode": "auto", "max_captures": 1}))
        cap = wait_until(lambda: (s := ok(api.get("/api/scope/status")))["state"] == "done"
                         and s["last_capture"]["saved"] and s["last_capture"], timeout_s=30, what="a saved capture",
                         describe=lambda: api.get("/api/scope/status").json())
        before = api.get(f"/api/scope/captures/{cap['name']}")
        assert before.status_code == 200 and before.content[:5] == b"\x89MCAP"
    assert (tmp_path / "lab" / "captures" / cap["name"]).is_file()
    with serve("--no-viser", recordings=str(recordings)) as (_proc, api, _shm, _port):
        listed = {c["name"]: c for c in ok(api.get("/api/scope/captures"))["captures"]}
        assert cap["name"] in listed, listed
        again = listed[cap["name"]]
        assert again["saved"] is True and again["forced"] is True and again["samples"] == 100
        assert (again["trigger_seq"], again["first_seq"], again["last_seq"]) == (
            cap["trigger_seq"], cap["first_seq"], cap["last_seq"])
        after = api.get(f"/api/scope/captures/{cap['name']}")
        assert after.status_code == 200 and after.content == before.content
        d = ok(api.get("/api/scope/range", params={"signals": "q_rad", "source": f"capture:{cap['name']}"}))
        assert d["meta"]["samples"] == 100 and d["meta"]["trigger"]["seq"] == cap["trigger_seq"]
