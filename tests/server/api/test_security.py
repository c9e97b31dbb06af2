"""Tokens, origins and the one-panel control lease."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.api.app import create_app
from server.api.hub import Hub
from server.api.serve import _is_loopback
from tests.loop_helpers import control_process
from tests.server.api.test_api import decode
from tests.state_helpers import clean_status, live_status, ok

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def loop_hub():
    with control_process() as (proc, client):
        hub = Hub(client.seg.name)
        try:
            yield hub
        finally:
            hub.close()


@pytest.fixture(autouse=True)
def clean_loop(request, tmp_path) -> None:
    """Every test using the loop starts from a clean state (no fault, idle, simulator at rest)."""
    if "loop_hub" in request.fixturenames:
        app = create_app(request.getfixturevalue("loop_hub"), recordings_dir=tmp_path / "clean")
        with TestClient(app) as tc:
            clean_status(tc)


def first_frame(ws, names: list[str]) -> dict:
    """The first binary stream frame (status texts skipped), decoded."""
    for _ in range(100):
        msg = ws.receive()
        if msg.get("bytes"):
            return decode(msg["bytes"], names)
        assert msg.get("text") and json.loads(msg["text"])["type"] == "status", msg
    pytest.fail("no data frame in 100 messages")


def test_token_required_for_api_and_stream(loop_hub, tmp_path):
    """test that with a token every /api call and the stream need it (refused calls change nothing),
    and with it the stream carries the loop's live state"""
    app = create_app(loop_hub, token=TOKEN, recordings_dir=tmp_path)
    with TestClient(app) as tc:
        bearer = {"Authorization": f"Bearer {TOKEN}"}
        version = loop_hub.seg.read_status()["cmd_version"]
        for r in (tc.get("/api/status"), tc.get("/api/status", headers={"Authorization": "Bearer wrong"}),
                  tc.get(f"/api/status?token={TOKEN}x"), tc.put("/api/mode", json={"mode": "position"}),
                  tc.post("/api/estop"), tc.get("/api/recordings")):
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", r.request.url
            assert "token" in r.json()["detail"]
        assert loop_hub.seg.read_status()["cmd_version"] == version and loop_hub.seg.fault == 0  # nothing happened
        assert live_status(tc, headers=bearer)["alive"] is True
        assert live_status(tc, f"/api/status?token={TOKEN}")["alive"] is True
        assert tc.get("/").status_code == 200  # the panel's files need no token
        with pytest.raises(WebSocketDisconnect) as exc:
            with tc.websocket_connect("/ws/stream") as ws:
                ws.receive()
        assert exc.value.code == 1008
        with tc.websocket_connect(f"/ws/stream?token={TOKEN}") as ws:
            ws.send_text(json.dumps({"signals": ["q_rad", "q_true_rad"], "rate_hz": 30, "buckets_per_s": 2000}))
            f = first_frame(ws, ["q_rad", "q_true_rad"])
            state = ok(tc.get("/api/state", headers=bearer))
        assert f["nb"] >= 1 and f["k"] == 1
        q_lo, q_hi = f["q_rad"]
        assert np.all(np.isfinite(q_lo)) and np.all(q_lo == q_hi)  # one tick per bucket: min == max
        assert np.all(np.isfinite(f["q_true_rad"][0]))
        # the frame is the loop's state: the idle link swings slowly (< 5 rad/s), so its angle
        # in the frame is within a few tenths of a radian of the newest state read just after
        assert f["seq_last"] <= state["seq"]
        dt_s = (state["seq"] - f["seq_last"]) / loop_hub.seg.tick_rate_hz
        assert abs(float(q_lo[-1]) - state["q_rad"]) <= 0.01 + 5.0 * dt_s, (q_lo[-1], state["q_rad"], dt_s)


def test_cross_origin_mutations_refused(loop_hub, tmp_path):
    """test that a mutating call or a stream from a foreign origin is refused (CORS closed by
    default), changing nothing, while same-origin calls and reads work"""
    app = create_app(loop_hub, recordings_dir=tmp_path)
    evil = {"Origin": "http://evil.example"}
    with TestClient(app) as tc:
        version = loop_hub.seg.read_status()["cmd_version"]
        for r in (tc.post("/api/estop", headers=evil), tc.put("/api/mode", json={"mode": "position"}, headers=evil),
                  tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.05}}, headers=evil)):
            assert r.status_code == 403 and "evil.example" in r.json()["detail"]
        st = ok(tc.get("/api/status"))
        assert st["fault"]["bits"] == 0 and st["mode"] == "idle" and st["cmd_version"] == version  # nothing happened
        assert ok(tc.put("/api/mode", json={"mode": "idle"}, headers={"Origin": "http://testserver"}))["mode"] == "idle"
        r = tc.get("/api/status", headers=evil)  # reads are not mutations, but CORS gives the page no access
        assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
        with pytest.raises(WebSocketDisconnect) as exc:
            with tc.websocket_connect("/ws/stream", headers=evil) as ws:
                ws.receive()
        assert exc.value.code == 1008


