"""``sealab tune`` and ``sealab profiles``: refusals naming the flag, a study with its front
table, figure and JSON, a run killed with SIGKILL that resumes with its trials kept, a point
saved as a gain profile that `profiles show/diff` read."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from server.cli import main
from server.testing.waiting import wait_until
from server.tuning.study import Study
from tests.image_checks import axes_boxes, ink_mask, read_png, trace_mask
from tests.leakcheck_plugin import group_pids, mapped_semaphores, remove_semaphores

QUESTION = ["fig4b", "--minimize", "rms_error", "--minimize", "hf_torque_rms", "--space", "g_dob=50:1000:log",
            "--space", "rho=0.005:0.1:log", "--constraint", "saturated_fraction<=0", "--duration", "1.5"]


@pytest.fixture
def folders(tmp_path, monkeypatch):
    monkeypatch.setenv("SEALAB_STUDIES", str(tmp_path / "studies"))
    monkeypatch.setenv("SEALAB_PROFILES", str(tmp_path / "profiles"))
    return tmp_path


@pytest.mark.parametrize(("args", "needle"), [
    (["--space", "g_smc=10:5000"], "--space: g_smc: 10:5000 leaves the live limits"),
    (["--minimize", "speed"], "--minimize: unknown metric 'speed'"),
    (["--constraint", "rms_error<0.1"], "--constraint: expected metric<=value"),
    (["--robust", "plant.k=±5%", "--samples", "1"], "--samples: robust objectives need"),
    (["--plant", "nobody"], "--plant: no profile 'nobody'"),
    (["--set", "nope=1"], "--set: unknown setting 'nope'"),
])
def test_a_bad_question_exits_2_naming_the_flag_and_writes_nothing(folders, capsys, args, needle):
    """test that each bad flag is named in the message, exit status 2, no study file"""
    assert main(["tune", *QUESTION, "--study", "x", *args]) == 2
    assert needle in capsys.readouterr().err
    assert not (folders / "studies" / "x.sqlite3").exists()
    assert main(["tune", "--study", "none"]) == 2
    assert "no study 'none'" in capsys.readouterr().err


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=os.environ.copy())


@pytest.mark.slow
@pytest.mark.xdist_group("leak-check")  # its killed pool's semaphores: see tests/leakcheck_plugin.py
def test_tune_prints_the_front_resumes_after_a_kill_and_saves_a_point_as_a_profile(folders):
    """test that `sealab tune` prints the front table and writes the figure; that a run
    killed with SIGKILL mid-study resumes (`--study NAME`) with its earlier trials unchanged
    and ends with the trials asked; that `--json`, `--save-point` and `sealab profiles
    list/show/diff` work on the result"""
    r = _cli("tune", *QUESTION, "--trials", "4", "--study", "k", "--jobs", "2", "--plot", str(folders / "f.png"))
    assert r.returncode == 0, r.stderr
    assert "Pareto front of 'k'" in r.stdout and "preset" in r.stdout and "4 trials in" in r.stdout
    # the figure: one plot frame, the front drawn in it (C3: its markers and line, more than the
    # legend's 80 px), a title above it
    img = read_png(folders / "f.png")
    (box,) = axes_boxes(img)
    assert trace_mask(box.inner(img), "C3").sum() >= 200 and ink_mask(img[: box.top - 2]).any()
    before = {t.number: t.values for t in Study("k").finished_trials()}
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "tune", "--study", "k", "--trials", "40",
                             "--jobs", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        wait_until(lambda: len(Study("k").finished_trials()) >= 7, timeout_s=120, what="7 trials done")
    finally:
        # the pool's semaphores, named while its processes still map them: the resource
        # tracker that would unlink them goes with the group, and the session's leak check
        # counts what is left in /dev/shm
        pool_semaphores = mapped_semaphores(group_pids(proc.pid))
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        wait_until(lambda: not group_pids(proc.pid), timeout_s=10, what="the killed tune's processes gone",
                   describe=lambda: group_pids(proc.pid))
        remove_semaphores(sorted(pool_semaphores - mapped_semaphores()))
    mid = {t.number: t.values for t in Study("k").finished_trials()}
    assert 7 <= len(mid) < 40 and {n: mid[n] for n in before} == before
    r = _cli("tune", "--study", "k", "--trials", "12", "--jobs", "2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["complete"] == max(12, len(mid)) and out["front"], out
    after = {t.number: t.values for t in Study("k").finished_trials()}
    assert {n: after[n] for n in mid} == mid and out["requeued"] >= 1
    n = out["front"][0]["number"]
    r = _cli("tune", "--study", "k", "--save-point", str(n), "--as", "k-best")
    assert r.returncode == 0 and "saved gain profile k-best" in r.stdout, r.stderr
    r = _cli("tune", "--study", "k", "--show")
    assert r.returncode == 0 and "Pareto front" in r.stdout
    r = _cli("profiles", "list", "--kind", "gains")
    assert "k-best" in r.stdout
    r = _cli("profiles", "show", "k-best", "--json")
    assert json.loads(r.stdout)["gains"]["observer.g_dob_rad_s"] == pytest.approx(out["front"][0]["params"]["g_dob"])
    (folders / "profiles" / "bad.json").write_text(json.dumps(
        {"format": "sealab-profile", "version": 1, "kind": "gains", "name": "bad", "created": 0,
         "gains": {"observer.g_dob_rad_s": 5000.0}}))
    r = _cli("profiles", "show", "bad")
    assert "refused when loaded: observer.g_dob_rad_s" in r.stdout
    r = _cli("profiles", "diff", "k-best", "bad")
    assert "observer.g_dob_rad_s" in r.stdout and "position.rho_Nm" in r.stdout
