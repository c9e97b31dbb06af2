"""The viser view and its proxy, wired as ``sealab serve`` wires them, on a real control process.

The module shares one control process (its output in a file of the test's tmp folder), one
real :class:`~server.api.hub.Hub`, the view built by :meth:`ViserView.for_hub` (a GUI edit or a
drag goes through ``hub.command`` exactly as in ``sealab serve``) and the full app of
:func:`~server.api.app.create_app` (REST API + the ``/viser`` proxy) in uvicorn.  Every command
the hub applies is logged (``hub.listeners``), so a test sees what the view really sent.

Each test starts from a known state, asserted by the ``clean`` fixture: through the REST API
no fault, idle, enabled, no preset, no human hold, no disturbance, free motion, the default
weight, parameters and references; the link put at rest hanging straight down
(``HANG_RAD``, no torque needed) and seen at rest in the ring; the view holding nothing,
nothing waiting to be sent, every widget showing the loop's value.

Browser actions are simulated by a WebSocket client that speaks viser's wire protocol through
the proxy (msgpack messages out; zstd+msgpack frames in), so the GUI and drag paths run
exactly as a browser drives them.  The last test drives the 3D view of a real ``sealab serve``
the same way, to show that the server wires its view as :meth:`ViserView.for_hub` does.
"""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import msgspec
import numpy as np
import pytest
import uvicorn
import viser
import websockets
import zstandard

from server.api.app import create_app
from server.api.hub import Hub
from server.api.viser_view import (
    _UNSET,
    EDIT_HOLD_S,
    ViserView,
    _angle_about_joint,
    _quat_about_joint,
)
from server.testing.browser import sealab_server, warm_up
from server.testing.waiting import wait_until
from tests.leakcheck_plugin import test_segment_name
from tests.state_helpers import clean_status, ok

SUBPROTOCOL = f"viser-v{viser.__version__}"
REPO = Path(__file__).resolve().parents[3]
HANG_RAD = -math.pi / 2  #: the link hanging straight down: at rest with zero torque
HOLD_RAD = -1.2  #: a position held by the controller, 0.37 rad above hanging
SINE = {"type": "sine", "amplitude": 0.3, "frequency_hz": 0.5, "offset": HOLD_RAD}  # rad, Hz


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _decode_frame(frame: bytes) -> list[dict]:
    """viser server → client frame: u64 msgpack size, u64 compressed size, zstd(msgpack)."""
    size, csize = struct.unpack_from("<QQ", frame)
    payload = zstandard.ZstdDecompressor().decompress(frame[16:16 + csize], max_output_size=size)
    return msgspec.msgpack.decode(payload)["messages"]


class FakeBrowser:
    """A viser client over the proxy: collects the messages it gets, sends what a browser
    sends.  With ``ring`` (a LoopClient) it also notes, for every orientation update of the
    link, the newest record in the ring when the update arrived."""

    def __init__(self, url: str, ring: Any = None, *, keep: bool = True) -> None:
        self.url = url
        self.ring = ring
        self.keep = keep  #: keep the messages (a watcher that stays for the module does not)
        self.messages: list[dict] = []
        #: (link angle about the joint in rad, newest ring seq at arrival)
        self.link_updates: list[tuple[float, int]] = []
        self.ws: Any = None

    async def __aenter__(self) -> FakeBrowser:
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
            messages = _decode_frame(frame)
            if self.ring is not None:
                newest = int(self.ring.latest()["seq"])
                for m in messages:
                    if m["type"] == "SetOrientationMessage" and m["name"] == "/sea/link":
                        self.link_updates.append((_angle_about_joint(m["wxyz"]), newest))
            if self.keep:
                self.messages.extend(messages)

    async def send(self, message: dict) -> None:
        await self.ws.send(msgspec.msgpack.encode(message))

    async def wait_for(self, pred: Callable[[dict], bool], timeout_s: float = 10.0, what: str = "message") -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.messages:
                if pred(m):
                    return m
            await asyncio.sleep(0.02)
        raise AssertionError(f"no viser {what} within {timeout_s} s; types seen: "
                             f"{sorted({m['type'] for m in self.messages})}")

    async def until(self, cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
        """Wait (without blocking the reader) until ``cond()`` is truthy."""
        return await asyncio.to_thread(wait_until, cond, timeout_s=timeout_s, what=what)


class Watcher:
    """A viser client that stays connected through the proxy, as a browser showing the 3D view
    does (the view draws its scene only while a client watches); on a thread of its own."""

    def __init__(self, url: str) -> None:
        self.url = url
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._browser: FakeBrowser | None = None

    def connect(self) -> None:
        if self._browser is not None:
            return
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="viser-watcher", daemon=True)
        self._thread.start()
        browser = FakeBrowser(self.url, keep=False)
        self._browser = asyncio.run_coroutine_threadsafe(browser.__aenter__(), self._loop).result(20)

    def close(self) -> None:
        if self._browser is None or self._loop is None or self._thread is None:
            return
        try:
            asyncio.run_coroutine_threadsafe(self._browser.__aexit__(None, None, None), self._loop).result(20)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=10)
            self._loop.close()
            self._browser = self._loop = self._thread = None


