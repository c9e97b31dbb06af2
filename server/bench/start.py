"""``sealab bench start``: how much a control process starting up holds back another one
already running on the same CPU (two actuators on one machine, or a restart beside a loop).

A loop A runs; a second ``sealab control`` B starts on A's CPU, runs 1 s and stops, several
times.  The figures are A's worst wake-up lateness while each B started (until it ran 1 s)
and while it stopped (SIGTERM to exit), against A's worst over as long a window with
neither (the machine's own noise).  A process that does its costly start-up or exit
(memory locking, the full garbage collection, the interpreter's teardown) at SCHED_FIFO on
that CPU shows here as tens of ms more than the quiet figure.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from typing import Any

import numpy as np

__all__ = ["bench_start"]

B_RUN_TICKS = 2000
"""How long each second process runs once started, ticks (1 s at 2 kHz)."""


def _control(name: str, cpu: int) -> subprocess.Popen:
    from server.api.serve import control_process_command

    return subprocess.Popen(control_process_command(name, "sim", extra=["--cpu", str(cpu)]),
                            stdout=subprocess.DEVNULL)  # errors: on our stderr


def _max_late_ms(seg: Any, since: int) -> float:
    w = seg.window(seg.write_count - since)
    return float(w["lateness_ns"].max()) / 1e6 if w.size else float("nan")


def bench_start(*, quick: bool = False) -> dict[str, Any]:
    """Start and stop a second control process beside a running one 5 times (2 with
    ``quick``); return the running loop's worst lateness during the starts, the stops and
    while neither happens, ms."""
    from server.ipc.client import LoopClient
    from server.testing.waiting import stop_process, wait_until

    starts = 2 if quick else 5
    cpu = (os.cpu_count() or 1) - 1
    tag = uuid.uuid4().hex[:8]
    a_name = f"sealab-bstart-a-{tag}"  # (a prefix of its own: the tests check what each leaves)
    a = _control(a_name, cpu)
    started, stopped, quiet = [], [], []
    try:
        client = LoopClient.attach(a_name, timeout_s=20)
        seg = client.seg
        try:
            time.sleep(1.0)
            for i in range(starts):
                n0 = seg.write_count
                t0 = time.monotonic()
                b_name = f"sealab-bstart-b{i}-{tag}"
                b = _control(b_name, cpu)
                try:
                    b_client = LoopClient.attach(b_name, timeout_s=20)
                    try:
                        wait_until(lambda: b_client.seg.write_count >= B_RUN_TICKS, timeout_s=30,  # noqa: B023
                                   what="the second control process running")
                    finally:
                        b_client.close()
                    started.append(_max_late_ms(seg, n0))
                    n1 = seg.write_count
                finally:
                    stop_process(b)
                stopped.append(_max_late_ms(seg, n1))
                window_s = time.monotonic() - t0
                n2 = seg.write_count
                time.sleep(window_s)
                quiet.append(_max_late_ms(seg, n2))
                print(f"{i + 1}/{starts}: the running loop's worst lateness {started[-1]:.2f} ms while the second "
                      f"started, {stopped[-1]:.2f} ms while it stopped, {quiet[-1]:.2f} ms with neither",
                      file=sys.stderr, flush=True)
        finally:
            client.close()
    finally:
        stop_process(a)
    return {
        "starts": starts,
        "lateness_max_start_ms_median": float(np.median(started)),
        "lateness_max_start_ms_max": float(np.max(started)),
        "lateness_max_stop_ms_median": float(np.median(stopped)),
        "lateness_max_stop_ms_max": float(np.max(stopped)),
        "lateness_max_quiet_ms_median": float(np.median(quiet)),
        "lateness_max_quiet_ms_max": float(np.max(quiet)),
    }
