"""The REST API and the WebSocket stream against a real control process.

Every test that uses the module's rig (``api``) starts from the same clean state, proven by
:func:`tests.state_helpers.reset_api_rig`; every setup call is checked (``ok``)."""

from __future__ import annotations

import itertools
import json
import struct
import time
from typing import Any

import numpy as np
import pytest

from server.api.app import create_app
from server.api.hub import Hub
from server.protocol.layout import RECORD_FIELDS
from server.testing.waiting import wait_until
from tests.loop_helpers import control_process
from tests.state_helpers import ApiRig, api_rig, live_status, ok, reset_api_rig, ring_records

HDR = struct.Struct("<4sIIIQQ")
TICK_RATE_HZ = 2000.0
TICK_PERIOD_US = 1e6 / TICK_RATE_HZ


@pytest.fixture(scope="module")
def api(tmp_path_factory) -> ApiRig:
    """A control process and the app on it; recordings go to <tmp>/lab/recordings (so that
    files one and two levels above it are still inside the test's tmp folder)."""
    base = tmp_path_factory.mktemp("api")
    rec_dir = base / "lab" / "recordings"
    rec_dir.mkdir(parents=True)
    with api_rig(rec_dir) as rig:
        yield rig


@pytest.fixture(autouse=True)
def clean_api(request) -> None:
    """Every test using ``api`` starts from the rig's clean initial state."""
    if "api" in request.fixturenames:
        reset_api_rig(request.getfixturevalue("api"))


def decode(frame: bytes, names: list[str]) -> dict:
    """A binary stream frame (docs/api.md) as ``{"t", "k", "seq_last", "lost", "nb", name: (min, max)}``."""
    magic, n_sig, nb, k, seq_last, lost = HDR.unpack_from(frame, 0)
    assert magic == b"SLB1" and n_sig == len(names)
    off = HDR.size
    t = np.frombuffer(frame, "<f8", nb, off)
    off += 8 * nb
    out = {"t": t, "k": k, "seq_last": seq_last, "lost": lost, "nb": nb}
    for name in names:
        lo = np.frombuffer(frame, "<f4", nb, off)
        off += 4 * nb
        hi = np.frombuffer(frame, "<f4", nb, off)
        off += 4 * nb
        out[name] = (lo, hi)
    assert off == len(frame)
    return out


def wait_running(rig: ApiRig, preset: str, *, for_s: float, mode: str) -> dict[str, Any]:
    """Wait until ``preset`` has run ``for_s`` s of loop time in ``mode`` with no fault."""
    tc = rig.tc

    def running() -> dict[str, Any] | None:
        st = tc.get("/api/status").json()
        if st["fault"]["bits"]:
            raise AssertionError(f"fault latched while running {preset}: {st['fault']}")
        p = st["preset"]
        return st if (st["mode"] == mode and p and p["name"] == preset and st["t_s"] - p["t0_s"] >= for_s) else None

    return wait_until(running, timeout_s=30.0, what=f"{preset} running for {for_s} s",
                      describe=lambda: tc.get("/api/status").json())


def records_from(rig: ApiRig, seq0: int, n: int) -> np.ndarray:
    """The ``n`` records from seq ``seq0`` on (waits until they exist)."""
    return ring_records(rig.hub.seg, seq0, n)


def test_status_and_state(api):
    """test that status reports a live idle loop at 2 kHz with plausible timing and state returns
    every record field, fresh and consistent"""
    tc = api.tc
    st = live_status(tc)
    assert st["tick_rate_hz"] == TICK_RATE_HZ and st["backend"] == "sim"
    assert st["mode"] == "idle" and st["enabled"] is True and st["fault"] == {"bits": 0, "names": [], "reason": ""}
    tm = st["timing"]
    assert tm["window_s"] == 2.0
    # lateness: ordered percentiles, positive (a wake-up is never exactly on time) and far
    # below a second; compute: the median tick fits in the tick period
    assert 0 <= tm["lateness_p50_us"] <= tm["lateness_p99_us"] <= tm["lateness_max_us"]
    assert 0 < tm["lateness_p99_us"] < 1e6, tm
    assert 0 < tm["compute_p50_us"] <= tm["compute_p99_us"] and tm["compute_p50_us"] < TICK_PERIOD_US, tm
    assert isinstance(tm["overruns"], int) and tm["overruns"] >= 0
    assert 0 <= tm["missed_window"] <= 2.0 * TICK_RATE_HZ
    state = ok(tc.get("/api/state"))
    names = [s["name"] for s in ok(tc.get("/api/signals"))]
    assert names == [f.name for f in RECORD_FIELDS] and set(state) == set(names)
    assert state["mode"] == 0 and state["fault"] == 0 and state["tau_m_applied_Nm"] == 0.0
    assert state["t_s"] == pytest.approx(state["seq"] / TICK_RATE_HZ, abs=1e-9)
    for name in ("q_rad", "theta_rad", "q_true_rad", "theta_true_rad", "tau_s_Nm", "tau_s_true_Nm"):
        assert isinstance(state[name], float) and abs(state[name]) < 10, (name, state[name])
    # both are live: a later reading has newer records and a later loop time
    later = wait_until(lambda: (s := tc.get("/api/state").json())["seq"] >= state["seq"] + 100 and s,
                       timeout_s=10, what="a newer state record")
    assert later["t_s"] > state["t_s"]
    wait_until(lambda: tc.get("/api/status").json()["t_s"] > st["t_s"], timeout_s=10, what="status time advancing")


