"""Failure behaviour of the whole system: killed server, killed control process."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from server.ipc.shm import StateSegment, pid_alive, remove_stale_segments
from server.recording.mcap_io import read_recording, recover
from server.testing.browser import announced_port, cmdline
from server.testing.waiting import wait_until
from tests.loop_helpers import output_tail, popen_logged, segment_exists, test_segment_name
from tests.serve_helpers import descendants, serve, start_serve, stop, wait_ready
from tests.state_helpers import live_status


def _control_pid(shm: str) -> int:
    seg = StateSegment.attach(shm)
    try:
        return int(seg.writer_pid)
    finally:
        seg.close()


@pytest.mark.slow
def test_killed_server_leaves_the_loop_running_and_a_restart_reattaches(tmp_path):
    """test that kill -9 of the server keeps the loop running, a new server reattaches and shows its
    state, and the interrupted recording is readable"""
    with serve("--no-viser", recordings=str(tmp_path)) as (proc, api, shm, port):
        assert api.post("/api/presets/fig4b").status_code == 200
        r = api.post("/api/recordings/start", json={"name": "interrupted"})
        assert r.status_code == 200, r.text
        name = r.json()["name"]

        def recorded() -> int:
            rec = {x["name"]: x for x in api.get("/api/recordings").json()["recordings"]}.get(name, {})
            return rec.get("samples") or 0

        wait_until(lambda: recorded() >= 3000, timeout_s=30, what="1.5 s of samples recorded",
                   describe=lambda: api.get("/api/recordings").json())
        loop_pid = _control_pid(shm)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        seg = StateSegment.attach(shm)
        try:
            n0 = seg.write_count
            wait_until(lambda: seg.write_count - n0 > 500, timeout_s=10, what="the loop goes on writing",
                       describe=lambda: {"written since the kill": seg.write_count - n0, "alive": seg.is_alive()})
            wait_until(seg.is_alive, timeout_s=10, what="the loop alive")  # the loop did not notice
        finally:
            seg.close()
        again = start_serve(shm, port, "--no-viser", recordings=str(tmp_path))
        try:
            api2 = wait_ready(port)
            st = live_status(api2)
            assert st["mode"] == "position" and st["preset"]["name"] == "fig4b", st
            r = api2.patch("/api/params", json={"set": {"position.rho_Nm": 0.03}})
            assert r.status_code == 200, r.text
            assert api2.get("/api/params").json()["values"]["position.rho_Nm"] == 0.03
            api2.close()
        finally:
            assert stop(again) == 0, output_tail(again)
        # the reattached server did not start the loop, so it leaves it running; the orphaned
        # loop stops cleanly on SIGTERM and removes its segment
        assert pid_alive(loop_pid) and segment_exists(shm)
        os.kill(loop_pid, signal.SIGTERM)
        wait_until(lambda: not pid_alive(loop_pid) and not segment_exists(shm), timeout_s=15,
                   what="the orphaned loop stopped and its segment removed",
                   describe=lambda: {"loop alive": pid_alive(loop_pid), "segment": segment_exists(shm)})
        path = tmp_path / name
        try:
            records, _, _ = read_recording(path)
        except Exception:  # noqa: BLE001 - not closed cleanly: it must be recoverable
            info = recover(path)
            records, _, _ = read_recording(info["path"])
        assert records.size > 2000


@pytest.mark.slow
def test_killed_control_process_is_shown_and_commands_refused(tmp_path):
    """test that after kill -9 of the control process the stream reports it within 200 ms and commands get 503"""
    from websockets.sync.client import connect

    with serve("--no-viser", recordings=str(tmp_path)) as (proc, api, shm, port):
        pid = _control_pid(shm)
        with connect(f"ws://127.0.0.1:{port}/ws/stream") as ws:
            ws.send(json.dumps({"signals": ["q_rad"], "rate_hz": 30}))
            t_end = time.monotonic() + 5
            while time.monotonic() < t_end:  # wait for a first status: alive
                msg = ws.recv(timeout=2)
                if isinstance(msg, str) and json.loads(msg).get("alive"):
                    break
            os.kill(pid, signal.SIGKILL)
            t_kill = time.monotonic()
            seen = None
            while time.monotonic() - t_kill < 3:
                msg = ws.recv(timeout=2)
                if isinstance(msg, str):
                    st = json.loads(msg)
                    if st.get("type") == "status" and st["alive"] is False:
                        seen = time.monotonic() - t_kill
                        break
            assert seen is not None and seen < 0.2, seen
        assert api.get("/api/status").json()["alive"] is False
        r = api.put("/api/mode", json={"mode": "position"})
        assert r.status_code == 503 and "not running" in r.json()["detail"]
        assert segment_exists(shm)  # the killed writer could not remove it
    # serve() checked that nothing is left; the server removed the dead loop's segment at exit
    log = proc.log_path.read_text()
    assert f"sealab serve: removed stale shared memory {shm!r}" in log and f"writer pid {pid} is dead" in log, log


@pytest.mark.slow
def test_sigterm_of_serve_stops_its_control_process_and_recorder_and_removes_the_segment(tmp_path):
    """test that `sealab serve` stopped by SIGTERM exits 0 after stopping the control process and
    the recorder it started and removing the segment"""
    shm = test_segment_name("sigterm")
    proc = start_serve(shm, 0, "--no-viser", recordings=str(tmp_path))  # a free port, which it says
    try:
        api = wait_ready(announced_port(proc, proc.log_path), proc=proc)
        r = api.post("/api/recordings/start", json={"name": "sigterm"})
        assert r.status_code == 200, r.text
        loop_pid = _control_pid(shm)
        def recorders() -> list[int]:
            return [p for p in _children(proc.pid) if "server.cli _recorder" in cmdline(p)]

        recorder = wait_until(recorders, timeout_s=20, what="the recorder process running",
                              describe=lambda: {p: cmdline(p) for p in _children(proc.pid)})
        children = [loop_pid, *recorder]
        assert loop_pid in _children(proc.pid)
        everything = descendants(proc.pid)  # with their helpers (Python's resource trackers)
        api.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, output_tail(proc)
        # it waited for its children; their own helpers end as soon as they see them go
        left = [p for p in children if pid_alive(p)]
        assert not left, f"still running after sealab serve exited: {left}; {output_tail(proc)}"
        wait_until(lambda: not any(pid_alive(p) for p in everything), timeout_s=10,
                   what="every process sealab serve started ended",
                   describe=lambda: [p for p in everything if pid_alive(p)])
        assert not segment_exists(shm), output_tail(proc)
        log = output_tail(proc)
        assert "sealab serve: stopped recording 'sigterm.mcap'" in log, log
        records, _, _ = read_recording(tmp_path / r.json()["name"])  # complete: no recover needed
        assert records.size > 0
    finally:
        stop(proc)


@pytest.mark.slow  # (four `sealab serve` starts: 5–7 s)
def test_serve_on_a_taken_port_exits_2_naming_it_before_anything_starts(tmp_path):
    """test that `sealab serve` on a web port another process holds exits 2 naming the port, with
    no control process started and no segment made (on hardware that start would enable the
    actuator), and that the tests' serve() (--port 0) reports the port serve bound"""
    import socket

    shm = test_segment_name("taken")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        proc = start_serve(shm, busy, "--no-viser", recordings=str(tmp_path))
        try:
            assert proc.wait(timeout=30) == 2, output_tail(proc)
        finally:
            stop(proc)
        log = output_tail(proc)
        assert f"argument --port: cannot listen on 127.0.0.1:{busy}: Address already in use" in log, log
        assert "sealab control:" not in log and not segment_exists(shm), log
    bad = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--port", "70000", "--shm", shm],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "argument --port: 70000 is not a port" in bad.stderr, bad.stderr
    elsewhere = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--host", "192.0.2.1", "--shm", shm],
                               capture_output=True, text=True, timeout=60)  # TEST-NET-1: no machine's own address
    assert elsewhere.returncode == 2, elsewhere.stderr
    assert "cannot listen on 192.0.2.1:8000: Cannot assign requested address (see --host)" in elsewhere.stderr
    assert not segment_exists(shm)
    with serve("--no-viser", recordings=str(tmp_path)) as (proc, api, shm, port):
        log = output_tail(proc)
        assert f"panel at http://127.0.0.1:{port}/" in log and port != 0, log
        fox = re.search(r"Foxglove live at ws://127\.0\.0\.1:(\d+)/", log)  # --port 0: a free port too, not port 1
        assert fox and int(fox.group(1)) not in (0, 1, port), log
        assert live_status(api)["alive"]


