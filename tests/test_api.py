"""The REST API and the WebSocket stream against a real control process."""

from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.api.app import Hub, create_app

from .loop_helpers import control_process

HDR = struct.Struct("<4sIIIQQ")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with control_process() as (proc, client):
        hub = Hub(client.seg.name)
        app = create_app(hub, recordings_dir=tmp_path_factory.mktemp("recordings"))
        with TestClient(app) as tc:
            yield tc, hub
        hub.close()


def decode(frame: bytes, names: list[str]) -> dict:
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


def test_status_and_state(api):
    """test that status reports a live loop with timing and state returns every record field"""
    tc, hub = api
    st = tc.get("/api/status").json()
    assert st["alive"] is True and st["tick_rate_hz"] == 2000.0
    assert st["timing"]["lateness_p99_us"] >= 0
    state = tc.get("/api/state").json()
    names = [s["name"] for s in tc.get("/api/signals").json()]
    assert set(state) == set(names) and "q_rad" in state


def test_patch_params_applies_in_the_loop_and_validates(api):
    """test that a valid patch reaches the loop and an out-of-range one is refused field by field, changing nothing"""
    tc, hub = api
    r = tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.031}})
    assert r.status_code == 200 and r.json()["values"]["position.rho_Nm"] == 0.031
    assert hub.seg.read_status()["config"]["position.rho_Nm"] == 0.031
    r = tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.05, "observer.g_dob_rad_s": 1e9}})
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert detail[0]["loc"] == ["body", "set", "observer.g_dob_rad_s"]
    assert hub.seg.read_status()["config"]["position.rho_Nm"] == 0.031  # nothing half-applied
    for bad in ({"set": {"position.rho_Nm": "x"}}, {"set": {"nominal.k": 1}}, {"set": {}}, {"sett": {}},
                {"set": {"position.switching": "bang"}}):
        assert tc.patch("/api/params", json=bad).status_code == 422, bad