def test_patch_params_applies_in_the_loop_and_validates(api):
    """test that a valid patch reaches the loop and reads back, and an out-of-range or ill-typed one
    is refused field by field, changing nothing"""
    tc, hub = api.tc, api.hub
    r = ok(tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.031, "position.switching": "quasi"}}))
    assert r["values"]["position.rho_Nm"] == 0.031 and r["values"]["position.switching"] == "quasi"
    assert ok(tc.get("/api/params"))["values"]["position.rho_Nm"] == 0.031
    cfg = hub.seg.read_status()["config"]
    assert cfg["position.rho_Nm"] == 0.031 and cfg["position.switching"] == "quasi"
    r = tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.05, "observer.g_dob_rad_s": 1e9}})
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert [d["loc"] for d in detail] == [["body", "set", "observer.g_dob_rad_s"]]
    for bad, field in (({"set": {"position.rho_Nm": "x"}}, "position.rho_Nm"), ({"set": {"nominal.k": 1}}, "nominal.k"),
                       ({"set": {"position.switching": "bang"}}, "position.switching"),
                       ({"set": {"tau_max_Nm": 9.0}}, "tau_max_Nm")):
        r = tc.patch("/api/params", json=bad)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "set", field], (bad, r.text)
    for bad in ({"set": {}}, {"sett": {}}, {"set": {"position.rho_Nm": [1]}}):
        assert tc.patch("/api/params", json=bad).status_code == 422, bad
    assert hub.seg.read_status()["config"] == cfg  # nothing (half-)applied


