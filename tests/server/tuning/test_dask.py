"""Studies on a real Dask cluster: a scheduler and two workers started with Dask's own
commands as processes of their own on loopback.  A killed worker loses no trial and
duplicates none (Dask re-runs its task; the study is told once, from the client); an
unreachable scheduler is a clear error within seconds; ``sealab sweep --cluster``."""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from server.analysis.sweep import run_one
from server.testing.dask_cluster import loopback_cluster
from server.tuning.execution import ClusterError, DaskCluster, open_execution
from server.tuning.study import Study
from tests.server.tuning.helpers import SHORT_S, short_spec


@pytest.mark.slow
@pytest.mark.xdist_group("leak-check")  # a killed worker: see tests/leakcheck_plugin.py
def test_a_study_on_two_workers_survives_one_killed_mid_study_and_sweep_runs_there(tmp_path):
    """test that `sealab sweep --cluster` gives the local metrics; that a study of 12 trials on
    two Dask workers, one of them killed (SIGKILL) after the third trial, ends with 12
    complete trials: none failed, none re-queued, none twice"""
    with loopback_cluster(tmp_path / "dask") as (addr, workers):
        with DaskCluster(addr, timeout_s=30) as ex:
            ex.wait_for_workers(2, timeout_s=60)
            assert ex.slots == 2
            r = subprocess.run([sys.executable, "-m", "server.cli", "sweep", "fig4b", "--set", "g_dob=100,400",
                                "--duration", str(SHORT_S), "--cluster", addr, "--json"], capture_output=True,
                               text=True, timeout=120)
            assert r.returncode == 0, r.stderr
            runs = json.loads(r.stdout)["runs"]
            assert [x["settings"] for x in runs] == [{"g_dob": "100"}, {"g_dob": "400"}]
            local = run_one(("fig4b", {"g_dob": "100"}, SHORT_S))
            assert {k: v for k, v in runs[0]["metrics"].items() if v is not None} == pytest.approx(
                {k: v for k, v in local.items() if math.isfinite(v)})

            killed = []

            def progress(p):
                if p.done >= 3 and not killed:
                    workers[0].kill()
                    workers[0].wait(10)
                    killed.append(p.done)

            out = Study("d", short_spec(), root=tmp_path).run(12, ex, progress=progress)
            assert killed and out["complete"] == 12 and out["failed"] == 0 and out["requeued"] == 0, out
            trials = Study("d", root=tmp_path).optuna.get_trials(deepcopy=False)
            assert len(trials) == 12 and sorted(t.number for t in trials) == list(range(12))
            assert all(t.state.name == "COMPLETE" for t in trials)
            assert len({tuple(sorted(t.params.items())) for t in trials}) == 12
            assert ex.workers() == 1  # the study went on with the worker left
            assert out["where"] == f"Dask cluster {addr}"


@contextlib.contextmanager
def _port(listening: bool, full: bool = False) -> Iterator[int]:
    """A loopback TCP port of ours: bound only (a connection is refused: nothing listens),
    listening and never answering (a connection is made, the Dask handshake gets no reply),
    or ``full``: its accept queue filled by connections never accepted, so that the kernel
    drops a new connection's SYN (a host that does not answer)."""
    with contextlib.ExitStack() as stack:
        s = stack.enter_context(socket.socket())
        s.bind(("127.0.0.1", 0))
        if listening:
            s.listen(0 if full else 8)
        for _ in range(4 if full else 0):
            c = stack.enter_context(socket.socket())
            c.setblocking(False)
            with contextlib.suppress(BlockingIOError):
                c.connect(s.getsockname())
        yield s.getsockname()[1]


@pytest.mark.slow  # (it waits out the connect timeouts: 3–5 s)
def test_an_unreachable_scheduler_is_a_clear_error_within_seconds():
    """test that a cluster address where nothing listens fails at once (the refused connection
    said), one that does not answer once the connect timeout is over, one that accepts and
    sends no handshake once the connect and handshake timeouts are over (Dask's client alone
    waits for ever), each naming the address and how to start a scheduler; a malformed
    address is refused at once"""
    with _port(listening=False) as port:
        addr = f"tcp://127.0.0.1:{port}"
        t0 = time.monotonic()
        with pytest.raises(ClusterError, match="connection was refused") as err:
            open_execution(addr)
        assert time.monotonic() - t0 < 1.0
    assert addr in str(err.value) and "dask scheduler" in str(err.value)
    with _port(listening=True, full=True) as port:  # (a shorter wait than the default 3 s)
        addr = f"tcp://127.0.0.1:{port}"
        t0 = time.monotonic()
        with pytest.raises(ClusterError, match="no answer within 1 s") as err:
            DaskCluster(addr, timeout_s=1.0)
        assert 0.9 <= time.monotonic() - t0 < 3.0
    assert addr in str(err.value) and "dask scheduler" in str(err.value)
    with _port(listening=True) as port:  # (shorter waits than the defaults, 3 s and 10 s)
        addr = f"tcp://127.0.0.1:{port}"
        t0 = time.monotonic()
        with pytest.raises(ClusterError, match="sent no Dask handshake in 2 s") as err:
            DaskCluster(addr, timeout_s=1.0, handshake_timeout_s=1.0)
        assert 1.9 <= time.monotonic() - t0 < 6.0
    assert addr in str(err.value) and "dask scheduler" in str(err.value)
    with pytest.raises(ClusterError, match="tcp://HOST"):
        open_execution("127.0.0.1:8786")


@pytest.mark.slow
def test_sweep_and_tune_exit_2_on_an_unreachable_scheduler(tmp_path):
    """test that both commands refuse an unreachable --cluster with the reason, exit 2"""
    env_args = {"capture_output": True, "text": True, "timeout": 60,
                "env": {**os.environ, "SEALAB_STUDIES": str(tmp_path)}}
    with _port(listening=False) as port:
        addr = f"tcp://127.0.0.1:{port}"
        r = subprocess.run([sys.executable, "-m", "server.cli", "sweep", "fig4b", "--set", "g_dob=100",
                            "--cluster", addr], **env_args)
        assert r.returncode == 2 and "cannot reach the Dask scheduler" in r.stderr, r.stderr
        r = subprocess.run([sys.executable, "-m", "server.cli", "tune", "fig4b", "--minimize", "rms_error",
                            "--space", "g_dob=50:1000:log", "--cluster", addr, "--study", "u"], **env_args)
        assert r.returncode == 2 and "cannot reach the Dask scheduler" in r.stderr, r.stderr