def test_nan_and_inf_are_refused(api):
    """test that NaN and infinity are refused with 422 (strict JSON parsing or validation)"""
    tc, hub = api
    for body in ('{"set": {"position.rho_Nm": NaN}}', '{"set": {"position.rho_Nm": Infinity}}'):
        r = tc.patch("/api/params", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422
    r = tc.put("/api/sim/weight", content='{"weight_kg": NaN}', headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_reference_preview_then_apply(api):
    """test that preview returns peaks and torque without applying, and applying switches the loop's reference"""
    tc, hub = api
    ref = {"type": "waypoints", "points": [[0, 0], [0.5, 0.3], [1.5, -0.2], [2.0, 0.0]]}
    before = hub.seg.read_status()["reference"]["position"]
    p = tc.post("/api/reference/preview", json={"kind": "position", "reference": ref}).json()
    assert p["peak_velocity"] > 0 and p["peak_torque_Nm"] > 0 and len(p["t_s"]) == len(p["value"])
    assert hub.seg.read_status()["reference"]["position"] == before
    assert tc.put("/api/reference", json={"kind": "position", "reference": ref}).status_code == 200
    assert hub.seg.read_status()["reference"]["position"]["type"] == "waypoints"
    assert tc.put("/api/mode", json={"mode": "position"}).json()["mode"] == "position"
    too_many = {"type": "waypoints", "points": [[i * 0.01, 0] for i in range(10000)]}
    r = tc.post("/api/reference/preview", json={"kind": "position", "reference": too_many})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "points"
    big = tc.post("/api/reference/preview", json={"kind": "position",
                                                  "reference": {"type": "sine", "amplitude": 1.0, "frequency_hz": 12}})
    assert any("limit" in w for w in big.json()["warnings"])


def test_estop_latches_and_clear_releases(api):
    """test that the emergency stop latches a fault with zero torque and refuses mode changes until cleared"""
    tc, hub = api
    tc.post("/api/presets/fig4b")
    time.sleep(0.2)
    st = tc.post("/api/estop").json()
    assert "ESTOP" in st["fault"]["names"] and st["mode"] == "idle"
    time.sleep(0.05)
    assert tc.get("/api/state").json()["tau_m_applied_Nm"] == 0.0
    r = tc.put("/api/mode", json={"mode": "position"})
    assert r.status_code == 409 and "ESTOP" in r.json()["detail"]
    assert tc.post("/api/fault/clear").json()["fault"]["bits"] == 0


def test_presets_and_sim_controls(api):
    """test that presets load onto the loop and simulator controls change the simulated actuator"""
    tc, hub = api
    names = [p["name"] for p in tc.get("/api/presets").json()]
    assert "fig6c" in names
    assert tc.post("/api/presets/fig6c").json()["preset"]["name"] == "fig6c"
    assert tc.post("/api/presets/nope").status_code == 404
    assert tc.put("/api/sim/weight", json={"weight_kg": 0.3}).json()["weight_kg"] == 0.3
    sim = tc.post("/api/sim/disturbances", json={"type": "step", "torque_Nm": 0.1, "t0_s": 0, "t1_s": 1}).json()
    assert len(sim["disturbances"]) == 1
    assert tc.delete("/api/sim/disturbances").json()["disturbances"] == []
    assert tc.put("/api/sim/environment", json={"type": "wall", "q_wall_rad": 0.2}).json()["environment"]["type"] == "wall"
    assert tc.put("/api/sim/environment", json={"type": "moon"}).status_code == 422
    assert tc.put("/api/sim/human", json={"q_rad": 0.1}).status_code == 200
    assert tc.put("/api/sim/human", json={"q_rad": 7}).status_code == 422


def test_stream_sends_min_max_buckets(api):
    """test that the stream sends binary frames of min/max buckets of the subscribed signals"""
    tc, hub = api
    tc.post("/api/presets/fig4b")
    names = ["q_true_rad", "tau_m_applied_Nm"]
    with tc.websocket_connect("/ws/stream") as ws:
        ws.send_text(json.dumps({"signals": names, "rate_hz": 20, "buckets_per_s": 200}))
        frames = []
        t_end = time.monotonic() + 3
        while len(frames) < 5 and time.monotonic() < t_end:
            msg = ws.receive()
            if msg.get("bytes"):
                frames.append(decode(msg["bytes"], names))
        assert len(frames) >= 5
        f = frames[-1]
        assert f["k"] == 10 and f["nb"] >= 1
        lo, hi = f["tau_m_applied_Nm"]
        assert np.all(lo <= hi) and np.any(hi > lo)  # the torque varies within buckets: min < max
        assert np.all(np.diff(f["t"]) > 0)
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
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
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


def test_slow_stream_client_loses_frames_not_memory(tmp_path):
    """test that a client that stops reading makes the server skip ahead (lost records reported), with bounded backlog"""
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
            for _ in range(100):
                if server.started:
                    break
                time.sleep(0.05)
            ws = RawWebSocket(port, "/ws/stream")
            # 64 signals at full rate: ~1 MB/s, more than the socket buffers (≤ 4 MB) hold in 6 s
            names = ["q_rad", "q_true_rad", "theta_rad", "tau_m_Nm", "tau_m_applied_Nm", "d2_hat_rad_s2",
                     "d4_hat_rad_s2", "sigma"] * 8
            ws.send_text(json.dumps({"signals": names, "rate_hz": 60, "buckets_per_s": 2000}))
            time.sleep(6.0)  # read nothing: TCP backpressure stalls the server's sends
            lost, behind = 0, None
            t_end = time.monotonic() + 10
            while time.monotonic() < t_end and (lost == 0 or behind is None or behind > 2000):
                op, payload = ws.recv()
                if op == 2:
                    f = decode(payload, names)
                    lost += f["lost"]
                    behind = client.seg.write_count - f["seq_last"]
            assert lost > 0  # the server skipped ahead instead of queueing 6 s of data
            assert behind is not None and behind <= 2000  # and streams near the newest record again
            assert client.alive()
            ws.sock.close()
        finally:
            server.should_exit = True
            th.join(timeout=10)
            hub.close()


def test_recording_start_stop_list_download_delete(api, tmp_path):
    """test that a recording is made through the API, listed with its samples, downloaded intact and deleted"""
    tc, hub = api
    r = tc.post("/api/recordings/start", json={"name": "api test #1", "notes": "from the test"})
    assert r.status_code == 200, r.text
    name = r.json()["name"]
    assert name == "api_test_1.mcap"
    assert tc.post("/api/recordings/start", json={"name": "second"}).status_code == 409
    tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.021}})
    assert tc.post("/api/recordings/annotate", json={"text": "rho changed"}).status_code == 200
    time.sleep(1.0)
    stop = tc.post("/api/recordings/stop").json()
    assert stop["samples"] >= 1500 and stop["drops"] == 0
    listed = {x["name"]: x for x in tc.get("/api/recordings").json()["recordings"]}
    assert listed[name]["samples"] == stop["samples"] and listed[name]["size_bytes"] > 0
    data = tc.get(f"/api/recordings/{name}").content
    p = tmp_path / name
    p.write_bytes(data)
    from server.recording.mcap_io import read_recording

    records, events, meta = read_recording(p)
    assert records.size == stop["samples"] and np.all(np.diff(records["seq"].astype(np.int64)) == 1)
    kinds = {e.get("channel") for e in events}
    assert "annotation" in kinds and "command" in kinds
    assert tc.delete(f"/api/recordings/{name}").status_code == 200
    assert tc.get(f"/api/recordings/{name}").status_code == 404


