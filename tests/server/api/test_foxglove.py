"""The live Foxglove WebSocket connection, checked with a client from the ecosystem
(``@foxglove/ws-protocol``'s FoxgloveClient in node, decoding with protobufjs from the
schema the server advertises): every record at full rate, 100 Hz, transforms, events,
parameters through the REST rules and the lease, the token and origin rules, and the
``sealab serve`` flags.

The full-rate stream is checked over the issue's 30 s (60 000 records, each compared with
the ring) in the session's live run (``tests/live_run.py``: made while other tests run);
``sealab bench foxglove`` runs the 60 s figure (0 lost, server CPU, loop).
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.api.foxglove_live import FoxgloveLive
from server.api.foxglove_live.bridge import DECIMATED_RATES_HZ, RECORD_TOPIC
from server.api.hub import Hub
from server.protocol.layout import RECORD_FIELDS
from server.testing.waiting import wait_until
from tests.foxglove_helpers import FoxgloveNode
from tests.live_run import STREAM_S, live_result
from tests.loop_helpers import control_process, output_tail, test_segment_name
from tests.serve_helpers import serve, start_serve, stop, wait_ready
from tests.state_helpers import clean_status, ok, ring_records

TOKEN = "fox-s3cret"
TUNED = {"position.g_smc_rad_s": 200.0, "position.rho_Nm": 0.02}  # the defaults the tests move away from


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A control process, the REST app on its hub (TestClient) and a Foxglove server on it."""
    with control_process() as (_proc, client):
        hub = Hub(client.seg.name)
        app = create_app(hub, recordings_dir=tmp_path_factory.mktemp("fox-rec"))
        fox = FoxgloveLive(port=0)
        try:
            with TestClient(app) as api:
                fox.start(hub, app.state.lease)
                yield {"hub": hub, "api": api, "fox": fox, "seg": client.seg, "app": app}
        finally:
            fox.stop()
            hub.close()


@pytest.fixture
def fx(live):
    """A node Foxglove client connected to the live server (state clean, gains at defaults)."""
    clean_status(live["api"], params=TUNED)
    with FoxgloveNode(live["fox"].url) as c:
        assert c.first["event"] == "ready", c.first
        yield c
    live["app"].state.lease.release("panel-a")  # if a test failed holding it
    clean_status(live["api"], params=TUNED)


def _ring_by_seq(seg, seqs: np.ndarray) -> np.ndarray:
    # from the oldest seq asked to the newest only (a window of the whole ring is lapped by the
    # loop whenever it commits a record during the 15 MB copy)
    lo, hi = int(np.min(seqs)), int(np.max(seqs))
    return ring_records(seg, lo, hi - lo + 1)[seqs.astype(np.int64) - lo]


def _value(v):
    return float(v) if v in ("NaN", "Infinity", "-Infinity") else v


def _assert_equal_to_ring(ring_of, decoded: list[dict], offset_ns: int) -> None:
    """Every field of every decoded message equals the ring's record of the same seq
    (``ring_of(seqs)``), and its log time is the sample's time on the wall clock."""
    seqs = np.array([int(m["seq"]) for m in decoded], dtype=np.uint64)
    ring = ring_of(seqs)
    for f in RECORD_FIELDS:
        got = [_value(m[f.name]) for m in decoded]
        if np.dtype(f.dtype).kind in "iu":
            np.testing.assert_array_equal(np.array([int(v) for v in got], dtype=object),
                                          ring[f.name].astype(object), err_msg=f.name)
        else:
            np.testing.assert_array_equal(np.array(got, dtype=np.float64), ring[f.name].astype(np.float64),
                                          err_msg=f.name)
    log_times = np.array([int(m["_log_time"]) for m in decoded], dtype=np.int64)
    np.testing.assert_array_equal(log_times, ring["t_ns"].astype(np.int64) + offset_ns)