def test_a_listed_cors_origin_is_allowed(loop_hub, tmp_path):
    """test that an origin given in cors_origins may mutate and stream, gets CORS headers and a
    preflight answer, while others stay refused"""
    lab = {"Origin": "http://lab.example"}
    app = create_app(loop_hub, recordings_dir=tmp_path, cors_origins=("http://lab.example",))
    with TestClient(app) as tc:
        r = tc.put("/api/mode", json={"mode": "idle"}, headers=lab)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "http://lab.example"
        pre = tc.options("/api/mode", headers={**lab, "Access-Control-Request-Method": "PUT",
                                               "Access-Control-Request-Headers": "content-type,x-sealab-client"})
        assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == "http://lab.example"
        assert "x-sealab-client" in pre.headers["access-control-allow-headers"].lower()
        r = tc.post("/api/estop", headers={"Origin": "http://evil.example"})
        assert r.status_code == 403 and loop_hub.seg.fault == 0
        with tc.websocket_connect("/ws/stream", headers=lab) as ws:
            ws.send_text(json.dumps({"signals": ["q_rad"], "rate_hz": 30}))
            f = first_frame(ws, ["q_rad"])
        assert f["nb"] >= 1 and np.all(np.isfinite(f["q_rad"][0]))


def test_one_panel_holds_control_others_watch_until_take_over(loop_hub, tmp_path):
    """test that a second panel is refused (nothing applied) until it takes over, the e-stop always
    works, scripts are not blocked"""
    app = create_app(loop_hub, recordings_dir=tmp_path)
    a, b = {"X-SEALab-Client": "panel-a"}, {"X-SEALab-Client": "panel-b"}
    with TestClient(app) as tc:
        rho = loop_hub.seg.read_status()["config"]["position.rho_Nm"]
        assert ok(tc.put("/api/mode", json={"mode": "idle"}, headers=a))["mode"] == "idle"
        d = ok(tc.get("/api/control", headers=b))
        assert d["holder"] == "panel-a" and d["you_hold"] is False
        r = tc.patch("/api/params", json={"set": {"position.rho_Nm": rho * 2}}, headers=b)
        assert r.status_code == 409 and "take over" in r.json()["detail"]
        assert loop_hub.seg.read_status()["config"]["position.rho_Nm"] == rho  # refused: not applied
        st = ok(tc.post("/api/estop", headers=b))  # safety first, whoever asks
        assert "ESTOP" in st["fault"]["names"]
        assert ok(tc.post("/api/fault/clear", headers=a))["fault"]["bits"] == 0
        assert ok(tc.post("/api/control/take", headers=b))["you_hold"] is True
        assert ok(tc.get("/api/control", headers=a))["holder"] == "panel-b"
        r = tc.put("/api/mode", json={"mode": "idle"}, headers=a)
        assert r.status_code == 409 and "take over" in r.json()["detail"]
        assert ok(tc.patch("/api/params", json={"set": {"position.rho_Nm": rho * 2}}, headers=b))["values"][
            "position.rho_Nm"] == rho * 2
        assert ok(tc.put("/api/mode", json={"mode": "idle"}))["mode"] == "idle"  # a script
        assert ok(tc.post("/api/control/release", headers=b))["holder"] is None
        assert ok(tc.get("/api/control"))["holder"] is None
        ok(tc.patch("/api/params", json={"set": {"position.rho_Nm": rho}}))


def test_a_panel_lease_ends_when_its_stream_closes(loop_hub, tmp_path):
    """test that a panel's control lease ends when its last stream closes, so another panel may act"""
    app = create_app(loop_hub, recordings_dir=tmp_path)
    a, b = {"X-SEALab-Client": "panel-a"}, {"X-SEALab-Client": "panel-b"}
    with TestClient(app) as tc:
        with tc.websocket_connect("/ws/stream?client=panel-a") as ws:
            ws.send_text(json.dumps({"signals": ["q_rad"]}))
            assert ok(tc.put("/api/mode", json={"mode": "idle"}, headers=a))["mode"] == "idle"
            assert tc.put("/api/mode", json={"mode": "idle"}, headers=b).status_code == 409
            first_frame(ws, ["q_rad"])
        from server.testing.waiting import wait_until

        wait_until(lambda: tc.get("/api/control").json()["holder"] is None, timeout_s=10,
                   what="the lease released with the stream", describe=lambda: tc.get("/api/control").json())
        assert ok(tc.put("/api/mode", json={"mode": "idle"}, headers=b))["mode"] == "idle"


def test_loopback_detection():
    """test that only loopback addresses count as local (others need a token)"""
    assert _is_loopback("127.0.0.1") and _is_loopback("::1") and _is_loopback("localhost") and _is_loopback("127.5.5.5")
    assert not _is_loopback("0.0.0.0") and not _is_loopback("192.168.1.10") and not _is_loopback("example.org")


def test_viser_proxy_needs_the_token_too(loop_hub, tmp_path):
    """test that the 3D view's proxied websocket is refused without the token, and that ?token= on
    the page sets a cookie for it"""
    from tests.serve_helpers import free_port

    app = create_app(loop_hub, token="tok-12345", viser_port=free_port(), recordings_dir=tmp_path)
    with TestClient(app) as tc:
        with pytest.raises(WebSocketDisconnect) as exc:
            with tc.websocket_connect("/viser") as ws:
                ws.receive()
        assert exc.value.code == 1008
        assert tc.get("/viser/").status_code == 401
        r = tc.get("/viser/?token=tok-12345")  # viser is not running: 502, but the cookie is set
        cookie = r.headers.get("set-cookie", "")
        assert r.status_code == 502 and "sealab_token=tok-12345" in cookie
        assert "httponly" in cookie.lower() and "samesite=strict" in cookie.lower() and "path=/viser" in cookie.lower()