@pytest.mark.parametrize("bad", ["..", "../x.mcap", "..%2F..%2Fetc%2Fpasswd", "%2Fetc%2Fpasswd", ".hidden.mcap",
                                 "a%00b.mcap", "x.txt", "..%5Cwin.mcap", "%2e%2e%2fx.mcap"])
def test_crafted_recording_names_are_refused(api, bad):
    """test that downloads and deletes of crafted names never reach outside recordings/"""
    tc, hub = api
    for method in (tc.get, tc.delete):
        r = method(f"/api/recordings/{bad}")
        assert r.status_code in (400, 404, 405, 422), (bad, r.status_code)
        assert b"root:" not in r.content


def test_experiment_runs_a_preset_and_returns_its_metrics(api):
    """test that POST /api/experiments runs a shortened preset on the live loop, records it and returns sim-named metrics"""
    tc, hub = api
    r = tc.post("/api/experiments", json={"preset": "fig6a", "duration_s": 3, "name": "exp-test"})
    assert r.status_code == 200, r.text
    run = r.json()
    assert run["state"] == "done", run["error"]
    m = run["metrics"]
    assert set(m) >= {"rms_error", "max_error", "hf_torque_rms", "torque_tv", "peak_torque", "saturated_fraction"}
    assert 0 < m["rms_error"] < 0.3
    assert run["recording"].endswith(".mcap") and run["drops"] == 0
    assert tc.get(f"/api/experiments/{run['id']}").json()["state"] == "done"
    assert tc.get("/api/experiments").json()[0]["id"] == run["id"]
    bad = tc.post("/api/experiments", json={"preset": "fig6a", "mode": "force"})
    assert bad.status_code == 422
    custom = tc.post("/api/experiments", json={"mode": "position", "record": False, "duration_s": 2,
                                               "reference": {"type": "sine", "amplitude": 0.1, "frequency_hz": 1},
                                               "gains": {"position.rho_Nm": 0.03}}).json()
    assert custom["state"] == "done" and custom["metrics"]["rms_error"] < 0.02
    tc.delete(f"/api/recordings/{run['recording']}")


def test_malformed_stream_messages_get_errors_and_the_stream_survives(api):
    """test that non-JSON, binary, ill-typed or out-of-range subscriptions get an error and the connection keeps streaming"""
    tc, hub = api
    bad = ["not json", "[1, 2]", '{"signals": "q_rad"}', '{"signals": []}', '{"signals": ["q_rad"], "rate_hz": 1e9}',
           '{"signals": ["q_rad"], "rate_hz": NaN}', '{"signals": ["q_rad"], "buckets_per_s": -1}',
           '{"signals": ["q_rad", 5]}', '{"signals": ["q_rad"], "rate_hz": true}', "x" * 70000]
    with tc.websocket_connect("/ws/stream") as ws:
        ws.send_text(json.dumps({"signals": ["q_rad"], "rate_hz": 30}))
        for text in bad:
            ws.send_text(text)
        ws.send_bytes(b"\x00\x01binary")
        errors, frames = 0, 0
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end and (errors < len(bad) + 1 or frames < 3):
            msg = ws.receive()
            if msg.get("text") and json.loads(msg["text"])["type"] == "error":
                errors += 1
            elif msg.get("bytes"):
                frames += 1
        assert errors == len(bad) + 1
        assert frames >= 3  # the first, valid subscription still streams


def test_stream_history_and_derived_error_signals(api):
    """test that history_s fills the first frame with the past and the derived error is q_des − q per record"""
    tc, hub = api
    tc.post("/api/presets/fig4b")
    time.sleep(1.5)
    names = ["q_des_rad", "q_rad", "e_q_rad"]
    with tc.websocket_connect("/ws/stream") as ws:
        ws.send_text(json.dumps({"signals": names, "rate_hz": 10, "buckets_per_s": 2000, "history_s": 1.0}))
        while True:
            msg = ws.receive()
            if msg.get("bytes"):
                f = decode(msg["bytes"], names)
                break
    assert f["k"] == 1 and f["nb"] >= 1900  # a second of history at once
    q_des, q, e = f["q_des_rad"][0], f["q_rad"][0], f["e_q_rad"][0]
    np.testing.assert_allclose(e, q_des.astype(np.float64) - q, atol=1e-6)