@pytest.mark.slow
@pytest.mark.live_run
def test_every_record_at_full_rate_and_at_100_hz_equals_the_ring():
    """test that a Foxglove client gets every 2 kHz record of 30 s with no seq gap (and every
    20th on the 100 Hz channel), each decoding with protobufjs to exactly the shared-memory
    record (every record collected as the loop commits it: 30 s is most of the ring).  The
    stream is the session's live run (tests/live_run.py): fig4b, recorded meanwhile."""
    run = live_result()
    fox = run.fox
    if fox["skipped"]:
        pytest.skip(fox["skipped"])
    window = fox["window"]
    assert window == int(STREAM_S * fox["tick_rate_hz"]) and run.lost == 0
    full = fox["full"]
    assert full["count"] >= 0.9 * window and full["irregular_steps"] == 0 and list(full["steps"]) == ["1"], full
    decoded = [json.loads(line) for line in (run.folder / "full.jsonl").read_text().splitlines()]
    assert len(decoded) == full["count"]
    _assert_equal_to_ring(run.by_seq, decoded, fox["clock_offset_ns"])
    assert fox["lost"] == 0
    assert sorted(fox["decimated"]) == sorted(str(r) for r in DECIMATED_RATES_HZ)
    for rate, dec in fox["decimated"].items():
        every = round(fox["tick_rate_hz"] / float(rate))
        assert list(dec["steps"]) == [str(every)] and dec["count"] >= 0.9 * window / every, dec
        msgs = [json.loads(line) for line in (run.folder / f"dec{rate}.jsonl").read_text().splitlines()]
        assert all(int(m["seq"]) % every == 0 for m in msgs)
        _assert_equal_to_ring(run.by_seq, msgs, fox["clock_offset_ns"])


def test_transforms_mode_fault_and_command_events(live, fx):
    """test that /tf/link and /tf/motor turn by the ring's angles at 50 Hz, and that a preset and
    an e-stop arrive as mode, fault and command events at the records where they happened."""
    seg, api, fox = live["seg"], live["api"], live["fox"]
    for t in ("/tf/link", "/tf/motor", "/sealab/mode", "/sealab/fault", "/sealab/command"):
        fx.cmd("subscribe", topic=t)
    first = wait_until(lambda: fx.cmd("peek", topic="/sealab/mode")["messages"], timeout_s=10, what="first mode")
    assert first[0]["mode_name"] == "idle" and first[0]["previous"] == -1, first
    ok(api.post("/api/presets/fig4b"), "preset")
    ok(api.post("/api/estop"), "estop")

    def arrived():
        modes = fx.cmd("peek", topic="/sealab/mode")["messages"]
        faults = fx.cmd("peek", topic="/sealab/fault")["messages"]
        return (any(m["mode"] == 1 for m in modes) and any("ESTOP" in f["names"] for f in faults)) and (modes, faults)

    modes, faults = wait_until(arrived, timeout_s=10, what="mode and fault changes",
                               describe=lambda: (fx.cmd("peek", topic="/sealab/mode"),
                                                 fx.cmd("peek", topic="/sealab/fault")))
    for change, key in ((next(m for m in modes if m["mode"] == 1), "mode"),
                        (next(f for f in faults if "ESTOP" in f["names"]), "fault")):
        seq = int(change["seq"])
        before, at = _ring_by_seq(seg, np.array([seq - 1, seq], dtype=np.uint64))
        assert before[key] != at[key] and int(at[key]) == int(change[key])
        assert int(before[key]) == int(change["previous"])
        assert int(change["t_ns"]) == int(at["t_ns"])
    commands = fx.cmd("unsubscribe", topic="/sealab/command")["messages"]
    ops = [c["op"] for c in commands]
    assert "preset" in ops and "estop" in ops, commands
    assert all(int(c["version"]) > 0 and json.loads(c["json"])["op"] == c["op"] for c in commands)
    for topic, truth, z in (("/tf/link", "q_true_rad", 0.0), ("/tf/motor", "theta_true_rad", -0.1)):
        wait_until(lambda t=topic: fx.cmd("peek", topic=t)["count"] >= 10, timeout_s=10, what=f"10 messages on {topic}")
        tf = fx.cmd("unsubscribe", topic=topic)["messages"]
        t_ns = np.array([int(m["timestamp"]["seconds"]) * 10**9 + int(m["timestamp"]["nanos"]) for m in tf],
                        dtype=np.int64) - fox.clock_offset_ns
        win = seg.window(int(20 * seg.tick_rate_hz))  # (the test's last 20 s: not the whole ring, see _ring_by_seq)
        idx = np.searchsorted(win["t_ns"], t_ns)
        assert np.array_equal(win["t_ns"][idx], t_ns), topic
        rec = win[idx]
        assert np.all(rec["seq"] % round(seg.tick_rate_hz / 50) == 0)
        np.testing.assert_allclose([m["rotation"]["z"] for m in tf], np.sin(rec[truth] / 2), rtol=0, atol=1e-12)
        np.testing.assert_allclose([m["rotation"]["w"] for m in tf], np.cos(rec[truth] / 2), rtol=0, atol=1e-12)
        assert all(m["parent_frame_id"] == "base" and m["translation"]["z"] == z for m in tf)


def _values(reply: dict) -> dict:
    return {p["name"]: p.get("value") for p in reply["parameters"]}


