"""``sealab bench load``: the whole system under streaming clients, REST load and a recording.

    sealab bench load [--seconds 60] [--clients 20] [--rps 200]     # load
    sealab bench load --seconds 600 --clients 2 --rps 5             # soak / 10-min recording

Starts ``sealab serve`` (simulator, fig4b running), records, opens ``--clients`` WebSocket
streams at 30 frames/s and sends ``--rps`` REST requests per second (status, state,
parameter patches), then prints: the loop's lateness / missed deadlines / compute time over
the run (every tick, read from the ring), recording drops, server and control-process CPU,
and their memory at the start and end (with the slope) — flat memory is the soak criterion.
The clients run in this process on the CPUs the loop does not use (they stand in for other
machines); the server keeps off the loop's CPU by itself.
"""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from typing import Any

import numpy as np

__all__ = ["bench_load"]


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


async def _streams(port: int, n: int, seconds: float, counts: list[int]) -> None:
    import websockets

    async def one(i: int) -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}/ws/stream", max_size=None) as ws:
            await ws.send(json.dumps({"signals": ["q_true_rad", "q_des_rad", "tau_m_applied_Nm", "tau_s_Nm",
                                                  "d2_hat_rad_s2", "lateness_ns"],
                                      "rate_hz": 30, "buckets_per_s": 400}))
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=2)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes):
                    counts[i] += 1

    await asyncio.gather(*(one(i) for i in range(n)))


def _rest_load(port: int, rps: float, seconds: float, out: dict[str, Any]) -> None:
    import httpx

    codes: dict[int, int] = {}
    lat = []
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as c:
        end = time.monotonic() + seconds
        i = 0
        nxt = time.monotonic()
        while time.monotonic() < end:
            kind = i % 10
            t0 = time.perf_counter()
            try:
                if kind < 6:
                    r = c.get("/api/status")
                elif kind < 9:
                    r = c.get("/api/state")
                else:
                    r = c.patch("/api/params", json={"set": {"position.rho_Nm": 0.02 if i % 20 else 0.021}})
                codes[r.status_code] = codes.get(r.status_code, 0) + 1
            except httpx.HTTPError:
                codes[-1] = codes.get(-1, 0) + 1
            lat.append(time.perf_counter() - t0)
            i += 1
            nxt += 1.0 / rps
            time.sleep(max(0.0, nxt - time.monotonic()))
    out["rest_requests"] = i
    out["rest_codes"] = {str(k): v for k, v in codes.items()}
    out["rest_achieved_rps"] = i / seconds
    out["rest_p95_ms"] = float(np.percentile(lat, 95) * 1e3) if lat else float("nan")


def bench_load(*, seconds: float = 60.0, clients: int = 20, rps: float = 200.0) -> dict[str, Any]:
    """The whole system for ``seconds`` s under load: ``clients`` streaming WebSocket clients
    and ``rps`` REST requests per second while a recording runs (see the module docstring)."""
    import httpx

    from server.bench.loop import RingTiming
    from server.bench.loop import _proc_cpu_s as _cpu_s
    from server.ipc.shm import StateSegment
    from server.rt import default_loop_cpu, keep_off_cpus

    seconds, clients, rps = float(seconds), int(clients), float(rps)
    shm = f"sealab-load-{uuid.uuid4().hex[:8]}"
    with socket.socket() as sk:  # a free port: never talk to another server by mistake
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    rec_dir = tempfile.mkdtemp(prefix="sealab-load-")
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--shm", shm,
                             "--no-viser", "--recordings", rec_dir])  # its warnings and errors: on our stderr
    out: dict[str, Any] = {"seconds": seconds, "clients": clients, "rps_target": rps}
    # the clients stand in for other machines: keep their CPU work off the loop's CPU
    out["clients_on_cpus"] = keep_off_cpus({default_loop_cpu()})
    try:
        api = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10)
        for _ in range(300):
            if proc.poll() is not None:
                raise RuntimeError(f"sealab serve exited with {proc.returncode} before answering")
            try:
                if api.get("/api/status").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        else:
            raise RuntimeError(f"sealab serve did not answer on port {port} within 30 s")
        for path, body in (("/api/presets/fig4b", None), ("/api/recordings/start", {"name": "load"})):
            r = api.post(path, json=body)
            if r.status_code != 200:
                raise RuntimeError(f"POST {path}: {r.status_code} {r.text[:300]}")
        seg = StateSegment.attach(shm)
        loop_pid = int(seg.writer_pid)
        mem = {"server": [_rss_mb(proc.pid)], "loop": [_rss_mb(loop_pid)]}
        cpu0 = {"server": _cpu_s(proc.pid), "loop": _cpu_s(loop_pid)}
        counts = [0] * clients
        rest: dict[str, Any] = {}
        th_ws = threading.Thread(target=lambda: asyncio.run(_streams(port, clients, seconds, counts)), daemon=True)
        th_rest = threading.Thread(target=_rest_load, args=(port, rps, seconds, rest), daemon=True)
        t0 = time.monotonic()
        th_ws.start()
        th_rest.start()
        timing = RingTiming(seg)
        next_mem = t0 + 5
        while time.monotonic() - t0 < seconds:
            time.sleep(0.5)
            timing.drain()
            if time.monotonic() >= next_mem:
                next_mem += 5
                mem["server"].append(_rss_mb(proc.pid))
                mem["loop"].append(_rss_mb(loop_pid))
        wall = time.monotonic() - t0
        cpu = {k: 100 * (_cpu_s(p) - cpu0[k]) / wall for k, p in (("server", proc.pid), ("loop", loop_pid))}
        th_ws.join(timeout=10)
        th_rest.join(timeout=10)
        stop = api.post("/api/recordings/stop").json()
        out.update(timing.figures())
        out.update({
            "recording_samples": stop.get("samples"), "recording_drops": stop.get("drops"),
            "stream_frames_per_client_per_s": float(np.mean(counts) / wall) if clients else 0.0,
            "server_cpu_percent": cpu["server"], "loop_cpu_percent": cpu["loop"],
            "server_rss_mb_start_end": [mem["server"][0], mem["server"][-1]],
            "loop_rss_mb_start_end": [mem["loop"][0], mem["loop"][-1]],
            "server_rss_slope_mb_per_min": _slope(mem["server"]), "loop_rss_slope_mb_per_min": _slope(mem["loop"]),
            **rest,
        })
        seg.close()
        api.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
        import shutil

        shutil.rmtree(rec_dir, ignore_errors=True)
    return out


def _slope(samples_mb: list[float]) -> float:
    """Least-squares slope of memory samples taken every 5 s, MB per minute (after the first
    minute's warm-up if long enough)."""
    y = np.asarray(samples_mb, dtype=float)
    if y.size > 24:
        y = y[12:]
    if y.size < 3:
        return float("nan")
    x = np.arange(y.size) * 5 / 60
    return float(np.polyfit(x, y, 1)[0])