def test_nan_and_inf_are_refused(api):
    """test that NaN and infinity anywhere in a body are refused with 422 at their place and nothing changes"""
    tc, hub = api.tc, api.hub
    before = hub.seg.read_status()
    n_runs = len(ok(tc.get("/api/experiments")))
    for body in ('{"set": {"position.rho_Nm": NaN}}', '{"set": {"position.rho_Nm": Infinity}}',
                 '{"set": {"position.rho_Nm": -Infinity}}'):
        r = tc.patch("/api/params", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422, body
    for path, body in (("/api/sim/weight", '{"weight_kg": NaN}'), ("/api/sim/reset", '{"q0_rad": Infinity}'),
                       ("/api/sim/human", '{"q_rad": NaN}')):
        r = tc.request("POST" if path.endswith("reset") else "PUT", path, content=body,
                       headers={"content-type": "application/json"})
        assert r.status_code == 422, (path, r.text)
    # also inside environments, disturbances, references and settings, refused at their place;
    # a body not sent as JSON is refused as a whole
    for method, path, body, loc in (
            ("PUT", "/api/sim/environment", '{"type": "wall", "q_wall_rad": NaN}', ["body", "q_wall_rad"]),
            ("POST", "/api/sim/disturbances", '{"type": "step", "torque_Nm": Infinity, "t0_s": 0}',
             ["body", "torque_Nm"]),
            ("PUT", "/api/reference", ('{"kind": "position", "reference": {"type": "waypoints", '
                                       '"points": [[0, 0], [1, 1e999]]}}'), ["body", "reference", "points", 1, 1]),
            ("POST", "/api/presets/fig4b", '{"settings": {"rho": -Infinity}}', ["body", "settings", "rho"]),
            ("POST", "/api/experiments", '{"preset": "fig6a", "settings": {"rho": NaN}}', ["body", "settings", "rho"])):
        r = tc.request(method, path, content=body.encode(), headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == loc, (path, r.text)
        r = tc.request(method, path, content=body.encode(), headers={"content-type": "text/plain"})
        assert r.status_code == 422, (path, r.text)
        assert r.json()["detail"][0]["loc"] == ["body"] and "JSON" in r.json()["detail"][0]["msg"], r.json()
    assert len(ok(tc.get("/api/experiments"))) == n_runs  # no experiment started
    after = hub.seg.read_status()
    assert after["config"] == before["config"] and after["sim"] == {**before["sim"], "t_s": after["sim"]["t_s"]}
    assert after["reference"] == before["reference"] and after["fault"] == 0
    assert after["cmd_version"] == before["cmd_version"]  # no command reached the loop


def test_reference_preview_then_apply(api):
    """test that preview returns peaks and torque without applying, and applying makes the loop
    track the new reference"""
    tc, hub = api.tc, api.hub
    ref = {"type": "waypoints", "points": [[0, 0], [0.5, 0.3], [1.5, -0.2], [2.0, 0.0]]}
    before = hub.seg.read_status()["reference"]["position"]
    p = ok(tc.post("/api/reference/preview", json={"kind": "position", "reference": ref}))
    assert p["peak_velocity"] > 0 and p["peak_torque_Nm"] > 0 and len(p["t_s"]) == len(p["value"])
    assert max(p["value"]) == pytest.approx(0.3, abs=1e-3) and min(p["value"]) == pytest.approx(-0.2, abs=1e-3)
    assert hub.seg.read_status()["reference"]["position"] == before
    assert ok(tc.put("/api/reference", json={"kind": "position", "reference": ref}))["applied"] is True
    assert hub.seg.read_status()["reference"]["position"]["points"] == ref["points"]
    ok(tc.post("/api/sim/reset", json={"q0_rad": 0.0}))
    assert ok(tc.put("/api/mode", json={"mode": "position"}))["mode"] == "position"

    def near_peak() -> dict | None:
        s = tc.get("/api/state").json()
        assert s["fault"] == 0, s
        return s if s["q_des_rad"] > 0.25 and abs(s["q_rad"] - s["q_des_rad"]) < 0.05 else None

    wait_until(near_peak, timeout_s=20, what="the link tracking the waypoints near 0.3 rad",
               describe=lambda: tc.get("/api/state").json())
    too_many = {"type": "waypoints", "points": [[i * 0.01, 0] for i in range(10000)]}
    r = tc.post("/api/reference/preview", json={"kind": "position", "reference": too_many})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "points"
    big = ok(tc.post("/api/reference/preview",
                     json={"kind": "position", "reference": {"type": "sine", "amplitude": 1.0, "frequency_hz": 12}}))
    assert any("limit" in w for w in big["warnings"])


def test_estop_latches_and_clear_releases(api):
    """test that the emergency stop latches a fault with zero torque from its tick on and refuses
    commands until cleared"""
    tc, hub = api.tc, api.hub
    ok(tc.post("/api/presets/fig4b"))
    wait_running(api, "fig4b", for_s=0.2, mode="position")
    assert any(abs(r) > 0.05 for r in hub.client.window(200)["tau_m_applied_Nm"])  # torque is applied before
    st = ok(tc.post("/api/estop"))
    seq_after = hub.seg.write_count  # the stop was applied before this record was written
    assert "ESTOP" in st["fault"]["names"] and st["mode"] == "idle"
    recs = records_from(api, seq_after, 200)
    assert np.all(recs["tau_m_applied_Nm"] == 0.0) and np.all(recs["fault"] & 1) and np.all(recs["mode"] == 0)
    assert ok(tc.get("/api/state"))["tau_m_applied_Nm"] == 0.0
    r = tc.put("/api/mode", json={"mode": "position"})
    assert r.status_code == 409 and "ESTOP" in r.json()["detail"]
    r = tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.03}})
    assert r.status_code == 409 and "fault latched" in r.json()["detail"]
    assert hub.seg.read_status()["config"]["position.rho_Nm"] == api.initial_params["position.rho_Nm"]
    assert ok(tc.post("/api/fault/clear"))["fault"]["bits"] == 0
    assert records_from(api, hub.seg.write_count, 10)["fault"].max() == 0
    ok(tc.post("/api/sim/reset", json={"q0_rad": 0.0}))
    assert ok(tc.put("/api/mode", json={"mode": "position"}))["mode"] == "position"