def test_parameters_read_and_set_through_the_rest_rules(live, fx):
    """test that the gains read as Foxglove parameters, a set is applied by the loop (the REST API
    shows it, a parameter event and an update to watchers follow), and that out-of-limits,
    unknown, read-only and half-bad sets are refused with a status and nothing applied."""
    api = live["api"]
    rest = api.get("/api/params").json()
    got = fx.cmd("get", names=[])
    values = _values(got)
    assert {k: values[k] for k in rest["values"]} == rest["values"]
    assert values["sealab/limits"]["position.rho_Nm"]["max"] == rest["limits"]["position.rho_Nm"]["max"]
    assert next(p for p in got["parameters"] if p["name"] == "position.g_smc_rad_s")["type"] == "float64"
    fx.cmd("subscribe", topic="/sealab/param")
    fx.cmd("watch_params", names=["position.rho_Nm"])

    done = fx.cmd("set", parameters=[{"name": "position.g_smc_rad_s", "value": 260, "type": "float64"}])
    assert _values(done["reply"]) == {"position.g_smc_rad_s": 260} and not done["status"], done
    assert api.get("/api/params").json()["values"]["position.g_smc_rad_s"] == 260.0
    events = wait_until(lambda: fx.cmd("peek", topic="/sealab/param")["messages"], timeout_s=5, what="param event")
    assert json.loads(events[-1]["json"]) == {"position.g_smc_rad_s": 260.0}

    ok(api.patch("/api/params", json={"set": {"position.rho_Nm": 0.03}}), "a change from REST")
    pushed = wait_until(lambda: fx.cmd("peek_params")["updates"], timeout_s=5, what="parameter update pushed")
    assert {"name": "position.rho_Nm", "type": "float64", "value": 0.03} in pushed[-1]["parameters"], pushed

    for bad, why in (([{"name": "position.rho_Nm", "value": 5}], "less than or equal to 2"),
                     ([{"name": "position.rho_Nm", "value": 0.01}, {"name": "position.g_smc_rad_s", "value": 5000}],
                      "position.g_smc_rad_s"),
                     ([{"name": "position.bogus", "value": 1}], "position.bogus"),
                     ([{"name": "position.switching", "value": "tanh"}], "position.switching"),
                     ([{"name": "sealab/limits", "value": {}}], "read-only")):
        before = api.get("/api/params").json()["values"]
        answer = fx.cmd("set", parameters=bad)
        assert answer["status"] and answer["status"][0]["level"] == 2 and why in answer["status"][0]["message"], answer
        assert api.get("/api/params").json()["values"] == before, bad  # nothing applied
        for p in answer["reply"]["parameters"]:
            assert p.get("value") == before.get(p["name"], p.get("value")), answer  # the values unchanged


def test_a_set_is_refused_while_a_panel_holds_control(live, fx):
    """test that while a panel holds the control lease a Foxglove set is refused and nothing is
    applied, and that it goes through once the panel released it."""
    api = live["api"]
    ok(api.post("/api/control/take", headers={"X-SEALab-Client": "panel-a"}), "a panel takes control")
    answer = fx.cmd("set", parameters=[{"name": "position.g_smc_rad_s", "value": 280}])
    assert "panel-a" in answer["status"][0]["message"] and _values(answer["reply"])["position.g_smc_rad_s"] == 200
    assert api.get("/api/params").json()["values"]["position.g_smc_rad_s"] == 200.0
    ok(api.post("/api/control/release", headers={"X-SEALab-Client": "panel-a"}), "release")
    answer = fx.cmd("set", parameters=[{"name": "position.g_smc_rad_s", "value": 280}])
    assert not answer["status"] and api.get("/api/params").json()["values"]["position.g_smc_rad_s"] == 280.0


def _handshake(url: str, headers: dict[str, str] | None = None) -> int | dict:
    """The HTTP status of a refused upgrade, or the server's first message once accepted."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    try:
        with connect(url, subprotocols=["foxglove.sdk.v1"], additional_headers=headers or {}, open_timeout=10) as ws:
            return json.loads(ws.recv(timeout=10))
    except InvalidStatus as exc:
        return exc.response.status_code


def test_token_and_origin_rules(live):
    """test that with a token the connection needs it (?token= or Authorization: Bearer) and
    that a foreign web page is refused while Foxglove's app is let in."""
    guarded = FoxgloveLive(port=0, token=TOKEN)
    guarded.start(live["hub"], live["app"].state.lease)
    try:
        base = guarded.url
        assert _handshake(base) == 401 and _handshake(base + "?token=wrong") == 401
        assert _handshake(base + f"?token={TOKEN}", {"Origin": "https://evil.example"}) == 403
        for url, headers in ((base, {"Authorization": f"Bearer {TOKEN}"}),
                             (base + f"?token={TOKEN}", {"Origin": "https://app.foxglove.dev"})):
            assert _handshake(url, headers)["op"] == "serverInfo", (url, headers)
        with FoxgloveNode(base) as c:
            assert c.first["event"] == "refused" and c.first["status"] == 401 and "token" in c.first["body"]
        with FoxgloveNode(base + f"?token={TOKEN}") as c:
            assert c.first["event"] == "ready", c.first
            assert RECORD_TOPIC in {ch["topic"] for ch in c.first["channels"]}
        assert guarded.gate.refused == {"token": 3, "origin": 1}
    finally:
        guarded.stop()
    assert _handshake(live["fox"].url, {"Origin": "http://localhost:9999"}) == 403  # no token: origins still


