"""When the server counts the control process gone: a loop held back by a loaded machine (no
heartbeat for a few hundred ms) is shown as not alive but is not gone, so commands and runs go
on; one that exited is gone at once, and one that stopped beating for ``STALL_LIMIT_S`` too."""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Any

import pytest

from server.api.hub import STALL_LIMIT_S, Hub
from server.ipc.shm import remove_stale_segments
from server.testing.waiting import wait_until
from tests.loop_helpers import control_process
from tests.state_helpers import api_rig, ok


def test_a_stalled_loop_is_shown_not_alive_and_gone_only_after_the_stall_limit():
    """test that a SIGSTOPped control process is not alive after 0.2 s but not gone; gone after
    STALL_LIMIT_S with the heartbeat's age in the reason; running again when continued; and
    gone at once when killed"""
    with control_process() as (proc, client):
        hub = Hub(client.seg.name)
        try:
            wait_until(hub.alive, timeout_s=10, what="the loop alive before the stop")
            assert hub.gone() is None
            os.kill(proc.pid, signal.SIGSTOP)
            t_stop = time.monotonic()
            try:
                wait_until(lambda: not hub.alive(), timeout_s=5, what="the stalled loop shown not alive")
                assert hub.gone() is None or time.monotonic() - t_stop >= STALL_LIMIT_S
                why = wait_until(hub.gone, timeout_s=STALL_LIMIT_S + 5, what="the stalled loop counted gone")
                assert time.monotonic() - t_stop >= STALL_LIMIT_S
                assert why.startswith("the control process is not running (no heartbeat for "), why
            finally:
                os.kill(proc.pid, signal.SIGCONT)
            wait_until(lambda: hub.gone() is None and hub.alive(), timeout_s=10, what="the continued loop running")
            proc.kill()
            proc.wait(timeout=10)
            assert hub.gone() == "the control process is not running"  # its pid: no waiting for the beat
        finally:
            hub.close()
            remove_stale_segments(prefix="", name=client.seg.name, stale_after_s=0.0)  # the killed writer's


def test_sealab_serve_reattaches_to_a_stalled_loop_not_to_a_killed_one():
    """test that `sealab serve`'s start takes a control process held back for 0.7 s (SIGSTOP)
    as running, to reattach to it (it asked for a beat within 0.5 s, started a second
    control process beside it and that one was refused the segment), but not one stalled past
    STALL_LIMIT_S, nor a killed one, nor a missing segment"""
    from server.api.serve import loop_running

    with control_process() as (proc, client):
        name = client.seg.name
        wait_until(client.alive, timeout_s=10, what="the loop alive before the stop")
        assert loop_running(name)
        os.kill(proc.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            wait_until(lambda: time.monotonic() - t_stop > 0.7, timeout_s=5, what="0.7 s of stall")
            stalled = loop_running(name), (time.monotonic_ns() - client.seg.heartbeat_ns) / 1e9
            wait_until(lambda: not loop_running(name), timeout_s=STALL_LIMIT_S + 5, what="the hung loop not running")
            assert time.monotonic() - t_stop >= STALL_LIMIT_S
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        assert stalled[0] and stalled[1] < STALL_LIMIT_S, stalled
        wait_until(lambda: loop_running(name), timeout_s=10, what="the continued loop running again")
        proc.kill()
        proc.wait(timeout=10)
        assert not loop_running(name)  # its pid: at once
        remove_stale_segments(prefix="", name=name, stale_after_s=0.0)
        assert not loop_running(name)  # no segment


@pytest.mark.slow
def test_an_experiment_goes_on_through_a_stall_and_fails_when_the_loop_is_killed(tmp_path):
    """test that an experiment whose control process is held back for 0.5 s (SIGSTOP) ends
    done, and a command sent meanwhile is applied once it runs again; and that one whose
    control process is killed fails at once, saying it is not running"""
    with api_rig(tmp_path / "recordings") as rig:
        tc = rig.tc
        pid = rig.hub.seg.writer_pid
        run = ok(tc.post("/api/experiments", json={"preset": "fig4b", "duration_s": 2, "record": False,
                                                   "wait": False, "name": "stalled"}))
        wait_until(lambda: ok(tc.get(f"/api/experiments/{run['id']}"))["state"] == "running", timeout_s=30,
                   what="the experiment running")
        answer: dict[str, Any] = {}
        change = threading.Thread(target=lambda: answer.update(r=tc.patch(
            "/api/params", json={"set": {"position.rho_Nm": 0.021}})))
        os.kill(pid, signal.SIGSTOP)
        try:
            wait_until(lambda: not rig.hub.alive(), timeout_s=5, what="the stalled loop shown not alive")
            change.start()
            time.sleep(0.5)  # the scenario: a loop held back for half a second
        finally:
            os.kill(pid, signal.SIGCONT)
        change.join(timeout=30)
        assert answer["r"].status_code == 200, answer["r"].text
        assert answer["r"].json()["values"]["position.rho_Nm"] == 0.021
        done = wait_until(lambda: (r := ok(tc.get(f"/api/experiments/{run['id']}")))["state"] in ("done", "failed")
                          and r, timeout_s=30, what="the experiment to end")
        assert done["state"] == "done", done["error"]
        run = ok(tc.post("/api/experiments", json={"preset": "fig4b", "duration_s": 20, "record": False,
                                                   "wait": False, "name": "killed"}))
        wait_until(lambda: ok(tc.get(f"/api/experiments/{run['id']}"))["state"] == "running", timeout_s=30,
                   what="the experiment running")
        rig.proc.kill()
        rig.proc.wait(timeout=10)
        t_kill = time.monotonic()
        failed = wait_until(lambda: (r := ok(tc.get(f"/api/experiments/{run['id']}")))["state"] == "failed" and r,
                            timeout_s=STALL_LIMIT_S, what="the experiment failed")
        assert time.monotonic() - t_kill < STALL_LIMIT_S
        assert failed["error"] == "stopped during the experiment: the control process is not running", failed
        r = tc.put("/api/mode", json={"mode": "position"})
        assert r.status_code == 503 and r.json()["detail"] == "the control process is not running", r.text
        assert [x.name for x in remove_stale_segments(prefix="", name=rig.hub.shm_name, stale_after_s=0.0)] == [
            rig.hub.shm_name]  # the killed writer left its segment
