"""The real control process and its shared memory, as separate OS processes."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from control_core.scenario import PRESETS, simulate
from server.analysis.records import metrics_from_records
from server.ipc.client import CommandRejected, LoopClient
from server.ipc.shm import StateSegment
from server.testing.waiting import wait_until
from tests.loop_helpers import control_process, output_tail, popen_logged, segment_exists, stop_process


@pytest.mark.slow
def test_preset_in_the_real_process_matches_sealab_sim():
    """test that fig4c (a step, then a random torque: shortened to 6 s, the disturbance at
    4–5.5 s) run by the control process in real time reaches the metrics of `sealab sim`

    The simulator advances one tick per loop tick, whatever the wall-clock jitter, and the loop
    runs the same ControlStack code on the same inputs.  The only difference is where the
    disturbance's time origin falls in floating point (the loop's clock is at some t0 > 0);
    through the encoder quantisation and sgn(σ) a 1e-12 perturbation flips a count or a sign
    somewhere, after which the runs differ at the level of the quantisation noise (measured: 3e-5
    relative on rms_error).  The tolerance is 1 % on errors and peak torque, 3 % on the
    chattering measures.
    """
    base = PRESETS["fig4c"]
    scn = replace(base, duration_s=6.0, disturbances=(dict(base.disturbances[0], t0_s=4.0, t1_s=5.5),))
    n = 12000  # 6 s at 2 kHz, in real time
    with control_process() as (proc, client):
        v = client.command({"op": "preset", "scenario": scn.to_dict()}, timeout_s=10)
        wait_until(lambda: client.records_since_version(v).size >= n, timeout_s=120,
                   what=f"{n} records of the preset",
                   describe=lambda: (f"{client.records_since_version(v).size} records; alive {client.alive()}; "
                                     f"{output_tail(proc)}"))
        recs = client.records_since_version(v)[:n]
        assert recs.size == n
        assert np.all(np.diff(recs["seq"].astype(np.int64)) == 1)  # nothing lost
        assert np.all(recs["fault"] == 0) and np.all(recs["mode"] == 1)
    got = metrics_from_records(recs, scn)
    want = simulate(scn).metrics()
    for k, w in want.items():
        if np.isfinite(w):
            rel = 0.03 if k in ("hf_torque_rms", "torque_tv") else 0.01
            assert got[k] == pytest.approx(w, rel=rel, abs=1e-9), k


def _reader(name: str, reading: Any) -> None:
    """A reading process: attach, then follow the ring for ever (until killed); ``reading``
    (an Event) is set once it has read records."""
    seg = StateSegment.attach(name)
    seq = seg.write_count
    while True:
        seq = seg.since(seq).last_seq
        reading.set()
        time.sleep(0.005)  # a reader's own pace (100 Hz, like the server's stream)


def test_killed_reader_does_not_disturb_the_loop():
    """test that SIGKILL of a reading process leaves the segment and the loop running"""
    with control_process() as (proc, client):
        ctx = mp.get_context("spawn")
        reading = ctx.Event()
        r = ctx.Process(target=_reader, args=(client.seg.name, reading))
        r.start()
        try:
            assert reading.wait(timeout=60), "the reader process never read a record"
        finally:
            os.kill(r.pid, signal.SIGKILL)
            r.join(timeout=30)
        assert r.exitcode == -signal.SIGKILL
        n0 = client.seg.write_count
        wait_until(lambda: client.seg.write_count - n0 > 500, timeout_s=30, what="the loop writes on",
                   describe=lambda: (client.seg.write_count - n0, output_tail(proc)))
        assert client.alive(1.0)
        again = StateSegment.attach(client.seg.name)  # the segment still exists
        try:
            assert again.write_count > n0
        finally:
            again.close()
        client.command({"op": "mode", "mode": "position"}, timeout_s=10)  # and still obeys
        wait_until(lambda: client.latest()["mode"] == 1, timeout_s=10, what="position mode in the records")


def test_killed_control_process_is_seen_dead_at_once_and_restart_is_clean():
    """test that a reader sees a SIGKILLed control process as dead by its pid (not by waiting for
    its heartbeat to age), commands time out, and a new process starts over the stale segment"""
    with control_process() as (proc, client):
        name = client.seg.name
        wait_until(client.alive, timeout_s=10, what="the loop alive before the kill")
        os.kill(proc.pid, signal.SIGKILL)
        # an hour of heartbeat allowance: only the writer's pid can tell it is dead
        wait_until(lambda: not client.alive(3600.0), timeout_s=10, what="the killed writer seen dead",
                   describe=lambda: (proc.poll(), client.seg.writer_pid))
        with pytest.raises(TimeoutError, match="not alive"):
            client.command({"op": "mode", "mode": "idle"}, timeout_s=0.2)
        proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        assert segment_exists(name)  # a killed writer cannot remove its segment
        # a new process replaces the stale segment of the dead one
        new = popen_logged([sys.executable, "-m", "server.cli", "control", "--shm", name, "--no-rt"],
                           f"control-restart-{name}")
        c2 = None
        try:
            # (attach waits for a live writer: never the dead one's stale segment)
            got = wait_until(lambda: new.poll() is not None or LoopClient.attach(name, timeout_s=0.5),
                             timeout_s=30, what="the restarted control process on the stale segment",
                             describe=lambda: output_tail(new))
            assert got is not True, f"the restarted control process ended: {output_tail(new)}"
            c2 = got
            wait_until(lambda: c2.alive() and c2.seg.writer_pid == new.pid, timeout_s=30,
                       what="the new writer alive", describe=lambda: (c2.seg.writer_pid, new.pid, output_tail(new)))
            with pytest.raises(CommandRejected):
                c2.command({"op": "mode", "mode": "sideways"}, timeout_s=10)
        finally:
            if c2 is not None:
                c2.close()
            rc = stop_process(new)
        assert rc == 0, output_tail(new)
        assert not segment_exists(name)  # the new writer removed its segment on SIGTERM


def test_a_stopped_control_process_is_seen_dead_by_its_heartbeat_and_alive_when_continued():
    """test that a control process that stops running (SIGSTOP, pid still alive) is seen dead once
    its heartbeat is older than the allowance, and alive again when continued"""
    with control_process() as (proc, client):
        wait_until(client.alive, timeout_s=10, what="the loop alive before the stop")
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            wait_until(lambda: not client.alive(0.1), timeout_s=10, what="the stopped writer seen dead")
            assert client.alive(3600.0)  # its pid lives: only the heartbeat told
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        wait_until(lambda: client.alive(0.1), timeout_s=30, what="the continued writer alive again",
                   describe=lambda: output_tail(proc))
        client.command({"op": "mode", "mode": "idle"}, timeout_s=10)