# -- `sealab serve` ------------------------------------------------------------------------

def _listening(pid: int) -> set[tuple[str, int]]:
    """(IPv4 address, port) of the TCP sockets process ``pid`` listens on (from /proc: its
    socket inodes in LISTEN state)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    with open("/proc/net/tcp") as f:
        for line in f.readlines()[1:]:
            parts = line.split()
            if parts[3] == "0A" and parts[9] in inodes:  # 0A: LISTEN
                addr, port = parts[1].split(":")
                ports.add((socket.inet_ntoa(bytes.fromhex(addr)[::-1]), int(port, 16)))
    return ports


def _two_free_ports() -> int:
    """A port P such that P and P + 1 are free now."""
    for _ in range(50):
        with socket.socket() as a:
            a.bind(("0.0.0.0", 0))
            p = a.getsockname()[1]
            with socket.socket() as b:
                try:
                    b.bind(("0.0.0.0", p + 1))
                except OSError:
                    continue
                return p
    raise AssertionError("no two free consecutive ports")


@pytest.mark.slow
def test_serve_beyond_loopback_serves_foxglove_on_the_next_port_behind_the_token(tmp_path):
    """test that `sealab serve --host 0.0.0.0` listens for Foxglove on the web port + 1 and
    refuses a client without the generated token, and accepts it with the token."""
    port, shm = _two_free_ports(), test_segment_name("fox")
    proc = start_serve(shm, port, "--host", "0.0.0.0", "--no-viser", recordings=str(tmp_path))
    try:
        text = wait_until(lambda: re.search(r"generated one: (\S+)", Path(proc.log_path).read_text()), timeout_s=20,
                          what="the generated token printed", describe=lambda: output_tail(proc))
        token = text.group(1)
        wait_ready(port, token=token, proc=proc).close()
        wait_until(lambda: "Foxglove live" in Path(proc.log_path).read_text(), timeout_s=10,
                   describe=lambda: output_tail(proc))
        listening = _listening(proc.pid)  # the web server, the gate, and the SDK server behind it on loopback
        assert {p for a, p in listening if a == "0.0.0.0"} == {port, port + 1}, (listening, output_tail(proc))
        assert len(listening) == 3 and all(a == "127.0.0.1" for a, p in listening if p not in (port, port + 1))
        assert f"ws://0.0.0.0:{port + 1}/?token={token}" in Path(proc.log_path).read_text()
        with FoxgloveNode(f"ws://127.0.0.1:{port + 1}/") as c:
            assert c.first["event"] == "refused" and c.first["status"] == 401, c.first
        with FoxgloveNode(f"ws://127.0.0.1:{port + 1}/?token={token}") as c:
            assert c.first["event"] == "ready", c.first
            assert c.cmd("get", names=["position.rho_Nm"])["parameters"][0]["value"] == 0.02
    finally:
        assert stop(proc) == 0, output_tail(proc)


@pytest.mark.slow
def test_no_foxglove_opens_no_port(tmp_path):
    """test that `sealab serve --no-foxglove` listens on the web port only."""
    with serve("--no-foxglove", "--no-viser", recordings=str(tmp_path)) as (proc, _api, _shm, port):
        assert _listening(proc.pid) == {("127.0.0.1", port)}
        assert "Foxglove" not in Path(proc.log_path).read_text()


def test_a_busy_foxglove_port_is_a_clear_error_before_anything_starts(tmp_path):
    """test that a taken --foxglove-port exits 2 naming the flag, before the control process
    starts (no segment)."""
    shm = test_segment_name("fox")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--shm", shm, "--no-viser",
                            "--foxglove-port", str(taken), "--recordings", str(tmp_path)],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r
    assert "--foxglove-port" in r.stderr and f"127.0.0.1:{taken}" in r.stderr and "in use" in r.stderr, r.stderr
    assert not os.path.exists(f"/dev/shm/{shm}") and "sealab control" not in r.stderr