def test_presets_and_sim_controls(api):
    """test that a preset loads onto the loop and each simulator control changes the simulated actuator as read back"""
    tc, hub = api.tc, api.hub
    from control_core.scenario import PRESETS

    assert [p["name"] for p in ok(tc.get("/api/presets"))] == list(PRESETS)
    st = ok(tc.post("/api/presets/fig6c"))
    assert st["preset"]["name"] == "fig6c" and st["mode"] == "force"
    sim = ok(tc.get("/api/sim"))
    assert sim["environment"]["type"] == "human" and sim["weight_kg"] == PRESETS["fig6c"].plant.weight_kg
    r = tc.post("/api/presets/nope")
    assert r.status_code == 404 and "fig6c" in r.json()["detail"]
    assert ok(tc.put("/api/mode", json={"mode": "idle"}))["mode"] == "idle"  # the sim controls below in idle

    assert ok(tc.put("/api/sim/weight", json={"weight_kg": 0.3}))["weight_kg"] == 0.3
    assert ok(tc.get("/api/sim"))["weight_kg"] == 0.3
    sim = ok(tc.post("/api/sim/disturbances", json={"type": "step", "torque_Nm": 0.1, "t0_s": 0, "t1_s": 2}))
    assert [(d["type"], d["torque_Nm"]) for d in sim["disturbances"]] == [("step", 0.1)]
    wait_until(lambda: tc.get("/api/state").json()["tau_dis_Nm"] == 0.1, timeout_s=10,
               what="the injected step torque in the records", describe=lambda: tc.get("/api/state").json())
    assert ok(tc.delete("/api/sim/disturbances"))["disturbances"] == []
    wait_until(lambda: tc.get("/api/state").json()["tau_dis_Nm"] == 0.0, timeout_s=10,
               what="no injected torque after clearing", describe=lambda: tc.get("/api/state").json())

    env = ok(tc.put("/api/sim/environment", json={"type": "wall", "q_wall_rad": 0.2}))["environment"]
    assert env["type"] == "wall" and env["q_wall_rad"] == 0.2
    r = tc.put("/api/sim/environment", json={"type": "moon"})
    assert r.status_code == 422 and "moon" in r.text
    assert ok(tc.get("/api/sim"))["environment"] == env  # unchanged by the refusal

    held = ok(tc.put("/api/sim/human", json={"q_rad": 0.1}))
    assert held["environment"]["type"] == "human"  # a hand added for the hold
    wait_until(lambda: abs(tc.get("/api/state").json()["q_true_rad"] - 0.1) < 0.02, timeout_s=10,
               what="the link held near 0.1 rad", describe=lambda: tc.get("/api/state").json())
    assert tc.put("/api/sim/human", json={"q_rad": 7}).status_code == 422
    assert ok(tc.put("/api/sim/human", json={"q_rad": None}))["environment"] == env  # the wall is back
    assert hub.seg.read_status()["fault"] == 0


def test_stream_sends_min_max_buckets(api):
    """test that the stream sends binary frames of finite min/max buckets of the subscribed signals, in order"""
    tc = api.tc
    ok(tc.post("/api/presets/fig4b"))
    wait_running(api, "fig4b", for_s=0.1, mode="position")
    names = ["q_true_rad", "tau_m_applied_Nm"]
    with tc.websocket_connect("/ws/stream") as ws:
        ws.send_text(json.dumps({"signals": names, "rate_hz": 20, "buckets_per_s": 200}))
        frames: list[dict] = []

        def five_frames() -> bool:
            msg = ws.receive()
            if msg.get("bytes"):
                frames.append(decode(msg["bytes"], names))
            return len(frames) >= 5

        wait_until(five_frames, timeout_s=20, what="five stream frames", describe=lambda: len(frames))
        f = frames[-1]
        assert f["k"] == 10 and f["nb"] >= 1
        for name in names:
            lo, hi = f[name]
            assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi), name
        lo, hi = f["tau_m_applied_Nm"]
        assert np.any(hi > lo)  # the torque varies within buckets: min < max
        assert np.all(np.diff(f["t"]) > 0)
        assert all(b["seq_last"] > a["seq_last"] for a, b in itertools.pairwise(frames))
        ws.send_text(json.dumps({"signals": ["no_such_signal"]}))
        for _ in range(50):
            msg = ws.receive()
            if msg.get("text") and json.loads(msg["text"])["type"] == "error":
                assert "no_such_signal" in json.loads(msg["text"])["detail"]
                break
        else:
            pytest.fail("no error message for a bad subscription")