class Rig:
    """The module's control process, hub, view and app; the commands the hub applied; a
    viser client watching the scene (:class:`Watcher`)."""

    def __init__(self, proc: subprocess.Popen, log_path: Path, hub: Hub, view: ViserView, base: str) -> None:
        self.proc, self.log_path, self.hub, self.view, self.base = proc, log_path, hub, view, base
        self.watcher = Watcher(self.ws_url)
        self.client = hub.client
        self.http = httpx.Client(base_url=base, timeout=10.0)
        self.commands: list[dict] = []  # every command applied through the hub, without its version
        hub.listeners.append(lambda cmd: self.commands.append({k: v for k, v in cmd.items() if k != "version"}))
        params = ok(self.http.get("/api/params"), "initial params")["values"]
        self.initial_params = {k: v for k, v in params.items() if v is not None}
        loop = hub.loop_status()
        self.initial_references = {k: loop["reference"][k] for k in ("position", "force")}

    @property
    def ws_url(self) -> str:
        return self.base.replace("http://", "ws://") + "/viser"

    def config(self) -> dict:
        return self.client.seg.read_status()["config"]

    def sim(self) -> dict:
        return ok(self.http.get("/api/sim"), "GET /api/sim")

    def log(self) -> str:
        """The control process's output (its last 4000 characters) and whether it runs."""
        state = "running" if self.proc.poll() is None else f"exited with {self.proc.returncode}"
        try:
            text = self.log_path.read_text(errors="replace")[-4000:]
        except OSError as exc:
            text = f"(no log: {exc})"
        return f"control process {state}; output:\n{text}"

    def browse(self, coro_fn: Callable[[FakeBrowser], Any], ring: bool = False) -> Any:
        async def run() -> Any:
            async with FakeBrowser(self.ws_url, self.client if ring else None) as b:
                return await coro_fn(b)

        return asyncio.run(run())

    def track(self, reference: dict) -> None:
        """Position control of ``reference`` through the REST API (each call asserted), from
        the end of its approach (the link starts where it hangs)."""
        ok(self.http.put("/api/reference", json={"kind": "position", "reference": reference}), "reference")
        ok(self.http.put("/api/mode", json={"mode": "position"}), "position mode")
        wait_until(lambda: self.http.get("/api/status").json()["approach"]["phase"] == "run", timeout_s=30.0,
                   what="the approach to the reference's start to end",
                   describe=lambda: self.http.get("/api/status").json()["approach"])


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Iterator[Rig]:
    tmp = tmp_path_factory.mktemp("viser")
    log_path = tmp / "control.log"
    shm = test_segment_name("viser")
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "server.cli", "control", "--shm", shm, "--backend", "sim"],
                                cwd=REPO, stdout=logf, stderr=subprocess.STDOUT)
    hub = view = server = thread = r = None
    try:
        try:
            hub = Hub(shm, attach_timeout_s=30.0)
        except Exception as exc:  # noqa: BLE001 - whatever it is, the control process's output says why
            raise RuntimeError(f"the control process did not start ({exc!r}):\n{log_path.read_text()}") from None
        view = ViserView.for_hub(hub, port=_free_port())  # what `sealab serve` runs
        view.start()
        app = create_app(hub, viser_port=view.port, recordings_dir=tmp / "recordings")
        port = _free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        wait_until(lambda: server.started, timeout_s=20.0, what="uvicorn started")
        r = Rig(proc, log_path, hub, view, f"http://127.0.0.1:{port}")
        warm_up(r.http)
        yield r
    finally:
        if r is not None:
            r.watcher.close()
            r.http.close()
        if server is not None:
            server.should_exit = True
            thread.join(timeout=10)
        if view is not None:
            view.stop()
        if hub is not None:
            hub.close()
        _stop(proc)