def _ipv6_loopback() -> bool:
    import socket

    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback (::1) on this machine")
def test_serve_on_an_ipv6_host_prints_bracketed_addresses_that_answer(tmp_path):
    """test that `sealab serve --host ::1` prints the panel's and Foxglove's addresses with the
    IPv6 address in brackets (http://[::1]:P/: unbracketed it is no URL), and that the API
    answers at the panel address as printed, with no token (::1 is loopback)"""
    import httpx

    from server.testing.browser import announced_port

    shm = test_segment_name("v6")
    proc = start_serve(shm, 0, "--host", "::1", "--no-viser", recordings=str(tmp_path))
    try:
        port = announced_port(proc, proc.log_path)
        # the Foxglove line follows the panel's once the Foxglove server has started
        log = wait_until(lambda: "Foxglove live at" in (out := output_tail(proc)) and out, timeout_s=30,
                         what="the Foxglove address printed", describe=lambda: output_tail(proc))
        panel = re.search(r"panel at (\S+)", log)
        assert panel and panel.group(1) == f"http://[::1]:{port}/", log
        fox = re.search(r"Foxglove live at ws://\[::1\]:(\d+)/ ", log)
        assert fox and int(fox.group(1)) not in (0, port), log
        with httpx.Client(base_url=panel.group(1), timeout=10.0) as api:
            st = wait_until(lambda: (r := api.get("/api/status")).status_code == 200 and r.json()["alive"] and r.json(),
                            timeout_s=30, what="the API at the printed address", describe=lambda: output_tail(proc))
            assert st["alive"] and api.get("/").status_code == 200
    finally:
        stop(proc)
    assert not segment_exists(shm), output_tail(proc)