class RawWebSocket:
    """A minimal WebSocket client on a plain socket, so a test controls exactly when bytes
    are read (library clients read ahead into their own buffers)."""

    def __init__(self, port: int, path: str, rcvbuf: int = 4096) -> None:
        import base64
        import os
        import socket

        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(30.0)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(4096)
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        assert b" 101 " in head.split(b"\r\n")[0]

    def send_text(self, text: str) -> None:
        import os

        data = text.encode()
        mask = os.urandom(4)
        n = len(data)
        hdr = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + n.to_bytes(2, "big"))
        self.sock.sendall(hdr + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def _need(self, n: int) -> None:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk

    def recv(self) -> tuple[int, bytes]:
        self._need(2)
        op, ln = self.buf[0] & 0x0F, self.buf[1] & 0x7F
        off = 2
        if ln == 126:
            self._need(4)
            ln, off = int.from_bytes(self.buf[2:4], "big"), 4
        elif ln == 127:
            self._need(10)
            ln, off = int.from_bytes(self.buf[2:10], "big"), 10
        self._need(off + ln)
        payload, self.buf = self.buf[off:off + ln], self.buf[off + ln:]
        return op, payload


def unacked_bytes(local_port: int, remote_port: int) -> int | None:
    """Bytes the kernel holds unacknowledged on the loopback TCP connection from
    ``local_port`` to ``remote_port`` (``tx_queue`` in /proc/net/tcp), None if it is not open."""
    with open("/proc/net/tcp") as f:
        next(f)
        for line in f:
            fields = line.split()
            local, remote, state, queues = fields[1], fields[2], fields[3], fields[4]
            if (state == "01" and int(local.split(":")[1], 16) == local_port
                    and int(remote.split(":")[1], 16) == remote_port):
                return int(queues.split(":")[0], 16)
    return None


@pytest.mark.slow
def test_slow_stream_client_loses_frames_not_memory(tmp_path):
    """test that a client that stops reading makes the server skip ahead (lost records reported),
    with bounded backlog"""
    import socket
    import threading

    import uvicorn

    with control_process() as (proc, client):
        hub = Hub(client.seg.name)
        app = create_app(hub, recordings_dir=tmp_path)
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        th = threading.Thread(target=server.run, daemon=True)
        th.start()
        try:
            wait_until(lambda: server.started, timeout_s=30, what="uvicorn started")
            ws = RawWebSocket(port, "/ws/stream")
            client_port = ws.sock.getsockname()[1]
            # 64 signals at full rate: ~0.9 MB/s, so the kernel's send buffer (autotuned, up to
            # tcp_wmem's 4 MB) fills within seconds while the client reads nothing
            names = ["q_rad", "q_true_rad", "theta_rad", "tau_m_Nm", "tau_m_applied_Nm", "d2_hat_rad_s2",
                     "d4_hat_rad_s2", "sigma"] * 8
            ws.send_text(json.dumps({"signals": names, "rate_hz": 60, "buckets_per_s": 2000}))
            # the server's sends stall once its unacknowledged bytes stop growing (how long that
            # takes depends on the buffer sizes the kernel chose and on the server's speed)
            queued: list[int | None] = []

            def send_stalled() -> bool:
                queued.append(unacked_bytes(port, client_port))
                last = queued[-6:]
                return len(last) == 6 and last[0] is not None and last[0] > 0 and len(set(last)) == 1

            wait_until(send_stalled, timeout_s=30, interval_s=0.1, what="the server's sends stalled",
                       describe=lambda: f"unacknowledged bytes, last looks: {queued[-6:]}")
            # the scenario, not a synchronisation: hold the stall 2 s more, longer than the 1 s
            # backlog the server keeps and shorter than the 5 s after which it gives a stalled
            # client up
            time.sleep(2.0)
            lost, behind, frames = 0, None, 0
            t_end = time.monotonic() + 20
            while time.monotonic() < t_end and (lost == 0 or behind is None or behind > 2000):
                op, payload = ws.recv()
                if op == 2:
                    f = decode(payload, names)
                    frames += 1
                    lost += f["lost"]
                    behind = client.seg.write_count - f["seq_last"]
            assert lost > 0, f"{frames} frames read, none reported lost records"  # it skipped ahead
            assert behind is not None and behind <= 2000  # and streams near the newest record again
            wait_until(client.alive, timeout_s=10, what="the loop alive")  # it still runs
            ws.sock.close()
        finally:
            server.should_exit = True
            th.join(timeout=10)
            hub.close()


def test_recording_start_stop_list_download_delete(api, tmp_path):
    """test that a recording is made through the API, listed with its samples, downloaded intact
    with its events and deleted"""
    tc = api.tc
    r = ok(tc.post("/api/recordings/start", json={"name": "api test #1", "notes": "from the test"}))
    name = r["name"]
    assert name == "api_test_1.mcap" and r["recording"] is True
    assert ok(tc.get("/api/recordings"))["active"] == name
    assert tc.post("/api/recordings/start", json={"name": "second"}).status_code == 409
    assert ok(tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.021}}))["values"]["position.rho_Nm"] == 0.021
    assert ok(tc.post("/api/recordings/annotate", json={"text": "rho changed"})) == {"ok": True}

    def active_samples() -> int:
        listed = {x["name"]: x for x in tc.get("/api/recordings").json()["recordings"]}
        return (listed[name].get("samples") or 0) if name in listed else 0

    wait_until(lambda: active_samples() >= 2000, timeout_s=30, what="a second of samples recorded",
               describe=lambda: tc.get("/api/recordings").json())
    stop = ok(tc.post("/api/recordings/stop"))
    assert stop["name"] == name and stop["samples"] >= 2000 and stop["drops"] == 0
    listing = ok(tc.get("/api/recordings"))
    assert listing["active"] is None
    listed = {x["name"]: x for x in listing["recordings"]}
    assert listed[name]["samples"] == stop["samples"] and listed[name]["size_bytes"] > 0
    assert listed[name]["recording"] is False and listed[name]["notes"] == "from the test"
    resp = tc.get(f"/api/recordings/{name}")
    assert resp.status_code == 200 and resp.content == (api.recordings_dir / name).read_bytes()
    p = tmp_path / name
    p.write_bytes(resp.content)
    from server.recording.mcap_io import read_recording

    records, events, meta = read_recording(p)
    assert records.size == stop["samples"] and np.all(np.diff(records["seq"].astype(np.int64)) == 1)
    assert any(e.get("channel") == "annotation" and "rho changed" in json.dumps(e) for e in events), events
    assert any(e.get("channel") == "command" and "0.021" in json.dumps(e) for e in events), events
    assert ok(tc.delete(f"/api/recordings/{name}")) == {"deleted": name}
    assert not (api.recordings_dir / name).exists()
    assert tc.get(f"/api/recordings/{name}").status_code == 404
    assert name not in {x["name"] for x in ok(tc.get("/api/recordings"))["recordings"]}


