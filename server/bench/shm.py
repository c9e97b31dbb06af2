"""``sealab bench shm``: the shared-memory segment's costs on this machine.

1. record write cost in-process: commit alone, and every field of the record set by
   attribute then committed (as a loop tick does; the fields from the layout), µs;
2. ``window(1000)`` read by this process while a separate writer process runs at 2 kHz;
3. ``wait_applied`` return latency after the writer's ack, and the send-to-applied round trip.

Progress lines go to stderr; the figures are returned (``sealab bench shm --json`` prints one
JSON object).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from server.ipc.shm import SegmentNotFound, StateSegment
from server.protocol.layout import ACK_OK, DEFAULT_RING_CAPACITY, RECORD_DTYPE, WriterState

__all__ = ["bench_shm"]


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _fill_every_field() -> Callable[[Any, float], None]:
    """``fill(rec, x)``: every record field but ``seq`` set by attribute (floats to ``x``,
    integers to 1), as straight-line code generated from the layout (as the tick's fill is)."""
    lines = [f"    rec.{n} = {'x' if RECORD_DTYPE.fields[n][0].kind == 'f' else '1'}"
             for n in RECORD_DTYPE.names if n != "seq"]
    namespace: dict[str, Any] = {}
    exec(compile("def fill(rec, x):\n" + "\n".join(lines) + "\n", "<bench fill>", "exec"), namespace)  # from the layout
    return namespace["fill"]


def _writer(name: str, tick_rate_hz: float, duration_s: float) -> None:
    """Child process: a writer committing records at ``tick_rate_hz`` and acking commands
    with the ack time (CLOCK_MONOTONIC ns) as the message."""
    seg = StateSegment.create(name, tick_rate_hz, stale_after_s=0.0)
    try:
        seg.set_state(WriterState.RUNNING)
        period_ns = int(1e9 / tick_rate_hz)
        t0 = time.monotonic_ns()
        nxt = t0
        rec = seg.next_record()
        end = t0 + int(duration_s * 1e9)
        while (now := time.monotonic_ns()) < end:
            if now < nxt:
                time.sleep(max(0.0, (nxt - now) / 1e9 - 50e-6))
                continue
            nxt += period_ns
            rec.t_ns = now
            rec.t_s = (now - t0) / 1e9
            rec.q_rad = rec.t_s
            seg.commit()
            cmd = seg.poll_command()
            if cmd is not None:
                # the ack message carries the ack time so the client can measure latency
                seg.ack_command(cmd[0], ACK_OK, str(time.monotonic_ns()))
    finally:
        seg.close()


def _percentiles_us(samples_ns: list[int]) -> str:
    a = np.asarray(samples_ns, dtype=float) / 1e3
    p50, p99, mx = np.percentile(a, 50), np.percentile(a, 99), a.max()
    return f"p50 {p50:7.2f} µs  p99 {p99:7.2f} µs  max {mx:7.2f} µs  (n={len(a)})"


def bench_shm(*, seconds: float = 3.0) -> dict[str, float]:
    """Measure the segment's costs (see the module docstring) over about ``seconds`` s of
    reads and commands; return the figures."""
    import multiprocessing as mp

    results: dict[str, float] = {}
    name = f"sealab-bshm-{os.getpid()}"  # (a prefix of its own: the tests check what each leaves)
    fill = _fill_every_field()
    n_fields = len(RECORD_DTYPE.names) - 1
    seg = StateSegment.create(name, capacity=DEFAULT_RING_CAPACITY)
    try:
        rec = seg.next_record()
        n = 200_000
        t0 = time.perf_counter_ns()
        for _ in range(n):
            seg.commit()
        results["commit_us"] = (time.perf_counter_ns() - t0) / n / 1e3
        t0 = time.perf_counter_ns()
        for _ in range(n // 4):
            fill(rec, 0.5)
            seg.commit()
        results["record_write_us"] = (time.perf_counter_ns() - t0) / (n // 4) / 1e3
    finally:
        seg.close()
    _say(f"commit only            {results['commit_us']:.3f} µs/record")
    _say(f"fill {n_fields} fields+commit  {results['record_write_us']:.3f} µs/record")

    ctx = mp.get_context("spawn")
    proc = ctx.Process(target=_writer, args=(name, 2000.0, seconds + 1.5))
    proc.start()
    try:
        deadline = time.monotonic() + 10.0
        while True:
            try:
                reader = StateSegment.attach(name)
                if reader.write_count >= 1000:
                    break
                reader.close()
            except SegmentNotFound:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("bench writer did not start")
            time.sleep(0.01)
        with reader:
            read_ns: list[int] = []
            end = time.monotonic() + seconds / 2
            while time.monotonic() < end:
                t0 = time.perf_counter_ns()
                w = reader.window(1000)
                read_ns.append(time.perf_counter_ns() - t0)
                assert len(w) == 1000
                time.sleep(0.001)
            _say(f"window(1000) read      {_percentiles_us(read_ns)}")
            results["window1000_p50_us"] = float(np.percentile(read_ns, 50)) / 1e3
            results["window1000_p99_us"] = float(np.percentile(read_ns, 99)) / 1e3
            results["window1000_max_us"] = max(read_ns) / 1e3
            after_ack_ns: list[int] = []
            roundtrip_ns: list[int] = []
            end = time.monotonic() + seconds / 2
            while time.monotonic() < end:
                t_send = time.monotonic_ns()
                v = reader.send_command({"bench": True})
                status, msg = reader.wait_applied(v, timeout_s=1.0)
                t_ret = time.monotonic_ns()
                if status == ACK_OK:
                    after_ack_ns.append(t_ret - int(msg))
                    roundtrip_ns.append(t_ret - t_send)
                time.sleep(0.002)
            _say(f"wait_applied after ack {_percentiles_us(after_ack_ns)}")
            _say(f"send -> applied        {_percentiles_us(roundtrip_ns)}")
            results["wait_applied_after_ack_p50_us"] = float(np.percentile(after_ack_ns, 50)) / 1e3
            results["wait_applied_after_ack_p99_us"] = float(np.percentile(after_ack_ns, 99)) / 1e3
            results["send_to_applied_p50_us"] = float(np.percentile(roundtrip_ns, 50)) / 1e3
    finally:
        proc.join(timeout=seconds + 5)
        if proc.is_alive():
            proc.kill()
            proc.join()
    return results
