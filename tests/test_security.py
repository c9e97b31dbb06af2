"""Tokens, origins and the one-panel control lease."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.api.app import Hub, create_app
from server.api.serve import _is_loopback

from .loop_helpers import control_process


@pytest.fixture(scope="module")
def loop_hub():
    with control_process() as (proc, client):
        hub = Hub(client.seg.name)
        yield hub
        hub.close()


def test_token_required_for_api_and_stream(loop_hub, tmp_path):
    """test that with a token every /api call and the stream need it, and the panel files do not"""
    app = create_app(loop_hub, token="s3cret-token", recordings_dir=tmp_path)
    with TestClient(app) as tc:
        assert tc.get("/api/status").status_code == 401
        assert tc.get("/api/status", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert tc.get("/api/status", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
        assert tc.get("/api/status?token=s3cret-token").status_code == 200
        assert tc.put("/api/mode", json={"mode": "idle"}).status_code == 401
        with pytest.raises(WebSocketDisconnect) as exc:
            with tc.websocket_connect("/ws/stream") as ws:
                ws.receive()
        assert exc.value.code == 1008
        with tc.websocket_connect("/ws/stream?token=s3cret-token") as ws:
            ws.send_text('{"signals": ["q_rad"]}')
            assert ws.receive()  # data or status


def test_cross_origin_mutations_refused(loop_hub, tmp_path):
    """test that a mutating call or a stream from a foreign origin is refused (CORS closed by default)"""
    app = create_app(loop_hub, recordings_dir=tmp_path)
    with TestClient(app) as tc:
        r = tc.post("/api/estop", headers={"Origin": "http://evil.example"})
        assert r.status_code == 403
        assert tc.get("/api/status").json()["fault"]["bits"] == 0  # nothing happened
        assert tc.put("/api/mode", json={"mode": "idle"}, headers={"Origin": "http://testserver"}).status_code == 200
        assert "access-control-allow-origin" not in tc.get("/api/status", headers={"Origin": "http://evil.example"}).headers
        with pytest.raises(WebSocketDisconnect):
            with tc.websocket_connect("/ws/stream", headers={"Origin": "http://evil.example"}) as ws:
                ws.receive()


def test_one_panel_holds_control_others_watch_until_take_over(loop_hub, tmp_path):
    """test that a second panel is refused until it takes over, the e-stop always works, scripts are not blocked"""
    app = create_app(loop_hub, recordings_dir=tmp_path)
    a, b = {"X-SEALab-Client": "panel-a"}, {"X-SEALab-Client": "panel-b"}
    with TestClient(app) as tc:
        assert tc.put("/api/mode", json={"mode": "idle"}, headers=a).status_code == 200
        assert tc.get("/api/control", headers=b).json()["holder"] == "panel-a"
        r = tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.03}}, headers=b)
        assert r.status_code == 409 and "take over" in r.json()["detail"]
        assert tc.post("/api/estop", headers=b).status_code == 200  # safety first, whoever asks
        assert tc.post("/api/fault/clear", headers=a).status_code == 200
        assert tc.post("/api/control/take", headers=b).json()["you_hold"] is True
        assert tc.put("/api/mode", json={"mode": "idle"}, headers=a).status_code == 409
        assert tc.put("/api/mode", json={"mode": "idle"}, headers=b).status_code == 200
        assert tc.put("/api/mode", json={"mode": "idle"}).status_code == 200  # a script
        tc.post("/api/control/release", headers=b)
        assert tc.get("/api/control").json()["holder"] is None


def test_loopback_detection():
    """test that only loopback addresses count as local (others need a token)"""
    assert _is_loopback("127.0.0.1") and _is_loopback("::1") and _is_loopback("localhost") and _is_loopback("127.5.5.5")
    assert not _is_loopback("0.0.0.0") and not _is_loopback("192.168.1.10") and not _is_loopback("example.org")


def test_viser_proxy_needs_the_token_too(loop_hub, tmp_path):
    """test that the 3D view's proxied websocket is refused without the token, and that ?token= on the page sets a cookie for it"""
    from .serve_helpers import free_port

    app = create_app(loop_hub, token="tok-12345", viser_port=free_port(), recordings_dir=tmp_path)
    with TestClient(app) as tc:
        with pytest.raises(WebSocketDisconnect) as exc:
            with tc.websocket_connect("/viser") as ws:
                ws.receive()
        assert exc.value.code == 1008
        assert tc.get("/viser/").status_code == 401
        r = tc.get("/viser/?token=tok-12345")  # viser is not running: 502, but the cookie is set
        assert r.status_code == 502 and "sealab_token" in r.headers.get("set-cookie", "")
