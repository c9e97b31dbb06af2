"""The viser view and its proxy against a real control process.

One control process, one :class:`ViserView` and one FastAPI app (only the proxy router) in
uvicorn are shared by the module.  Browser actions are simulated by a WebSocket client that
speaks viser's wire protocol through the proxy (msgpack messages out; zstd+msgpack frames
in), so the GUI and drag paths run exactly as a browser drives them.
"""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time
from typing import Any, Callable

import httpx
import msgspec
import numpy as np
import pytest
import uvicorn
import viser
import websockets
import zstandard
from fastapi import FastAPI

from control_core.limits import check_updates
from server.viser_proxy import viser_proxy_router
from server.viser_view import ViserView, _angle_about_joint, _quat_about_joint
from tests.loop_helpers import control_process

SUBPROTOCOL = f"viser-v{viser.__version__}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(pred: Callable[[], Any], timeout_s: float = 5.0, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        out = pred()
        if out:
            return out
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _decode_frame(frame: bytes) -> list[dict]:
    """viser server → client frame: u64 msgpack size, u64 compressed size, zstd(msgpack)."""
    size, csize = struct.unpack_from("<QQ", frame)
    payload = zstandard.ZstdDecompressor().decompress(frame[16:16 + csize], max_output_size=size)
    return msgspec.msgpack.decode(payload)["messages"]


class FakeBrowser:
    """A viser client over the proxy: collects the messages it gets, sends what a browser sends."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.messages: list[dict] = []
        self.ws: Any = None

    async def __aenter__(self) -> "FakeBrowser":
        self.ws = await websockets.connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None)
        self._reader = asyncio.create_task(self._read())
        # viser registers a client (and runs GUI callbacks for it) after its first camera message
        await self.send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.3, -0.7, 0.4),
                         "fov": 1.3, "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640,
                         "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)})
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._reader.cancel()
        await self.ws.close()

    async def _read(self) -> None:
        async for frame in self.ws:
            self.messages.extend(_decode_frame(frame))

    async def send(self, message: dict) -> None:
        await self.ws.send(msgspec.msgpack.encode(message))

    async def wait_for(self, pred: Callable[[dict], bool], timeout_s: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.messages:
                if pred(m):
                    return m
            await asyncio.sleep(0.02)
        raise AssertionError(f"no matching viser message within {timeout_s} s")


class Rig:
    """What the fixture yields: the loop client, the view, the proxy's base URL and call logs."""

    def __init__(self, client: Any, view: ViserView, base: str, params_calls: list, hold_calls: list) -> None:
        self.client, self.view, self.base = client, view, base
        self.params_calls, self.hold_calls = params_calls, hold_calls

    @property
    def ws_url(self) -> str:
        return self.base.replace("http://", "ws://") + "/viser"

    def config(self) -> dict:
        return self.client.seg.read_status()["config"]

    def browse(self, coro_fn: Callable[[FakeBrowser], Any]) -> Any:
        async def run() -> Any:
            async with FakeBrowser(self.ws_url) as b:
                return await coro_fn(b)

        return asyncio.run(run())


@pytest.fixture(scope="module")
def rig():
    with control_process() as (_proc, client):
        params_calls: list[dict] = []
        hold_calls: list[float | None] = []

        def set_params(updates: dict) -> None:  # as the server does: validate, then command the loop
            params_calls.append(dict(updates))
            errors = check_updates(updates)
            if errors:
                raise ValueError("; ".join(f"{k}: {v}" for k, v in errors.items()))
            client.command({"op": "params", "set": updates})

        def set_human_hold(q: float | None) -> None:
            hold_calls.append(q)
            client.command({"op": "sim", "action": "human_hold", "q_rad": q})

        view = ViserView(client, port=_free_port(), set_params=set_params, set_human_hold=set_human_hold)
        view.start()
        app = FastAPI()
        app.include_router(viser_proxy_router(view.port))
        port = _free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        _wait_for(lambda: server.started, 10.0, "uvicorn")
        try:
            yield Rig(client, view, f"http://127.0.0.1:{port}", params_calls, hold_calls)
        finally:
            server.should_exit = True
            thread.join(timeout=10)
            view.stop()


