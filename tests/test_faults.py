"""Failure behaviour of the whole system: killed server, killed control process."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from server.mcap_io import read_recording, recover
from server.shm import StateSegment

from .serve_helpers import serve, start_serve, stop, wait_ready


def _control_pid(shm: str) -> int:
    seg = StateSegment.attach(shm)
    try:
        return int(seg.writer_pid)
    finally:
        seg.close()


def test_killed_server_leaves_the_loop_running_and_a_restart_reattaches(tmp_path):
    """test that kill -9 of the server keeps the loop running, a new server reattaches and shows its state, and the interrupted recording is readable"""
    with serve("--no-viser", recordings=str(tmp_path)) as (proc, api, shm, port):
        assert api.post("/api/presets/fig4b").status_code == 200
        name = api.post("/api/recordings/start", json={"name": "interrupted"}).json()["name"]
        time.sleep(1.5)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        seg = StateSegment.attach(shm)
        n0 = seg.write_count
        time.sleep(0.5)
        assert seg.write_count - n0 > 500 and seg.is_alive()  # the loop did not notice
        seg.close()
        again = start_serve(shm, port, "--no-viser", recordings=str(tmp_path))
        try:
            api2 = wait_ready(port)
            st = api2.get("/api/status").json()
            assert st["alive"] and st["mode"] == "position" and st["preset"]["name"] == "fig4b"
            assert api2.patch("/api/params", json={"set": {"position.rho_Nm": 0.03}}).status_code == 200
            api2.close()
        finally:
            stop(again)
        path = tmp_path / name
        try:
            records, _, _ = read_recording(path)
        except Exception:  # noqa: BLE001 - not closed cleanly: it must be recoverable
            info = recover(path)
            records, _, _ = read_recording(info["path"])
        assert records.size > 2000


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


def test_killed_control_process_over_can_leaves_the_device_watchdog_to_zero_the_torque():
    """test that with the emulated SEA in a process of its own (loopback CAN), kill -9 of the control process makes the device's watchdog zero the torque within its timeout"""
    import subprocess
    import sys
    import uuid

    from server.client import LoopClient

    from .serve_helpers import free_port

    port = free_port()
    shm = f"sealab-can-{uuid.uuid4().hex[:8]}"
    dev = subprocess.Popen([sys.executable, "-m", "hardware.emulated_device", "--channel", f"127.0.0.1:{port}",
                            "--listen", "--status-interval", "0.002"], stdout=subprocess.PIPE, text=True)
    ctl = None
    try:
        first = json.loads(dev.stdout.readline())  # the device is up and listening
        assert first["state"] in ("UNCONFIGURED", "DISABLED")
        ctl = subprocess.Popen([sys.executable, "-m", "server.control_process", "--shm", shm, "--backend", "can",
                                "--backend-options", json.dumps({"interface": "sealab-tcp", "max_missed": 100,
                                                                 "channel": f"127.0.0.1:{port}"})])
        client = LoopClient.attach(shm, timeout_s=20)
        time.sleep(0.2)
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
        client.close()
    finally:
        for p in (ctl, dev):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        from .serve_helpers import kill_control_processes

        kill_control_processes(shm)


def _children(pid: int) -> list[int]:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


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
