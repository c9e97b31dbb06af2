"""The real control process and its shared memory, as separate OS processes."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from control_core.scenario import PRESETS, simulate
from server.client import CommandRejected, LoopClient
from server.records import metrics_from_records
from server.shm import StateSegment

from .loop_helpers import control_process


def test_preset_in_the_real_process_matches_sealab_sim():
    """test that fig4b run by the control process in real time reaches the metrics of `sealab sim fig4b`

    The simulator advances one tick per loop tick, whatever the wall-clock jitter, and the loop
    runs the same ControlStack code on the same inputs.  The only difference is where the
    disturbance's time origin falls in floating point (the loop's clock is at some t0 > 0);
    through the encoder quantisation and sgn(σ) a 1e-12 perturbation flips a count or a sign
    somewhere, after which the runs differ at the level of the quantisation noise (measured: 3e-5
    relative on rms_error).  The tolerance is 1 % on errors and peak torque, 3 % on the
    chattering measures.
    """
    with control_process() as (proc, client):
        v = client.command({"op": "preset", "name": "fig4b"})
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            recs = client.records_since_version(v)
            if recs.size >= 40000:
                break
            time.sleep(0.5)
        recs = recs[:40000]
        assert recs.size == 40000
        assert np.all(np.diff(recs["seq"].astype(np.int64)) == 1)  # nothing lost
    got = metrics_from_records(recs, PRESETS["fig4b"])
    want = simulate(PRESETS["fig4b"]).metrics()
    for k, w in want.items():
        if np.isfinite(w):
            rel = 0.03 if k in ("hf_torque_rms", "torque_tv") else 0.01
            assert got[k] == pytest.approx(w, rel=rel, abs=1e-9), k


def _reader(name: str) -> None:
    seg = StateSegment.attach(name)
    seq = seg.write_count
    while True:
        seq = seg.since(seq).last_seq
        time.sleep(0.005)


def test_killed_reader_does_not_disturb_the_loop():
    """test that SIGKILL of a reading process leaves the segment and the loop running"""
    with control_process() as (proc, client):
        ctx = mp.get_context("spawn")
        r = ctx.Process(target=_reader, args=(client.seg.name,))
        r.start()
        time.sleep(1.0)
        os.kill(r.pid, signal.SIGKILL)
        r.join()
        n0 = client.seg.write_count
        time.sleep(0.5)
        assert client.seg.write_count - n0 > 500
        assert client.alive()
        again = StateSegment.attach(client.seg.name)  # the segment still exists
        assert again.write_count > n0
        again.close()
        client.command({"op": "mode", "mode": "position"})  # and still obeys


def test_killed_control_process_is_seen_within_100_ms_and_restart_is_clean():
    """test that a reader sees a SIGKILLed control process as dead within 100 ms, and a new one starts over the stale segment"""
    with control_process() as (proc, client):
        name = client.seg.name
        assert client.alive()
        os.kill(proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        while client.alive(0.1):
            time.sleep(0.002)
        assert time.monotonic() - t0 < 0.1
        with pytest.raises(TimeoutError):
            client.command({"op": "mode", "mode": "idle"}, timeout_s=0.2)
        proc.wait()
        # a new process replaces the stale segment of the dead one
        new = subprocess.Popen([sys.executable, "-m", "server.control_process", "--shm", name, "--no-rt"],
                               stderr=subprocess.PIPE, text=True)
        try:
            c2 = LoopClient.attach(name, timeout_s=20)
            assert c2.alive() and c2.seg.writer_pid == new.pid
            with pytest.raises(CommandRejected):
                c2.command({"op": "mode", "mode": "sideways"})
            c2.close()
        finally:
            new.terminate()
            new.wait(timeout=10)