def test_proxy_serves_the_viser_client_html(rig):
    """test that GET /viser/ through the proxy returns viser's client page, gzip passed through."""
    r = httpx.get(rig.base + "/viser/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert "<title>Viser</title>" in r.text and '<div id="root">' in r.text
    with httpx.stream("GET", rig.base + "/viser/", headers={"Accept-Encoding": "gzip"}) as raw:
        assert raw.headers.get("content-encoding") == "gzip"
    assert httpx.get(rig.base + "/viser/no-such-file").status_code == 404


def test_proxy_redirects_the_bare_prefix(rig):
    """test that /viser (no slash) redirects to /viser/ so the page's relative URLs resolve."""
    r = httpx.get(rig.base + "/viser?darkMode", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/viser/?darkMode"


def test_proxy_websocket_relays_viser_messages(rig):
    """test that a WebSocket at /viser (where the page connects) gets viser's scene and GUI."""

    async def check(b: FakeBrowser) -> None:
        assert b.ws.subprotocol == SUBPROTOCOL
        await b.wait_for(lambda m: m["type"] == "FrameMessage" and m.get("name") == "/sea/link")
        await b.wait_for(lambda m: m["type"] == "GuiSliderMessage" and m["props"]["hint"] == "position.rho_Nm")
        # live updates keep coming: the link's orientation
        n0 = len(b.messages)
        await b.wait_for(lambda m: m is not None and len(b.messages) > n0 + 3)

    rig.browse(check)


def test_proxy_relays_viser_version_refusal(rig):
    """test that viser's close code 1002 for a client of another version reaches the client."""

    async def run() -> websockets.ConnectionClosed:
        async with websockets.connect(rig.ws_url, subprotocols=["viser-v0.0.0"]) as ws:
            with pytest.raises(websockets.ConnectionClosed) as info:
                await asyncio.wait_for(ws.recv(), 5)
            return info.value

    closed = asyncio.run(run())
    assert closed.rcvd is not None and closed.rcvd.code == 1002 and "mismatch" in closed.rcvd.reason


def test_proxy_drops_share_url_requests():
    """test that a browser's request for a public share tunnel is not relayed to viser."""
    from server.viser_proxy import _is_share_request

    assert _is_share_request(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
    assert not _is_share_request(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": "x",
                                                         "updates": {"value": "ShareUrl"}}))


def test_scene_has_the_actuator_nodes(rig):
    """test that motor, mark, spring, link, weight, wall and handle nodes are in viser's scene."""
    names = set(rig.view.server.scene._handle_from_node_name)
    for name in ("/sea/motor/body", "/sea/motor/theta/mark", "/sea/spring", "/sea/link", "/sea/link/bar",
                 "/sea/link/weight", "/sea/wall/plate", "/sea/human_handle"):
        assert name in names, name


def test_link_orientation_follows_q(rig):
    """test that the link node's orientation is the loop's q (holding, then tracking a sine)."""
    c = rig.client
    c.command({"ops": [{"op": "reference", "kind": "position", "reference": {"type": "constant", "value": 0.4}},
                       {"op": "mode", "mode": "position"}]})
    try:
        def settled() -> bool:
            rec = c.latest()
            return abs(float(rec["q_true_rad"]) - 0.4) < 0.01 and abs(float(rec["q_dot_rad_s"])) < 0.05

        _wait_for(settled, 10.0, "the link to settle at 0.4 rad")
        time.sleep(0.2)
        q = float(c.latest()["q_true_rad"])
        assert _angle_about_joint(rig.view.nodes["link"].wxyz) == pytest.approx(q, abs=0.01)
        # wxyz is a rotation about the joint axis (world −Y) by q
        np.testing.assert_allclose(rig.view.nodes["link"].wxyz, _quat_about_joint(q), atol=0.01)

        c.command({"op": "reference", "kind": "position",
                   "reference": {"type": "sine", "amplitude": 0.3, "frequency_hz": 0.5, "offset": 0.4}})
        drawn, lag = [], []
        for _ in range(40):
            time.sleep(0.05)
            while True:  # the node's pose and the record it was drawn from, consistently
                before = rig.view.last_drawn
                angle = _angle_about_joint(rig.view.nodes["link"].wxyz)
                if before is not None and rig.view.last_drawn is before:
                    break
            seq = before[0]
            win = c.window(4000)
            rec = win[win["seq"] == seq]
            assert rec.size == 1
            assert angle == pytest.approx(float(rec["q_true_rad"][0]), abs=1e-4)
            drawn.append(angle)
            lag.append((int(win["seq"][-1]) - seq) / 2000.0)
        assert np.ptp(drawn) > 0.3  # it moved
        # the drawn record is normally at most a refresh period old (a loaded machine may stall it)
        assert np.median(lag) < 0.05
    finally:
        c.command({"op": "mode", "mode": "idle"})


def test_gui_slider_edit_calls_set_params_and_reaches_the_loop(rig):
    """test that a browser's slider edit calls set_params({name: value}) once and the loop applies it."""
    rig.params_calls.clear()

    async def edit(b: FakeBrowser) -> None:
        slider = await b.wait_for(lambda m: m["type"] == "GuiSliderMessage"
                                  and m["props"]["hint"] == "position.rho_Nm")
        await b.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": 0.05}})
        await asyncio.to_thread(_wait_for, lambda: rig.config()["position.rho_Nm"] == 0.05, 5.0, "loop config")

    rig.browse(edit)
    assert rig.params_calls == [{"position.rho_Nm": 0.05}]
    # both widgets of the name show it (slider + exact number box), and nothing was echoed
    assert [b.handle.value for b in rig.view.bindings["position.rho_Nm"]] == [0.05, 0.05]
    time.sleep(0.3)
    assert rig.params_calls == [{"position.rho_Nm": 0.05}]


def test_dropdown_edit_sets_the_switching_law(rig):
    """test that choosing a switching law in the dropdown reaches the loop."""
    rig.params_calls.clear()

    async def edit(b: FakeBrowser) -> None:
        dd = await b.wait_for(lambda m: m["type"] == "GuiDropdownMessage" and m["props"]["hint"] == "force.switching")
        await b.send({"type": "GuiUpdateMessage", "uuid": dd["uuid"], "updates": {"value": "quasi"}})
        await asyncio.to_thread(_wait_for, lambda: rig.config()["force.switching"] == "quasi", 5.0, "loop config")

    rig.browse(edit)
    assert rig.params_calls == [{"force.switching": "quasi"}]


def test_loop_config_change_updates_the_slider_without_echo(rig):
    """test that a change made elsewhere (through the loop) moves the slider and is not sent back."""
    rig.params_calls.clear()
    rig.client.command({"op": "params", "set": {"position.g_smc_rad_s": 310.0, "observer.g_dob_rad_s": 640.0}})
    binds = rig.view.bindings
    _wait_for(lambda: binds["position.g_smc_rad_s"][0].handle.value == 310.0, 2.0, "slider update")
    _wait_for(lambda: binds["observer.g_dob_rad_s"][0].handle.value == 640.0, 2.0, "slider update")
    time.sleep(0.3)
    assert rig.params_calls == []


def test_refused_edit_snaps_back_and_is_reported(rig):
    """test that an edit the server refuses shows its error and the widget returns to the loop's value."""
    before = rig.config()["force.c0_rad_s"]
    binding = rig.view.bindings["force.c0_rad_s"][0]
    rig.view._on_user_edit(binding, 5000.0)  # what a user edit does, with a value outside PARAM_LIMITS
    _wait_for(lambda: "force.c0_rad_s" in rig.view.last_error, 2.0, "the error")
    _wait_for(lambda: binding.handle.value == before, 2.0, "snap back")
    assert rig.config()["force.c0_rad_s"] == before


def test_dragging_the_handle_holds_and_releases_the_human(rig):
    """test that dragging the ring calls set_human_hold(angle) and releasing calls set_human_hold(None)."""
    rig.hold_calls.clear()
    angle = 0.7

    async def drag(b: FakeBrowser) -> None:
        name = "/sea/human_handle"
        await b.wait_for(lambda m: m["type"] == "TransformControlsMessage" and m["name"] == name)
        await b.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": ""})
        await b.send({"type": "TransformControlsUpdateMessage", "name": name, "owner": "",
                      "wxyz": _quat_about_joint(angle), "position": (0.0, 0.03, 0.0)})
        await asyncio.to_thread(_wait_for, lambda: rig.hold_calls and rig.hold_calls[-1] is not None
                                and abs(rig.hold_calls[-1] - angle) < 1e-6, 3.0, "the hold")
        await asyncio.to_thread(_wait_for, lambda: rig.client.seg.read_status()["sim"]["environment"]["type"]
                                == "human", 3.0, "the loop to hold the human")
        await asyncio.to_thread(_wait_for, lambda: rig.view.nodes["human_target"].visible, 2.0, "the ghost hand")
        await b.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": ""})
        await asyncio.to_thread(_wait_for, lambda: rig.hold_calls[-1:] == [None], 3.0, "the release")

    rig.browse(drag)
    # the grab (phase "start") may hold the link where it was; then the dragged angle, then release
    assert rig.hold_calls[-2:] == [pytest.approx(angle, abs=1e-6), None]
    assert rig.view._hold_rad is None


def test_browser_leaving_mid_drag_releases_the_human(rig):
    """test that closing the tab while dragging releases the hold."""
    rig.hold_calls.clear()

    async def drag(b: FakeBrowser) -> None:
        name = "/sea/human_handle"
        await b.wait_for(lambda m: m["type"] == "TransformControlsMessage" and m["name"] == name)
        await b.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": ""})
        await b.send({"type": "TransformControlsUpdateMessage", "name": name, "owner": "",
                      "wxyz": _quat_about_joint(-0.5), "position": (0.0, 0.03, 0.0)})
        await asyncio.to_thread(_wait_for, lambda: rig.hold_calls and rig.hold_calls[-1] is not None, 3.0, "hold")

    rig.browse(drag)  # leaves without a drag end
    _wait_for(lambda: rig.hold_calls[-1:] == [None], 5.0, "the release on disconnect")


def test_angle_helpers_round_trip():
    """test that the joint-axis quaternion and its inverse agree over (−π, π]."""
    for a in np.linspace(-3.1, 3.1, 13):
        assert _angle_about_joint(_quat_about_joint(a)) == pytest.approx(a, abs=1e-12)


def test_view_thread_is_cheap(rig):
    """test that the refresh thread at 30 Hz uses well under a core (its CPU time is printed)."""
    s0 = (rig.view.stats.frames, rig.view.stats.cpu_s, rig.view.stats.wall_s)
    time.sleep(2.0)
    s = rig.view.stats
    frames, cpu, wall = s.frames - s0[0], s.cpu_s - s0[1], s.wall_s - s0[2]
    print(f"viser view: {frames} frames in {wall:.2f} s, refresh-thread CPU {100 * cpu / wall:.1f} %")
    assert frames / wall == pytest.approx(30.0, rel=0.25)
    assert cpu / wall < 0.25
    assert s.errors == 0