# Crafted names and what answers them: 400 from the recordings handler (not a recording
# name), or — when the decoded path has a slash, so no recording route matches — the panel's
# static files (404 for GET, 405 for other methods).  None reaches outside recordings/.
CRAFTED = [  # (name in the URL, GET status, DELETE status)
    ("..", 404, 405), ("../sentinel.mcap", 404, 405), ("..%2Fsentinel.mcap", 404, 405),
    ("..%2F..%2Fsentinel.mcap", 404, 405), ("%2e%2e%2fsentinel.mcap", 404, 405), ("%2e%2e", 400, 400),
    ("..%5Csentinel.mcap", 400, 400), ("..%5C..%5Csentinel.mcap", 400, 400), (".sentinel.mcap", 400, 400),
    ("sentinel.mcap%00", 400, 400), ("a%00b.mcap", 400, 400), ("sentinel", 400, 400), ("x.txt", 400, 400),
    ("..%252F..%252Fsentinel.mcap", 404, 405), ("%2Fetc%2Fpasswd", 404, 405), ("link.mcap", 400, 400),
]


@pytest.mark.parametrize("bad,get_status,delete_status", CRAFTED)
def test_crafted_recording_names_never_reach_outside_recordings(api, bad, get_status, delete_status):
    """test that downloads and deletes of crafted names get their specific refusal and files outside
    recordings/ (also behind a symlink) survive unread"""
    tc = api.tc
    rec = api.recordings_dir
    secret = b"SENTINEL-" + bad.encode()
    outside = [rec.parent / "sentinel.mcap", rec.parent.parent / "sentinel.mcap", rec.parent / "sentinel",
               rec.parent / "x.txt", rec / ".sentinel.mcap"]
    for p in outside:
        p.write_bytes(secret)
    link = rec / "link.mcap"
    link.symlink_to(rec.parent / "sentinel.mcap")
    try:
        before = sorted(x.name for x in rec.iterdir())
        for method, expected in (("GET", get_status), ("DELETE", delete_status)):
            r = tc.request(method, f"/api/recordings/{bad}")
            assert r.status_code == expected, (method, bad, r.status_code, r.text[:200])
            assert secret not in r.content and b"root:" not in r.content
        for p in outside:
            assert p.read_bytes() == secret, p
        assert link.is_symlink() and sorted(x.name for x in rec.iterdir()) == before
    finally:
        link.unlink()
        for p in outside:
            p.unlink(missing_ok=True)


def test_a_recording_inside_recordings_is_served(api):
    """test that the crafted-name test is not vacuous: a file with a valid name inside recordings/
    is served and deleted"""
    tc = api.tc
    p = api.recordings_dir / "inside.mcap"
    p.write_bytes(b"not really mcap")
    r = tc.get("/api/recordings/inside.mcap")
    assert r.status_code == 200 and r.content == b"not really mcap"
    assert ok(tc.delete("/api/recordings/inside.mcap")) == {"deleted": "inside.mcap"} and not p.exists()