def _view_idle(view: ViserView) -> bool:
    """No drag, no hold, no edit waiting for or being sent."""
    with view._lock:
        return (view._drag_client is None and view._hold_rad is None and not view._pending
                and not view._in_flight and view._pending_hold is _UNSET)


def _widgets_show(view: ViserView, config: dict) -> list[str]:
    """The names whose widgets differ from ``config`` (empty: every widget shows the loop)."""
    wrong = []
    for name, binds in view.bindings.items():
        want = config[name]
        if any(b.handle.value != (str(want) if b.kind == "dropdown" else float(want)) for b in binds):
            wrong.append(f"{name}: {[b.handle.value for b in binds]} != {want!r}")
    return wrong


def _settle_view(view: ViserView, timeout_s: float = 10.0) -> None:
    """Wait until the view has done what it would do about the present: the edit hold has
    expired, a widget sync scheduled after that ran on viser's event loop (with the callbacks
    its assignments fire), and the command thread has nothing waiting or in flight.  After it,
    a command the view never sent will not be sent."""
    now = time.monotonic()
    with view._lock:
        last_edit = max(view._edited_at.values(), default=0.0)
    wait_until(lambda: time.monotonic() > max(now, last_edit + EDIT_HOLD_S), timeout_s=timeout_s,
               what="the edit hold to expire")
    f0 = view.stats.frames
    wait_until(lambda: view.stats.frames >= f0 + 2, timeout_s=timeout_s, what="two refresh frames",
               describe=lambda: view.stats)
    loop = view.server.get_event_loop()
    for _ in range(3):  # the sync, then the callbacks it scheduled, then theirs
        done = threading.Event()
        loop.call_soon_threadsafe(done.set)
        assert done.wait(timeout_s), "viser's event loop did not run a callback"
    wait_until(lambda: _view_idle(view), timeout_s=timeout_s, what="the view's command thread idle",
               describe=lambda: (view._pending, view._in_flight, view._pending_hold))


@pytest.fixture
def clean(rig: Rig) -> dict:
    """The known state every test starts from (asserted); returns the clean status."""
    try:
        st = clean_status(rig.http, q0_rad=HANG_RAD, params=rig.initial_params,
                          references=rig.initial_references)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{rig.log()}") from None

    def at_rest() -> Any:
        rec = rig.client.latest()
        return (rec is not None and int(rec["fault"]) == 0 and int(rec["mode"]) == 0
                and abs(float(rec["q_true_rad"]) - HANG_RAD) < 1e-6 and abs(float(rec["q_dot_rad_s"])) < 1e-3
                and float(rec["tau_m_applied_Nm"]) == 0.0 and rec)

    wait_until(at_rest, timeout_s=10.0, what="the link at rest, hanging",
               describe=lambda: (rig.client.latest(), rig.log()))
    wait_until(lambda: _view_idle(rig.view) and not _widgets_show(rig.view, rig.config()), timeout_s=10.0,
               what="the view idle, its widgets showing the loop's configuration",
               describe=lambda: (_widgets_show(rig.view, rig.config()), rig.view._hold_rad, rig.view._pending))
    rig.watcher.connect()  # a client watches: the view draws (a test may have let it go)
    wait_until(lambda: rig.view.server.get_clients() and rig.view.last_drawn is not None, timeout_s=10.0,
               what="a viser client watching and a frame drawn", describe=lambda: rig.view.stats)
    assert rig.view.stats.errors == 0, (rig.view.last_error, rig.view.stats)
    rig.commands.clear()
    return st