def test_killed_control_process_over_can_leaves_the_device_watchdog_to_zero_the_torque():
    """test that with the emulated SEA in a process of its own (loopback CAN), kill -9 of the
    control process makes the device's watchdog zero the torque within its timeout"""
    import subprocess
    import sys

    from server.ipc.client import LoopClient

    shm = test_segment_name("can")
    # port 0: the device binds a free port and says which (one found free here could be taken first)
    dev = subprocess.Popen([sys.executable, "-m", "server.cli", "emulated-device", "--channel", "127.0.0.1:0",
                            "--listen", "--status-interval", "0.002"], stdout=subprocess.PIPE, text=True)
    ctl = None
    client = None
    try:
        first = json.loads(dev.stdout.readline())  # the device is up and listening
        assert first["state"] in ("UNCONFIGURED", "DISABLED") and first["channel"].startswith("127.0.0.1:"), first
        assert int(first["channel"].rsplit(":", 1)[1]) > 0, first
        ctl = popen_logged([sys.executable, "-m", "server.cli", "control", "--shm", shm, "--backend", "can",
                            "--can-interface", "sealab-tcp", "--can-channel", first["channel"],
                            "--can-max-missed", "100"], f"control-{shm}")
        client = wait_until(lambda: LoopClient.attach(shm, timeout_s=0.5), timeout_s=30,
                            what="the CAN control process running", describe=lambda: output_tail(ctl))
        if client.seg.fault:  # a start-up hiccup on a loaded machine is not what this test is about
            client.command({"op": "clear_fault"})
        client.command({"op": "preset", "name": "fig4b"})  # position control: the weight needs torque
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            st = json.loads(dev.stdout.readline())
            if st["state"] == "ENABLED" and abs(st["tau_Nm"]) > 0.01:
                break
        else:
            pytest.fail(f"the device never applied torque: {st}")
        os.kill(ctl.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        while True:
            st = json.loads(dev.stdout.readline())
            if st["tau_Nm"] == 0.0 and st["state"] != "ENABLED":
                break
            assert time.monotonic() - t_kill < 2.0, st
        elapsed = st["t_s"] - t_kill
        # the watchdog is 50 ms; the status line comes every 2 ms on a busy 2-core machine
        assert elapsed < 0.05 + 0.1, elapsed
        assert st["fault"] == "WATCHDOG"
        ctl.wait(timeout=10)
        # the killed writer left its segment; the start-up clean-up of serve/control removes it
        assert segment_exists(shm)
        removed = remove_stale_segments(prefix="", name=shm, stale_after_s=0.0)
        assert [(r.name, r.writer_pid) for r in removed] == [(shm, ctl.pid)], removed
        assert "is dead" in removed[0].reason and not segment_exists(shm)
    finally:
        if client is not None:
            client.close()
        for p in (ctl, dev):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        if dev.stdout is not None:
            dev.stdout.close()


def _children(pid: int) -> list[int]:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


@pytest.mark.slow
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs a CPU besides the loop's")
def test_server_threads_and_recorder_keep_off_the_loop_cpu(tmp_path):
    """test that the control process is alone on its CPU: the server's threads and the recorder
    process it starts run on the other CPUs."""
    with serve(recordings=str(tmp_path)) as (proc, api, shm, port):
        assert api.post("/api/recordings/start", json={"name": "cpu"}).status_code == 200
        loop_cpus = os.sched_getaffinity(_control_pid(shm))
        assert len(loop_cpus) == 1
        server_tasks = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task")]
        assert len(server_tasks) > 1  # uvicorn, viser, stream threads
        for tid in server_tasks:
            assert not os.sched_getaffinity(tid) & loop_cpus, f"server thread {tid} may run on the loop's CPU"
        recorder = [c for c in _children(proc.pid) if c != _control_pid(shm)]
        assert recorder, "the recorder process was not found"
        for pid in recorder:
            for tid in os.listdir(f"/proc/{pid}/task"):
                assert not os.sched_getaffinity(int(tid)) & loop_cpus
        assert api.post("/api/recordings/stop").status_code == 200