@pytest.mark.slow
def test_experiment_runs_a_preset_and_returns_its_metrics(api):
    """test that POST /api/experiments runs a shortened preset on the live loop, records it and
    returns sim-named metrics"""
    tc = api.tc
    run = ok(tc.post("/api/experiments", json={"preset": "fig6a", "duration_s": 3, "name": "exp-test"}))
    assert run["state"] == "done", run["error"]
    assert run["progress"] == 1.0 and run["duration_s"] == 3.0 and run["mode"] == "force"
    m = run["metrics"]
    assert set(m) >= {"rms_error", "max_error", "hf_torque_rms", "torque_tv", "peak_torque", "saturated_fraction"}
    assert 0 < m["rms_error"] < 0.3 and m["max_error"] >= m["rms_error"]
    assert run["recording"] == "exp-test.mcap" and (api.recordings_dir / run["recording"]).is_file()
    assert run["drops"] == 0 and run["samples"] >= 3 * TICK_RATE_HZ
    assert ok(tc.get(f"/api/experiments/{run['id']}"))["state"] == "done"
    assert ok(tc.get("/api/experiments"))[0]["id"] == run["id"]
    bad = tc.post("/api/experiments", json={"preset": "fig6a", "mode": "force"})
    assert bad.status_code == 422 and "not both" in bad.text
    custom = ok(tc.post("/api/experiments", json={"mode": "position", "record": False, "duration_s": 2,
                                                  "reference": {"type": "sine", "amplitude": 0.1, "frequency_hz": 1},
                                                  "gains": {"position.rho_Nm": 0.03}}))
    assert custom["state"] == "done" and custom["recording"] is None, custom
    assert custom["samples"] == 2 * TICK_RATE_HZ and 0 < custom["metrics"]["rms_error"] < 0.02
    ok(tc.delete(f"/api/recordings/{run['recording']}"))


def test_malformed_stream_messages_get_errors_and_the_stream_survives(api):
    """test that non-JSON, binary, ill-typed or out-of-range subscriptions get an error and the
    connection keeps streaming"""
    tc = api.tc
    bad = ["not json", "[1, 2]", '{"signals": "q_rad"}', '{"signals": []}', '{"signals": ["q_rad"], "rate_hz": 1e9}',
           '{"signals": ["q_rad"], "rate_hz": NaN}', '{"signals": ["q_rad"], "buckets_per_s": -1}',
           '{"signals": ["q_rad", 5]}', '{"signals": ["q_rad"], "rate_hz": true}', "x" * 70000]
    with tc.websocket_connect("/ws/stream") as ws:
        ws.send_text(json.dumps({"signals": ["q_rad"], "rate_hz": 30}))
        for text in bad:
            ws.send_text(text)
        ws.send_bytes(b"\x00\x01binary")
        errors, frames = 0, []
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and (errors < len(bad) + 1 or len(frames) < 3):
            msg = ws.receive()
            if msg.get("text") and json.loads(msg["text"])["type"] == "error":
                errors += 1
            elif msg.get("bytes"):
                frames.append(decode(msg["bytes"], ["q_rad"]))  # still the first subscription's layout
        assert errors == len(bad) + 1
        assert len(frames) >= 3  # the first, valid subscription still streams
        assert all(np.all(np.isfinite(f["q_rad"][0])) for f in frames)


def test_stream_history_and_derived_error_signals(api):
    """test that history_s fills the first frame with the past of a tracking loop and the derived
    error is q_des − q per record"""
    tc, hub = api.tc, api.hub
    ok(tc.post("/api/presets/fig4b"))
    wait_running(api, "fig4b", for_s=1.3, mode="position")
    names = ["q_des_rad", "q_rad", "e_q_rad", "mode", "fault"]
    with tc.websocket_connect("/ws/stream") as ws:
        ws.send_text(json.dumps({"signals": names, "rate_hz": 10, "buckets_per_s": 2000, "history_s": 1.0}))
        f = None
        while f is None:
            msg = ws.receive()
            if msg.get("bytes"):
                f = decode(msg["bytes"], names)
    assert f["k"] == 1 and f["nb"] >= 1900  # a second of history at once
    q_des, q, e = f["q_des_rad"][0], f["q_rad"][0], f["e_q_rad"][0]
    for x in (q_des, q, e):
        assert np.all(np.isfinite(x))  # assert_allclose would take NaN == NaN
    # the loop ran position control without a fault over the whole history
    assert np.all(f["mode"][0] == 1) and np.all(f["fault"][0] == 0)
    assert hub.seg.read_status()["mode"] == "position"
    # q follows the 0.1592 rad, 1 Hz sine: it moves over a second and tracks within a few mrad
    assert np.ptp(q) > 0.25 and np.ptp(q_des) > 0.25
    assert np.sqrt(np.mean((q_des.astype(np.float64) - q) ** 2)) < 0.02
    np.testing.assert_allclose(e, q_des.astype(np.float64) - q, atol=1e-6)
    assert np.any(np.abs(e) > 0)  # not trivially zero