def test_proxy_serves_the_viser_client_html(rig, clean):
    """test that GET /viser/ through the proxy returns viser's client page, gzip passed through."""
    r = httpx.get(rig.base + "/viser/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert "<title>Viser</title>" in r.text and '<div id="root">' in r.text
    with httpx.stream("GET", rig.base + "/viser/", headers={"Accept-Encoding": "gzip"}) as raw:
        assert raw.headers.get("content-encoding") == "gzip"
    assert httpx.get(rig.base + "/viser/no-such-file").status_code == 404


def test_proxy_redirects_the_bare_prefix(rig, clean):
    """test that /viser (no slash) redirects to /viser/ so the page's relative URLs resolve."""
    r = httpx.get(rig.base + "/viser?darkMode", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/viser/?darkMode"


@pytest.mark.slow
def test_proxy_websocket_relays_live_link_angles(rig, clean):
    """test that a WebSocket at /viser (where the page connects) gets viser's scene and GUI, then
    link orientation updates that are the loop's q from shared memory, following a sine."""
    rig.track(SINE)

    async def check(b: FakeBrowser) -> None:
        assert b.ws.subprotocol == SUBPROTOCOL
        await b.wait_for(lambda m: m["type"] == "FrameMessage" and m.get("name") == "/sea/link", what="link node")
        await b.wait_for(lambda m: m["type"] == "GuiSliderMessage" and m["props"]["hint"] == "position.rho_Nm",
                         what="rho slider")
        # a full period (2 s) of the sine, in loop time, seen through the proxy
        await b.until(lambda: len(b.link_updates) >= 20
                      and b.link_updates[-1][1] - b.link_updates[0][1] >= 2 * rig.client.seg.tick_rate_hz,
                      timeout_s=30.0, what="2 s of link updates")
        return list(b.link_updates)

    b_updates = rig.browse(check, ring=True)
    win = rig.client.window(min(rig.client.seg.capacity - 1, 40_000))
    seqs, qs = win["seq"].astype(np.int64), win["q_true_rad"].astype(np.float64)
    assert seqs[0] <= max(0, b_updates[0][1] - 2000), "the ring no longer holds the updates' records"
    for angle, newest in b_updates[1:]:  # the first may be the scene's state when the page connected
        # the angle is the q of a record the loop had written when the update arrived
        earlier = seqs <= newest
        best = np.min(np.abs(qs[earlier] - angle))
        assert best < 1e-9, f"link angle {angle!r} rad is no q in the ring up to seq {newest} (nearest {best:.3g})"
    angles = np.array([a for a, _ in b_updates])
    assert np.ptp(angles) > 0.4, f"the link did not follow the sine: angles span {np.ptp(angles):.3f} rad"
    assert np.all(np.diff(angles[1:]) != 0.0), "an unchanged orientation was sent again"


def test_the_scene_is_drawn_only_while_a_client_watches(rig, clean):
    """test that with no viser client the refresh thread keeps its rate (status, widgets) but
    draws nothing while the link moves, and that a client connecting then gets the link's
    orientation updates from records written after it connected"""
    view, s = rig.view, rig.view.stats
    rig.watcher.close()
    try:
        wait_until(lambda: not view.server.get_clients(), timeout_s=10.0, what="no viser client",
                   describe=lambda: view.server.get_clients())
        f0 = s.frames
        wait_until(lambda: s.frames >= f0 + 2, timeout_s=10.0, what="two refresh frames")  # one drawing ended
        f1, d1, drawn1 = s.frames, s.drawn, view.last_drawn
        ok(rig.http.post("/api/sim/reset", json={"q0_rad": -1.0}), "sim reset: the link falls and swings")
        wait_until(lambda: s.frames >= f1 + 15, timeout_s=10.0, what="15 refresh frames", describe=lambda: s)
        assert (s.drawn, view.last_drawn) == (d1, drawn1), (s, view.last_drawn, drawn1)
        seq0 = int(rig.client.latest()["seq"])

        async def check(b: FakeBrowser) -> list:
            await b.until(lambda: len(b.link_updates) >= 5, timeout_s=10.0, what="5 link updates")
            return list(b.link_updates)

        updates = rig.browse(check, ring=True)
        assert s.drawn > d1, s
        win = rig.client.window(20_000)
        for angle, newest in updates[1:]:  # the first: the scene as last drawn, sent on connecting
            assert newest > seq0, (newest, seq0)
            later = (win["seq"] > seq0) & (win["seq"] <= newest)
            assert np.min(np.abs(win["q_true_rad"][later] - angle)) < 1e-9, (angle, newest)
    finally:
        rig.watcher.connect()


def test_proxy_relays_viser_version_refusal(rig, clean):
    """test that viser's close code 1002 for a client of another version reaches the client."""

    async def run() -> websockets.ConnectionClosed:
        async with websockets.connect(rig.ws_url, subprotocols=["viser-v0.0.0"]) as ws:
            with pytest.raises(websockets.ConnectionClosed) as info:
                await asyncio.wait_for(ws.recv(), 10)
            return info.value

    closed = asyncio.run(run())
    assert closed.rcvd is not None and closed.rcvd.code == 1002 and "mismatch" in closed.rcvd.reason


def test_proxy_drops_share_url_requests():
    """test that a browser's request for a public share tunnel is not relayed to viser."""
    from server.api.viser_proxy import _is_share_request

    assert _is_share_request(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
    assert not _is_share_request(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": "x",
                                                         "updates": {"value": "ShareUrl"}}))


def test_scene_has_the_actuator_nodes(rig, clean):
    """test that motor, mark, spring, link, weight, wall and handle nodes are in viser's scene."""
    names = set(rig.view.server.scene._handle_from_node_name)
    for name in ("/sea/motor/body", "/sea/motor/theta/mark", "/sea/spring", "/sea/link", "/sea/link/bar",
                 "/sea/link/weight", "/sea/wall/plate", "/sea/human_handle"):
        assert name in names, name


def _drawn_pair(view: ViserView, after_seq: int, with_wxyz: bool = False) -> tuple | None:
    """(record seq, link node angle[, its wxyz]) of a frame drawn from a record newer than
    ``after_seq``, read consistently (the pose and the record it was drawn from); None if not yet."""
    before = view.last_drawn
    wxyz = np.array(view.nodes["link"].wxyz, dtype=float)
    if before is None or view.last_drawn is not before or before[0] <= after_seq:
        return None
    return (before[0], _angle_about_joint(wxyz), wxyz) if with_wxyz else (before[0], _angle_about_joint(wxyz))


def _record(rig: Rig, seq: int) -> np.void:
    win = rig.client.window(20_000)
    rec = win[win["seq"] == seq]
    assert rec.size == 1, f"record {seq} not in the ring (newest {int(win['seq'][-1])})"
    return rec[0]


@pytest.mark.slow
def test_link_orientation_follows_q(rig, clean):
    """test that the link node's orientation is the loop's q (holding, then tracking a sine)."""
    c = rig.client
    # at rest, hanging (the clean state): the node shows it
    seq0 = int(c.latest()["seq"])
    seq, angle = wait_until(lambda: _drawn_pair(rig.view, seq0), timeout_s=5.0, what="a frame drawn")
    assert angle == pytest.approx(HANG_RAD, abs=1e-6)

    rig.track({"type": "constant", "value": HOLD_RAD})

    def settled() -> Any:
        rec = c.latest()
        return abs(float(rec["q_true_rad"]) - HOLD_RAD) < 0.01 and abs(float(rec["q_dot_rad_s"])) < 0.05 and rec

    rec = wait_until(settled, timeout_s=20.0, what=f"the link to settle at {HOLD_RAD} rad",
                     describe=lambda: (c.latest(), rig.log()))
    seq, angle, wxyz = wait_until(lambda: _drawn_pair(rig.view, int(rec["seq"]), with_wxyz=True), timeout_s=5.0,
                                  what="a frame drawn")
    q = float(_record(rig, seq)["q_true_rad"])
    assert q == pytest.approx(HOLD_RAD, abs=0.01)
    assert angle == pytest.approx(q, abs=1e-4)
    # wxyz is a rotation about the joint axis (world −Y) by q
    np.testing.assert_allclose(wxyz, _quat_about_joint(q), atol=1e-4)

    rig.track(SINE)
    rate = c.seg.tick_rate_hz
    drawn, lag = [], []
    first = last = int(c.latest()["seq"])
    deadline = time.monotonic() + 60.0
    while last - first < 2 * rate or len(drawn) < 20:  # a full period of the sine, in loop time
        assert time.monotonic() < deadline, f"only {len(drawn)} frames drawn over {(last - first) / rate:.2f} s"
        last, angle = wait_until(lambda after=last: _drawn_pair(rig.view, after), timeout_s=5.0,
                                 what="a new frame drawn")
        newest = int(c.latest()["seq"])
        assert angle == pytest.approx(float(_record(rig, last)["q_true_rad"]), abs=1e-4)
        drawn.append(angle)
        lag.append((newest - last) / rate)
    assert np.ptp(drawn) > 0.4, f"the drawn link did not follow the sine: {np.ptp(drawn):.3f} rad"
    # the drawn record is normally at most a refresh period old (a loaded machine may stall it)
    assert np.median(lag) < 0.15, f"median age of the drawn record {np.median(lag):.3f} s"


def test_gui_slider_edit_reaches_the_loop_once(rig, clean):
    """test that a browser's slider edit is sent once as the hub's params command, the loop
    applies it (read back through the API), both widgets of the name show it, and nothing is echoed."""
    name, value = "position.rho_Nm", 0.05
    assert rig.config()[name] != value

    async def edit(b: FakeBrowser) -> None:
        slider = await b.wait_for(lambda m: m["type"] == "GuiSliderMessage" and m["props"]["hint"] == name,
                                  what="rho slider")
        await b.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": value}})
        # the loop publishes its config a moment before the hub has logged the command
        await b.until(lambda: rig.config()[name] == value and rig.commands, 10.0, "the loop's config")

    rig.browse(edit)
    assert rig.commands == [{"op": "params", "set": {name: value}}]
    assert ok(rig.http.get("/api/params"))["values"][name] == value
    # both widgets of the name show it (slider + exact number box)
    assert [b.handle.value for b in rig.view.bindings[name]] == [value, value]
    _settle_view(rig.view)
    assert rig.commands == [{"op": "params", "set": {name: value}}], "the view echoed the loop's change"


def test_dropdown_edit_sets_the_switching_law(rig, clean):
    """test that choosing a switching law in the dropdown sends it through the hub and the loop applies it."""
    name = "force.switching"
    assert rig.config()[name] != "quasi"

    async def edit(b: FakeBrowser) -> None:
        dd = await b.wait_for(lambda m: m["type"] == "GuiDropdownMessage" and m["props"]["hint"] == name,
                              what="switching dropdown")
        await b.send({"type": "GuiUpdateMessage", "uuid": dd["uuid"], "updates": {"value": "quasi"}})
        await b.until(lambda: rig.config()[name] == "quasi" and rig.commands, 10.0, "the loop's config")

    rig.browse(edit)
    assert rig.commands == [{"op": "params", "set": {name: "quasi"}}]
    assert ok(rig.http.get("/api/params"))["values"][name] == "quasi"


def test_loop_config_change_updates_the_slider_without_echo(rig, clean):
    """test that a change made elsewhere (PATCH /api/params) moves the sliders and is not sent back."""
    change = {"position.g_smc_rad_s": 310.0, "observer.g_dob_rad_s": 640.0}
    assert all(rig.config()[k] != v for k, v in change.items())
    ok(rig.http.patch("/api/params", json={"set": change}), "PATCH /api/params")
    binds = rig.view.bindings
    for k, v in change.items():
        wait_until(lambda k=k, v=v: [b.handle.value for b in binds[k]] == [v] * len(binds[k]), timeout_s=5.0,
                   what=f"{k} widgets at {v}", describe=lambda k=k: [b.handle.value for b in binds[k]])
    _settle_view(rig.view)
    assert rig.commands == [{"op": "params", "set": change}], "the view sent the loop's change back"


def test_refused_edit_snaps_back_and_is_reported(rig, clean):
    """test that a browser edit the loop refuses changes nothing, is shown in the GUI with the
    loop's reason, and the widget returns to the loop's value."""
    name = "force.c0_rad_s"
    before = rig.config()[name]
    binding = rig.view.bindings[name][0]

    async def edit(b: FakeBrowser) -> None:
        slider = await b.wait_for(lambda m: m["type"] == "GuiSliderMessage" and m["props"]["hint"] == name,
                                  what="c0 slider")
        # beyond PARAM_LIMITS (≤ 1000 rad/s): a browser does not clamp what it sends
        await b.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": 5000.0}})
        await b.until(lambda: name in rig.view.last_error, 10.0, "the error")

    rig.browse(edit)
    assert "1000" in rig.view.last_error, rig.view.last_error  # the loop's reason, with the limit
    wait_until(lambda: binding.handle.value == before, timeout_s=5.0, what="snap back",
               describe=lambda: binding.handle.value)
    wait_until(lambda: "last change refused" in rig.view.status_text.content, timeout_s=5.0,
               what="the refusal in the status text", describe=lambda: rig.view.status_text.content)
    assert rig.config()[name] == before
    assert ok(rig.http.get("/api/params"))["values"][name] == before
    assert rig.commands == []  # nothing applied


def _holds(commands: list[dict]) -> list[float | None]:
    assert all(c["op"] == "sim" and c["action"] == "human_hold" for c in commands), commands
    return [c["q_rad"] for c in commands]


def test_dragging_the_handle_holds_and_releases_the_human(rig, clean):
    """test that dragging the ring holds the simulator's human at the dragged angle (the link
    follows it) and releasing the ring releases it (free motion again)."""
    angle = 0.7
    name = "/sea/human_handle"

    async def drag(b: FakeBrowser) -> None:
        await b.wait_for(lambda m: m["type"] == "TransformControlsMessage" and m["name"] == name, what="handle")
        await b.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": ""})
        await b.send({"type": "TransformControlsUpdateMessage", "name": name, "owner": "",
                      "wxyz": _quat_about_joint(angle), "position": (0.0, 0.03, 0.0)})
        await b.until(lambda: rig.commands and rig.commands[-1].get("q_rad") == pytest.approx(angle, abs=1e-6),
                      10.0, "the hold command")
        await b.until(lambda: rig.sim()["environment"]["type"] == "human", 10.0, "the loop to hold the human")
        await b.until(lambda: rig.view.nodes["human_target"].visible, 5.0, "the ghost hand")
        # the held hand pulls the (idle) link up from hanging towards the dragged angle
        await b.until(lambda: float(rig.client.latest()["q_true_rad"]) > 0.0, 20.0, "the link pulled up")
        await b.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": ""})
        await b.until(lambda: rig.commands[-1:] and rig.commands[-1]["q_rad"] is None, 10.0, "the release")

    rig.browse(drag)
    # the grab (phase "start") may hold the link where it was; then the dragged angle, then release
    holds = _holds(rig.commands)
    assert holds[-2:] == [pytest.approx(angle, abs=1e-6), None], holds
    assert rig.sim()["environment"] == {"type": "free"}
    assert rig.view._hold_rad is None
    wait_until(lambda: not rig.view.nodes["human_target"].visible, timeout_s=5.0, what="the ghost hand hidden")


def test_browser_leaving_mid_drag_releases_the_human(rig, clean):
    """test that closing the tab while dragging releases the hold in the loop."""
    name = "/sea/human_handle"

    async def drag(b: FakeBrowser) -> None:
        await b.wait_for(lambda m: m["type"] == "TransformControlsMessage" and m["name"] == name, what="handle")
        await b.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": ""})
        await b.send({"type": "TransformControlsUpdateMessage", "name": name, "owner": "",
                      "wxyz": _quat_about_joint(-0.5), "position": (0.0, 0.03, 0.0)})
        await b.until(lambda: rig.commands and rig.commands[-1].get("q_rad") == pytest.approx(-0.5, abs=1e-6),
                      10.0, "the hold command")
        await b.until(lambda: rig.sim()["environment"]["type"] == "human", 10.0, "the loop to hold the human")

    rig.browse(drag)  # leaves without a drag end
    wait_until(lambda: rig.commands[-1]["q_rad"] is None, timeout_s=10.0, what="the release on disconnect",
               describe=lambda: rig.commands)
    assert rig.sim()["environment"] == {"type": "free"}
    assert _view_idle(rig.view)


def test_angle_helpers_round_trip():
    """test that the joint-axis quaternion and its inverse agree over (−π, π]."""
    for a in np.linspace(-3.1, 3.1, 13):
        assert _angle_about_joint(_quat_about_joint(a)) == pytest.approx(a, abs=1e-12)


@pytest.mark.slow
def test_view_thread_is_cheap(rig, clean):
    """test that the refresh thread runs at 30 Hz using well under a core (its CPU time is printed)."""
    s = rig.view.stats
    f0, c0, w0 = s.frames, s.cpu_s, s.wall_s
    wait_until(lambda: s.frames >= f0 + 60, timeout_s=20.0, what="60 frames", describe=lambda: s)
    frames, cpu, wall = s.frames - f0, s.cpu_s - c0, s.wall_s - w0
    print(f"viser view: {frames} frames in {wall:.2f} s, refresh-thread CPU {100 * cpu / wall:.1f} %")
    assert frames / wall == pytest.approx(30.0, rel=0.25)
    assert cpu / wall < 0.25
    assert s.errors == 0, rig.view.last_error


@pytest.mark.slow
def test_sealab_serve_checks_3d_view_edits_like_the_api(tmp_path):
    """test that in a real ``sealab serve`` an edit in the 3D view beyond PARAM_LIMITS is
    refused and shown (the loop keeps its value, read back through the REST API) and a valid
    one is applied: the server wires its view as ViserView.for_hub does."""
    name, refused, good = "force.c0_rad_s", 5000.0, ("position.rho_Nm", 0.05)
    with sealab_server(log_dir=tmp_path) as srv:
        before = srv.get("/api/params")["values"]
        assert before[good[0]] != good[1]

        async def edit(b: FakeBrowser) -> None:
            sliders = {n: await b.wait_for(lambda m, n=n: m["type"] == "GuiSliderMessage" and m["props"]["hint"] == n,
                                           what=f"{n} slider") for n in (name, good[0])}
            await b.send({"type": "GuiUpdateMessage", "uuid": sliders[name]["uuid"], "updates": {"value": refused}})
            shown = await b.until(lambda: next((m for m in b.messages if "last change refused" in str(m)), None),
                                  30.0, "the refusal shown in the view")
            assert name in str(shown) and "1000" in str(shown), shown
            await b.send({"type": "GuiUpdateMessage", "uuid": sliders[good[0]]["uuid"], "updates": {"value": good[1]}})
            await b.until(lambda: srv.get("/api/params")["values"][good[0]] == good[1], 30.0, "the valid edit applied")

        async def run() -> None:
            async with FakeBrowser(srv.url.replace("http://", "ws://") + "viser") as b:
                await edit(b)

        try:
            asyncio.run(run())
        except AssertionError as exc:
            raise AssertionError(f"{exc}; params now {srv.get('/api/params')['values']}\n{srv.log()}") from None
        assert srv.get("/api/params")["values"][name] == before[name]