def test_approach_settings_read_changed_and_refused_field_by_field(api):
    """test that GET /api/approach shows the settings and the phase, PATCH changes them all or
    nothing, and bad values are refused at their field with nothing applied"""
    tc = api.tc
    got = ok(tc.get("/api/approach"))
    assert got["settings"]["v_max_rad_s"] == 1.0 and got["approach"]["phase"] == "idle"
    st = ok(tc.patch("/api/approach", json={"set": {"v_max_rad_s": 0.5, "enabled": True}}))
    assert st["settings"]["v_max_rad_s"] == 0.5
    for body, loc in (({"set": {"v_max_rad_s": 0}}, ["body", "set", "v_max_rad_s"]),
                      ({"set": {"a_max_rad_s2": "4"}}, ["body", "set", "a_max_rad_s2"]),
                      ({"set": {"warp": 1.0}}, ["body", "set", "warp"]),
                      ({"set": {}}, ["body", "set"]),
                      ({"set": {"v_max_rad_s": 2.0, "engage_s": 5.0}}, ["body", "set", "engage_s"])):
        r = tc.patch("/api/approach", json=body)
        assert r.status_code == 422, (body, r.text)
        assert any(d["loc"][: len(loc)] == loc for d in r.json()["detail"]), (body, r.json())
    # the loop's own check (contact force below the impact force) answers at the field too
    r = tc.patch("/api/approach", json={"set": {"contact_force_Nm": 5.0}})
    assert r.status_code == 422 and "contact_force_Nm" in r.text, r.text
    assert ok(tc.get("/api/approach"))["settings"]["v_max_rad_s"] == 0.5  # nothing of the refused applied


@pytest.mark.slow
def test_experiment_keeping_the_state_approaches_then_runs(api):
    """test that an experiment with reset false starts where the link is: the run reports
    approaching (with its phase) before running, the metrics count from the experiment's own
    start, and the recording holds the approach marked by the records' phase"""
    from control_core.approach import PHASE_CODES
    from server.analysis.report import report
    from server.recording.mcap_io import load_recording

    tc = api.tc
    ok(tc.post("/api/sim/reset", json={"q0_rad": -0.6}))
    run = ok(tc.post("/api/experiments", json={"preset": "fig4c", "duration_s": 2, "reset": False,
                                               "wait": False, "name": "kept-state"}))
    seen = set()

    def finished():
        r = ok(tc.get(f"/api/experiments/{run['id']}"))
        seen.add((r["state"], (r.get("approach") or {}).get("phase")))
        return r if r["state"] in ("done", "failed") else None

    done = wait_until(finished, timeout_s=60, what="the experiment to finish", describe=lambda: seen)
    assert done["state"] == "done", done["error"]
    assert {("approaching", "move"), ("approaching", "settle")} & seen, seen
    assert done["samples"] == 2 * TICK_RATE_HZ and done["drops"] == 0
    path = api.recordings_dir / done["recording"]
    rec = load_recording(path)
    cfg = rec.config
    assert cfg["reset"] is False and cfg["approach"]["seq0"] < cfg["seq0"]
    recs = rec.records
    before = recs[(recs["seq"] >= cfg["approach"]["seq0"]) & (recs["seq"] < cfg["seq0"])]
    after = recs[recs["seq"] >= cfg["seq0"]]
    assert set(before["phase"]) <= {PHASE_CODES["move"], PHASE_CODES["settle"]} and before.size > 100
    assert np.all(after["phase"][: int(2 * TICK_RATE_HZ)] == PHASE_CODES["run"])
    assert abs(before["q_true_rad"][0] + 0.6) < 0.05 and abs(after["q_true_rad"][0]) < 0.005
    assert not np.any(np.abs(before["tau_m_Nm"]) >= 8.0)
    rep = report(path)
    assert rep["metrics"]["rms_error"] == pytest.approx(done["metrics"]["rms_error"])
    ok(tc.delete(f"/api/recordings/{done['recording']}"))
