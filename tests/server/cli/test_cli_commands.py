"""Every ``sealab`` command beyond sim/sweep run as a real subprocess (the ``sealab`` entry
point of the venv): ``report`` and ``recover`` on real recordings, ``control`` with a
LoopClient attached, and each ``bench`` at its shortest, its JSON figures checked.

Each subprocess writes its stdout/stderr to files in the test's tmp folder (shown when an
assertion fails), runs in a session of its own (whatever it leaves behind is found and
ended), and gets ``SEALAB_RECORDINGS`` in tmp.  The benchmarks are ``slow``; ``bench loop``
and ``bench can --rt`` are ``rt`` too, ``bench panel`` needs chromium (``browser``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC

from control_core.scenario import PRESETS, SimResult, simulate
from hardware import BACKENDS, BackendOption, backend_class
from server.analysis.report import records_from_sim, write_recording_from_sim
from server.cli import main as cli_main
from server.ipc.client import LoopClient
from server.protocol.layout import Mode, WriterState
from server.recording.mcap_io import (
    RECORDS_TOPIC,
    RecordingWriter,
    load_recording,
    read_recording,
)
from server.recording.recorder import RecorderProcess
from server.rt import CPU_LATENCY_DEVICE, default_loop_cpu
from server.testing.waiting import wait_until
from tests.image_checks import axes_boxes, check_figure, read_png, shaded_fraction
from tests.server.loop.test_rt import cyclictest_permitted, fifo_permitted

REPO = Path(__file__).resolve().parents[3]
_EXE = REPO / ".venv" / "bin" / "sealab"
SEALAB = [str(_EXE)] if _EXE.exists() else [sys.executable, "-m", "server.cli"]
SHM = Path("/dev/shm")


# ---------------------------------------------------------------------- running sealab


@dataclass(repr=False)
class Proc:
    """A ``sealab`` subprocess with its output in files; ``str()`` shows both."""

    args: list[str]
    popen: subprocess.Popen
    out_path: Path
    err_path: Path
    started_s: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.returncode

    @property
    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    @property
    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def figures(self) -> dict[str, Any]:
        """The one JSON object a ``--json`` run printed (stdout holds nothing else)."""
        lines = self.stdout.splitlines()
        assert len(lines) == 1, f"stdout is not one JSON line:\n{self}"
        return json.loads(lines[0])

    def __str__(self) -> str:
        return (f"sealab {' '.join(self.args)} (pid {self.pid}) exited {self.popen.poll()} after "
                f"{time.monotonic() - self.started_s:.1f} s\n--- stdout ({self.out_path}) ---\n"
                f"{self.stdout[-6000:]}\n--- stderr ({self.err_path}) ---\n{self.stderr[-6000:]}")

    __repr__ = __str__  # pytest shows an assertion message object by its repr


def _session_pids(sid: int) -> list[int]:
    """Live processes of session ``sid`` (those a subprocess started in its own session left)."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(d))
    return pids


def _end(pids: list[int]) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@contextlib.contextmanager
def started(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> Iterator[Proc]:
    """``sealab ARGS`` running in ``tmp_path`` in a session of its own; on exit it is stopped
    (SIGTERM, then SIGKILL) and anything left in its session is killed."""
    logs = tmp_path / "logs"
    logs.mkdir(exist_ok=True)
    n = sum(1 for _ in logs.glob("*.out"))
    tag = f"{n:02d}-" + "-".join(a for a in args[:2] if a.isalnum())
    out_p, err_p = logs / f"{tag}.out", logs / f"{tag}.err"
    full_env = dict(os.environ, SEALAB_RECORDINGS=str(tmp_path / "recordings"), **(env or {}))
    with open(out_p, "wb") as out, open(err_p, "wb") as err:
        popen = subprocess.Popen([*SEALAB, *args], stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                 cwd=tmp_path, env=full_env, start_new_session=True)
    proc = Proc(list(args), popen, out_p, err_p)
    try:
        yield proc
    finally:
        if popen.poll() is None:
            popen.terminate()
            try:
                popen.wait(timeout=20)
            except subprocess.TimeoutExpired:
                popen.kill()
                popen.wait()
        _end(_session_pids(popen.pid))


def run(tmp_path: Path, *args: str, timeout_s: float = 120.0, env: dict[str, str] | None = None) -> Proc:
    """Run ``sealab ARGS`` to the end (at most ``timeout_s``); assert it left no process behind."""
    with started(tmp_path, *args, env=env) as proc:
        try:
            proc.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"did not finish within {timeout_s} s:\n{proc}") from None
        wait_until(lambda: not _session_pids(proc.pid), timeout_s=10.0, what=f"the processes of {args[:2]} end",
                   describe=lambda: _session_pids(proc.pid))
    return proc


def _segments(prefix: str) -> set[str]:
    return {p.name for p in SHM.glob(prefix + "*")}


def _tmp_dirs(prefix: str) -> set[str]:
    return {p.name for p in Path(tempfile.gettempdir()).glob(prefix + "*")}


@contextlib.contextmanager
def leaves_nothing(*, shm_prefixes: tuple[str, ...] = (), tmp_prefixes: tuple[str, ...] = ()) -> Iterator[None]:
    """Assert that no shared-memory segment or temporary folder with these prefixes appeared
    and stayed (names made by a benchmark; other tests use other prefixes)."""
    shm0 = {p: _segments(p) for p in shm_prefixes}
    tmp0 = {p: _tmp_dirs(p) for p in tmp_prefixes}
    yield
    for p in shm_prefixes:
        left = _segments(p) - shm0[p]
        assert not left, f"segments left in /dev/shm: {sorted(left)}"
    for p in tmp_prefixes:
        left = _tmp_dirs(p) - tmp0[p]
        assert not left, f"temporary folders left: {sorted(left)}"


def _num(fig: dict[str, Any], key: str, lo: float, hi: float, proc: Proc | None = None) -> float:
    """``fig[key]`` is a number (not a bool, not null) in [lo, hi]; return it."""
    v = fig.get(key)
    assert isinstance(v, (int, float)) and not isinstance(v, bool), f"{key} = {v!r}\n{proc or fig}"
    assert lo <= v <= hi, f"{key} = {v} outside [{lo}, {hi}]\n{proc or fig}"
    return float(v)


def _ordered(fig: dict[str, Any], keys: list[str], lo: float, hi: float, proc: Proc | None = None) -> None:
    """Percentiles ``keys`` are numbers in [lo, hi], non-decreasing."""
    vals = [_num(fig, k, lo, hi, proc) for k in keys]
    assert vals == sorted(vals), f"{keys} not ordered: {vals}\n{proc or fig}"


def test_help_lists_every_command(tmp_path: Path) -> None:
    """test that the `sealab` entry point lists every command but the hidden ones (the
    processes the product starts), and an unknown one exits 2"""
    out = run(tmp_path, "--help")
    assert out.returncode == 0, str(out)
    listed = out.stdout.split("{", 1)[1].split("}", 1)[0].split(",")
    assert listed == ["sim", "sweep", "report", "recover", "export", "identify", "tune", "profiles", "bench",
                      "control", "serve", "emulated-device"], str(out)
    assert "_recorder" not in out.stdout and "_replay" not in out.stdout, str(out)
    bad = run(tmp_path, "teleport")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr and "_recorder" not in bad.stderr, str(bad)


def _subparsers(parser: Any) -> Iterator[tuple[str, Any]]:
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                yield from _subparsers(sub)


def test_every_command_has_a_help(tmp_path: Path) -> None:
    """test that the help of every command and hidden command formats (a literal % in a help
    text made `sealab bench --help` raise ValueError), and that `sealab bench --help` (the
    real command) names every benchmark with its description"""
    from server.cli import COMMANDS, HIDDEN, build_parser, hidden_parser
    from server.cli.bench import BENCHMARKS

    parsers = [*_subparsers(build_parser("*")), *((name, hidden_parser(name)) for name in HIDDEN)]
    assert {name for name, _ in parsers} >= set(COMMANDS) | set(HIDDEN), [name for name, _ in parsers]
    for name, parser in parsers:
        assert parser.format_help().strip(), name
    out = run(tmp_path, "bench", "--help")
    assert out.returncode == 0 and out.stderr == "", str(out)
    text = " ".join(out.stdout.split())
    for key, bench in BENCHMARKS.items():
        assert f"{key}: {' '.join(bench.help.split())}" in text, (key, str(out))


# ---------------------------------------------------------------------- report


def _short_fig4c() -> SimResult:
    """fig4c (step at 1 s, random torque) shortened to 6 s, the disturbance moved to 4–5.5 s."""
    scn = PRESETS["fig4c"]
    return simulate(replace(scn, duration_s=6.0, disturbances=(dict(scn.disturbances[0], t0_s=4.0, t1_s=5.5),)))


@pytest.fixture(scope="module")
def fig4c_run() -> SimResult:
    return _short_fig4c()


def _same(got: Any, want: float) -> bool:
    return got is None if math.isnan(want) else got == want


def test_report_json_gives_the_simulated_metrics(tmp_path: Path, fig4c_run: SimResult) -> None:
    """test that `sealab report F --json` of a recording of a simulated step run gives exactly
    the simulator's metrics, the step and window, and the recording's counts"""
    path = write_recording_from_sim(fig4c_run, tmp_path / "fig4c.mcap")
    out = run(tmp_path, "report", str(path), "--json")
    assert out.returncode == 0, str(out)
    rep = out.figures()
    want = fig4c_run.metrics()
    assert set(rep["metrics"]) == set(want), str(out)
    bad = {k: (rep["metrics"][k], w) for k, w in want.items() if not _same(rep["metrics"][k], w)}
    assert not bad, f"metrics differ from the simulator's: {bad}"
    assert rep["metrics"]["rms_error_window"] > 0 and rep["metrics"]["overshoot"] >= 0
    assert (rep["name"], rep["mode"], rep["response"], rep["true_signals"]) == ("fig4c", "position", "q_true_rad", True)
    assert rep["samples"] == rep["recording_samples"] == len(fig4c_run.t) and rep["drops"] == 0
    assert rep["window_s"] == [4.0, 5.5] and rep["step"] == {"t_s": 1.0, "y0": 0.0, "y1": 0.1592}
    assert rep["fs_hz"] == 2000.0 and rep["t0_s"] == 0.0 and rep["warnings"] == []


@pytest.mark.slow
def test_report_text_and_figure(tmp_path: Path, fig4c_run: SimResult) -> None:
    """test that `sealab report F --plot P` prints a summary line and every metric, and draws
    the experiment: four panels, both estimates, the disturbance window shaded at 4–5.5 s"""
    path = write_recording_from_sim(fig4c_run, tmp_path / "rep.mcap", name="step run")
    png = tmp_path / "rep.png"
    out = run(tmp_path, "report", str(path), "--plot", str(png))
    assert out.returncode == 0, str(out)
    lines = out.stdout.splitlines()
    assert lines[0] == f"{path}: fig4c (position, {len(fig4c_run.t)} samples, 0 dropped)", str(out)
    assert lines[-1] == f"figure: {png}"
    shown = {ln.split()[0]: ln.split()[1] for ln in lines[1:-1]}
    want = fig4c_run.metrics()
    assert set(shown) == set(want), str(out)
    for k, w in want.items():
        assert (shown[k] == "-") if math.isnan(w) else float(shown[k]) == pytest.approx(w, rel=1e-3), (k, shown[k], w)
    check_figure(png, panels=[["C0", "k"], ["C3"], ["C2"], ["C4", "C5"]])
    img = read_png(png)
    for box in axes_boxes(img):
        # 1.5 s of the 6 s run: a quarter of the data's 91 % of the axes width
        assert shaded_fraction(box.inner(img)) == pytest.approx(0.25 * 0.91, abs=0.02)


def test_report_refuses_what_is_not_a_finished_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """test that `sealab report` of a crashed recording (the real command), a non-MCAP file or
    a missing file (server.cli.main) exits 2 with a message, pointing a crashed file to
    recover, and prints and draws nothing"""
    recs = records_from_sim(simulate(PRESETS["fig4b"], duration_s=1.0))
    crashed = tmp_path / "crashed.mcap"
    w = RecordingWriter(crashed, clock_offset_ns=0, tick_rate_hz=2000.0)
    w.start({"name": "crashed"})
    w.add_records(recs)
    w.flush(fsync=False)
    w.abort()
    out = run(tmp_path, "report", str(crashed))
    assert out.returncode == 2 and out.stdout == "", str(out)
    assert out.stderr.startswith(f"sealab report: {crashed}: ") and out.stderr.endswith("; try recover()\n"), str(out)
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    for path, needle in ((text, "not a finished MCAP file"), (tmp_path / "missing.mcap", "No such file")):
        assert cli_main(["report", str(path), "--plot", str(tmp_path / "x.png")]) == 2, path
        got = capsys.readouterr()
        assert got.err.startswith("sealab report: ") and needle in got.err and got.out == "", got
    assert not (tmp_path / "x.png").exists()


# ---------------------------------------------------------------------- recover


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


def _torn_recording(path: Path, recs: np.ndarray, config: dict[str, Any]) -> tuple[int, int]:
    """Write ``recs`` as the recorder does (a chunk every 0.25 s) and stop like a crash in the
    middle of writing the last chunk: no summary, no footer, the last chunk cut in half.
    Returns (records in the intact chunks, file size)."""
    w = RecordingWriter(path, clock_offset_ns=1_700_000_000_000_000_000, tick_rate_hz=2000.0)
    w.start({"name": "torn", "tick_rate_hz": 2000.0}, {"plant": {"k": 200.0}}, config)
    ends = []
    for i in range(0, len(recs), 500):
        w.add_records(recs[i:i + 500])
        w.flush(fsync=False)
        ends.append((min(i + 500, len(recs)), w.bytes_written))
    w.abort()
    (kept, intact_end), (_, last_end) = ends[-2], ends[-1]
    size = (intact_end + last_end) // 2
    with open(path, "r+b") as f:
        f.truncate(size)
    return kept, size


@pytest.mark.slow
def test_recover_turns_a_torn_recording_into_a_valid_file(tmp_path: Path) -> None:
    """test that `sealab recover F --json` of a recording cut off mid-chunk writes
    F.recovered.mcap, an indexed MCAP file the mcap reader opens, holding every sample of the
    intact chunks exactly, the metadata and the config, which `sealab report` then reads"""
    result = simulate(PRESETS["fig4b"], duration_s=3.0)
    recs = records_from_sim(result)
    config = dict(result.scenario.to_dict(), t0_s=0.0)
    path = tmp_path / "torn.mcap"
    kept, size = _torn_recording(path, recs, config)
    assert 0 < kept < len(recs) and path.read_bytes()[-8:] != MCAP0_MAGIC
    out = run(tmp_path, "recover", str(path), "--json")
    assert out.returncode == 0, str(out)
    info = out.figures()
    fixed = tmp_path / "torn.recovered.mcap"
    assert info["path"] == str(fixed) and not info["complete"], info
    assert (info["samples"], info["drops"], info["first_seq"], info["last_seq"]) == (kept, 0, 0, kept - 1), info
    assert info["bytes_in"] == size and 0 < info["bytes_read"] < size
    assert info["duration_s"] == pytest.approx((kept - 1) / 2000.0)
    # the real mcap reader: an indexed file with a summary, every sample a message on /sealab/records
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics is not None
        assert summary.statistics.message_count == info["messages"] > 0
        counts = sum(1 for _ in reader.iter_messages(topics=[RECORDS_TOPIC]))
    assert counts == kept
    records, _events, metadata = read_recording(fixed)
    assert records.dtype == recs.dtype
    for n in recs.dtype.names:  # bit for bit (NaN where NaN)
        assert _bits(records[n]) == _bits(recs[:kept][n]), n
    s = metadata["sealab.summary"]
    assert (s["recovered"], s["clean_stop"], s["samples"]) == ("true", "false", str(kept))
    assert metadata["sealab.recording"]["name"] == "torn"
    assert json.loads(metadata["sealab.parameters"]["plant.k"]) == 200.0
    assert load_recording(fixed).config == config
    rep = run(tmp_path, "report", str(fixed), "--json")
    assert rep.returncode == 0, str(rep)
    assert rep.figures()["samples"] == kept and rep.figures()["mode"] == "position"
    # text form, an explicit output path
    again = run(tmp_path, "recover", str(path), "-o", str(tmp_path / "other.mcap"))
    assert again.returncode == 0, str(again)
    assert again.stdout.strip() == f"recovered {kept} samples into {tmp_path / 'other.mcap'}"
    assert read_recording(tmp_path / "other.mcap")[0].size == kept


def test_recover_refuses_a_file_that_is_not_mcap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """test that `sealab recover` of a file without an MCAP header (the real command), or of
    no file (server.cli.main), exits 2 with a message and writes nothing"""
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 1000)
    out = run(tmp_path, "recover", str(junk))
    assert out.returncode == 2 and out.stdout == "", str(out)
    assert out.stderr.startswith(f"sealab recover: {junk}: no MCAP header could be read"), str(out)
    assert cli_main(["recover", str(tmp_path / "none.mcap")]) == 2
    got = capsys.readouterr()
    assert got.err.startswith("sealab recover: ") and "No such file" in got.err and got.out == "", got
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["junk.mcap"]


# ---------------------------------------------------------------------- control


def _shm_name() -> str:
    return f"sealab-test-cli-{uuid.uuid4().hex[:8]}"


def _attach(proc: Proc, name: str, timeout_s: float = 30.0) -> LoopClient:
    """A LoopClient on ``sealab control``'s segment once its loop runs; on timeout the
    process's output says why (an exit at start-up ends the wait at once)."""
    def ready() -> LoopClient | None:
        if proc.popen.poll() is not None:
            raise AssertionError(f"sealab control exited before its loop ran:\n{proc}")
        try:
            return LoopClient.attach(name, timeout_s=0.2)
        except TimeoutError:
            return None

    deadline = time.monotonic() + timeout_s
    while (client := ready()) is None:
        assert time.monotonic() < deadline, f"no loop on {name!r} after {timeout_s} s:\n{proc}"
    return client


def test_control_runs_a_loop_a_client_commands_and_stops_on_sigterm(tmp_path: Path) -> None:
    """test that `sealab control --shm N --rate 1000 --no-rt` creates segment N at 1 kHz, a
    LoopClient attaches and its preset is applied, and SIGTERM stops it cleanly: exit 0,
    writer state STOPPED, the segment removed"""
    name = _shm_name()
    with started(tmp_path, "control", "--shm", name, "--rate", "1000", "--no-rt") as proc:
        client = _attach(proc, name)
        try:
            seg = client.seg
            assert seg.writer_pid == proc.pid and seg.tick_rate_hz == 1000.0, str(proc)
            n0 = seg.write_count
            wait_until(lambda: seg.write_count - n0 >= 500, timeout_s=20, what="500 ticks",
                       describe=lambda: (seg.write_count, str(proc)))
            win = client.window(200)
            assert np.all(np.diff(win["seq"].astype(np.int64)) == 1)
            assert np.allclose(np.diff(win["t_s"]), 1e-3)  # one tick of 1 kHz per record
            v = client.command({"op": "preset", "name": "fig4b"}, timeout_s=10)
            wait_until(lambda: client.records_since_version(v).size >= 100, timeout_s=20,
                       what="records of the preset", describe=lambda: str(proc))
            recs = client.records_since_version(v)
            assert set(recs["mode"].tolist()) == {Mode.POSITION}
            assert np.isfinite(recs["q_rad"]).all() and np.abs(recs["q_rad"]).max() < 3.0
            assert f"sim backend at 1000 Hz, shared memory {name!r}, pid {proc.pid}" in proc.stderr, str(proc)
            for refused in ("SCHED_FIFO", "mlockall", "pinning", CPU_LATENCY_DEVICE):  # --no-rt: nothing asked
                assert refused not in proc.stderr, str(proc)
            proc.popen.send_signal(signal.SIGTERM)
            assert proc.popen.wait(timeout=20) == 0, str(proc)
            assert seg.state == WriterState.STOPPED and not client.alive()
        finally:
            client.close()
        assert not (SHM / name).exists(), f"segment {name} left behind\n{proc}"


@pytest.mark.slow
def test_control_stops_after_its_duration_and_refuses_bad_options(tmp_path: Path) -> None:
    """test that `sealab control --duration 1` exits 0 by itself and removes its segment, and
    that a bad --cpu-latency-us is refused before anything starts"""
    name = _shm_name()
    out = run(tmp_path, "control", "--shm", name, "--no-rt", "--duration", "1", timeout_s=60)
    assert out.returncode == 0, str(out)
    assert f"shared memory {name!r}" in out.stderr and not (SHM / name).exists(), str(out)
    bad = run(tmp_path, "control", "--shm", name, "--cpu-latency-us", "fast", timeout_s=60)
    assert bad.returncode == 2 and "argument --cpu-latency-us: must be an integer >= 0 or 'off'" in bad.stderr, str(bad)
    assert f"shared memory {name!r}" not in bad.stderr and not (SHM / name).exists(), str(bad)


def _imported(stderr: str) -> set[str]:
    """Top-level packages a process imported, from its ``-X importtime`` lines."""
    return {line.rsplit("|", 1)[1].strip().split(".")[0] for line in stderr.splitlines()
            if line.startswith("import time:") and line.count("|") == 2}


def test_control_imports_only_the_backend_it_runs(tmp_path: Path) -> None:
    """test that `sealab control --backend sim` (the real command, run to its end) imports
    neither python-can, cantools nor moteus: only the named backend's flags are declared
    (0.2 s of every start); and that with `--backend can-emulated` the check sees them"""
    heavy = {"can", "cantools", "moteus"}
    env = {"PYTHONPROFILEIMPORTTIME": "1"}  # = python -X importtime
    for backend, imports in (("sim", set()), ("can-emulated", {"can", "cantools"})):
        out = run(tmp_path, "control", "--shm", _shm_name(), "--no-rt", "--backend", backend, "--duration", "0.2",
                  env=env, timeout_s=60)
        assert out.returncode == 0 and f"{backend} backend at 2000 Hz" in out.stderr, str(out)
        assert "import time:" in out.stderr and heavy & _imported(out.stderr) == imports, \
            (backend, sorted(heavy & _imported(out.stderr)))


# ---------------------------------------------------------------------- backend options, --shm


def _declared_options() -> dict[str, tuple[BackendOption, ...]]:
    return {name: backend_class(name).options for name in BACKENDS}


@pytest.mark.parametrize("command", ["control", "serve"])
def test_every_backend_option_is_in_the_help(tmp_path: Path, command: str) -> None:
    """test that `sealab control --help` and `sealab serve --help` (the real command) show
    --backend with every registered backend and every option each backend declares, with its
    help text, in a group naming the backends that take it"""
    out = run(tmp_path, command, "--help")
    assert out.returncode == 0, str(out)
    text = " ".join(out.stdout.split())  # argparse wraps the help lines
    assert "--backend {" + ",".join(BACKENDS) + "}" in text, str(out)
    for name, options in _declared_options().items():
        assert options, name
        for opt in options:
            assert opt.flag in text and " ".join(opt.help.split())[:40] in text, (name, opt.flag, str(out))
            owners = [b for b, opts in _declared_options().items() if any(o.flag == opt.flag for o in opts)]
            assert f"options of the {' and '.join(owners)} backend" in text, (opt.flag, owners)


def _loop_status(name: str, proc: Proc) -> dict[str, Any]:
    with _attach(proc, name) as client:
        return wait_until(lambda: (st := client.seg.read_status()) and st.get("sim") is not None and st,
                          timeout_s=20, what="the loop's status", describe=lambda: str(proc))


def test_backend_options_reach_the_backend_constructor(tmp_path: Path) -> None:
    """test that the options of the sim and the can-emulated backends given to `sealab control`
    (the real command) build the backend: the environment, the initial angle, the device's
    node id and bit rate are those asked for"""
    name = _shm_name()
    env = {"type": "wall", "q_wall_rad": 0.5, "stiffness_Nm_rad": 1000.0}
    with started(tmp_path, "control", "--shm", name, "--no-rt", "--backend", "sim", "--sim-q0-rad", "0.3",
                 "--sim-environment", json.dumps(env)) as proc:
        st = _loop_status(name, proc)
        assert st["backend"] == "sim" and st["sim"]["environment"]["type"] == "wall", st
        assert (st["sim"]["environment"]["q_wall_rad"], st["sim"]["environment"]["stiffness_Nm_rad"]) == (0.5, 1000.0)
        with _attach(proc, name) as client:
            assert client.window(1)["q_true_rad"][0] == pytest.approx(0.3, abs=0.1), str(proc)  # sagging from 0.3
    name = _shm_name()
    with started(tmp_path, "control", "--shm", name, "--no-rt", "--backend", "can-emulated", "--can-node-id", "3",
                 "--bitrate", "500000", "--can-emulated-latch", "receive", "--no-can-emulated-timing",
                 "--backend-options", json.dumps({"q0_rad": -0.2, "max_missed": 60})) as proc:
        st = _loop_status(name, proc)
        assert st["backend"] == "can-emulated", st
        assert (st["sim"]["device"]["node_id"], st["sim"]["device"]["bitrate"]) == (3, 500000), st
        with _attach(proc, name) as client:
            assert client.window(1)["q_true_rad"][0] == pytest.approx(-0.2, abs=0.1), str(proc)
        assert "can-emulated backend at 2000 Hz" in proc.stderr, str(proc)
    assert not (SHM / name).exists()


@pytest.mark.slow
def test_backend_options_given_to_serve_reach_its_control_process(tmp_path: Path) -> None:
    """test that `sealab serve --backend can-emulated --can-node-id 4 --sim-q0-rad 0.25` (the
    real command) starts its control process with those options"""
    from server.ipc.shm import StateSegment
    from tests.serve_helpers import serve

    with serve("--no-viser", "--backend", "can-emulated", "--can-node-id", "4", "--sim-q0-rad", "0.25",
               recordings=str(tmp_path)) as (_proc, api, shm, _port):
        assert api.get("/api/status").json()["backend"] == "can-emulated"
        seg = StateSegment.attach(shm)
        try:
            st = wait_until(lambda: (s := seg.read_status()) and s.get("sim") and s, timeout_s=20,
                            what="the loop's status")
            assert st["sim"]["device"]["node_id"] == 4, st
            # the link starts at q0 (the oldest records: it swings under its weight after)
            got = seg.since(-1, max_records=10)  # the oldest records (the ring still holds seq 0)
            recs = got.records
            assert got.lost == 0 and recs["seq"][0] == 0, recs[:3]
            assert recs["q_true_rad"][0] == pytest.approx(0.25, abs=0.01), recs[:3]
        finally:
            seg.close()


def _procs_naming(text: str) -> list[str]:
    """Command lines of live processes that contain ``text``."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit() and int(d) != os.getpid():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmd:
                out.append(cmd)
    return out


BAD_BACKEND_OPTIONS = [
    (["--backend", "can", "--can-node-id", "99"], "argument --can-node-id: node_id must be an integer in 1..15"),
    (["--backend", "can", "--bitrate", "fast"], "argument --bitrate: invalid int value 'fast'"),
    (["--backend", "can-emulated", "--can-emulated-latch", "sometimes"],
     "argument --can-emulated-latch: must be one of end, receive, got 'sometimes'"),
    (["--backend", "sim", "--can-channel", "can0"],
     "argument --can-channel: an option of the can and can-emulated and moteus and moteus-emulated-inprocess and "
     "odrive and odrive-emulated-inprocess backends, not of --backend sim"),
    (["--sim-environment", '{"type": "moon"}'], "argument --sim-environment: unknown environment type 'moon'"),
    (["--sim-q0-rad", "nan"], "argument --sim-q0-rad: must be finite"),
    (["--backend-options", '{"gain": 1}'], "argument --backend-options: the sim backend has no option 'gain'"),
    (["--backend-options", "[1]"], "argument --backend-options: a JSON object is needed"),
    (["--backend", "can-emulated", "--backend-options", '{"node_id": "x"}'],
     "argument --can-node-id: invalid int value 'x'"),
    (["--backend", "warp"], "argument --backend: invalid choice: 'warp'"),
]


@pytest.mark.parametrize("command", ["control", "serve"])
def test_a_bad_backend_option_is_refused_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                    command: str) -> None:
    """test that `sealab control` / `sealab serve` refuse an unknown or bad backend option
    (one case through the real command, every case through server.cli.main) with exit
    status 2 and a message naming the option, and start nothing: no segment, no process"""
    name = _shm_name()
    first, needle = BAD_BACKEND_OPTIONS[0]
    out = run(tmp_path, command, "--shm", name, *first, timeout_s=60)
    assert out.returncode == 2 and f"sealab {command}: error: {needle}" in out.stderr and out.stdout == "", str(out)
    for args, needle in BAD_BACKEND_OPTIONS:
        with pytest.raises(SystemExit) as exited:
            cli_main([command, "--shm", name, "--no-rt" if command == "control" else "--no-viser", *args])
        err = capsys.readouterr().err
        assert exited.value.code == 2 and needle in err, (args, err)
    assert not (SHM / name).exists() and not _procs_naming(name), _procs_naming(name)


def test_sealab_shm_is_honoured_by_every_command_taking_shm(monkeypatch: pytest.MonkeyPatch) -> None:
    """test that every command with a --shm option (public or hidden, found from the parsers)
    defaults it to $SEALAB_SHM, and to 'sealab' without it"""
    from server.cli import COMMANDS, HIDDEN, build_parser, hidden_parser

    required = {"_recorder": ["--out", "x.mcap"], "_replay": ["--records", "x.npy"], "report": ["f"],
                "recover": ["f"], "export": ["f", "--format", "csv"], "bench": ["core"], "sweep": ["fig4b"],
                "emulated-device": ["--channel", "c"]}

    def parse(command: str) -> Any:
        if command in HIDDEN:
            return hidden_parser(command).parse_args(required.get(command, []))
        return build_parser(command).parse_args([command, *required.get(command, [])])

    taking = set()
    for env in ("sealab-test-env-shm", None):
        if env is None:
            monkeypatch.delenv("SEALAB_SHM", raising=False)
        else:
            monkeypatch.setenv("SEALAB_SHM", env)
        for command in (*COMMANDS, *HIDDEN):
            args = parse(command)
            if hasattr(args, "shm"):
                taking.add(command)
                assert args.shm == (env or "sealab"), (command, args.shm)
    assert taking == {"control", "serve", "_recorder", "_replay"}


def test_sealab_shm_names_the_control_process_segment(tmp_path: Path) -> None:
    """test that `sealab control` without --shm (the real command) runs on the segment named
    by $SEALAB_SHM"""
    name = _shm_name()
    with started(tmp_path, "control", "--no-rt", env={"SEALAB_SHM": name}) as proc:
        with _attach(proc, name) as client:
            assert client.seg.writer_pid == proc.pid, str(proc)
            assert f"shared memory {name!r}" in proc.stderr, str(proc)
    assert not (SHM / name).exists()


@pytest.mark.rt
def test_control_takes_the_real_time_settings_it_is_permitted(tmp_path: Path) -> None:
    """test that `sealab control` (real-time by default) runs SCHED_FIFO 80 on the last CPU
    where this environment permits it (no warning), and warns for each refusal otherwise"""
    name = _shm_name()
    cpu = default_loop_cpu()
    with started(tmp_path, "control", "--shm", name) as proc:
        with _attach(proc, name) as client:
            assert client.alive(1.0), str(proc)
            policy, prio = os.sched_getscheduler(proc.pid), os.sched_getparam(proc.pid).sched_priority
            affinity = os.sched_getaffinity(proc.pid)
            if fifo_permitted(80):
                assert (policy, prio) == (os.SCHED_FIFO, 80), str(proc)
            else:
                assert policy == os.SCHED_OTHER and "SCHED_FIFO priority 80 not permitted" in proc.stderr, str(proc)
            assert affinity == {cpu}, str(proc)
            latency_warned = CPU_LATENCY_DEVICE in proc.stderr
            assert latency_warned == (not os.access(CPU_LATENCY_DEVICE, os.W_OK)), str(proc)
            proc.popen.send_signal(signal.SIGTERM)
            assert proc.popen.wait(timeout=20) == 0, str(proc)
    assert not (SHM / name).exists(), str(proc)


@pytest.mark.slow
def test_recover_of_a_recording_killed_during_a_live_run(tmp_path: Path) -> None:
    """test that a recording of `sealab control` whose recorder was SIGKILLed is recovered by
    `sealab recover` into contiguous records identical to those the loop wrote in its ring"""
    name = _shm_name()
    crash = tmp_path / "live.mcap"
    with started(tmp_path, "control", "--shm", name, "--no-rt") as proc:
        with _attach(proc, name) as client:
            client.command({"op": "preset", "name": "fig4b"}, timeout_s=10)
            rp = RecorderProcess(name, crash, name="live")
            try:
                rp.start(timeout_s=30)
                seen = wait_until(lambda: (st := rp.status())["samples"] >= 3000 and st, timeout_s=60,
                                  what="1.5 s recorded", describe=lambda: (rp.status(), str(proc)))
                # a flush after that status wrote every record it counted (see test_recorder)
                wait_until(lambda: rp.status()["bytes"] > seen["bytes"], timeout_s=30, what="the next flush",
                           describe=rp.status)
            finally:
                rp.kill()
            written = client.seg.write_count
            ring = client.window(min(written, client.seg.capacity - 1))
            out = run(tmp_path, "recover", str(crash), "--json")
            assert out.returncode == 0, str(out)
            info = out.figures()
            records = read_recording(info["path"])[0]
    seq = records["seq"].astype(np.int64)
    assert info["samples"] == len(records) >= 2500 and not info["complete"], info
    assert np.array_equal(seq, np.arange(seq[0], seq[0] + len(seq))), "recovered records not contiguous"
    assert seq[0] == seen["first_seq"] and seen["last_seq"] <= seq[-1] < written, (seen, seq[-1], written)
    at = np.searchsorted(ring["seq"], records["seq"])
    assert np.array_equal(ring["seq"][at], records["seq"])
    for n in records.dtype.names:
        assert _bits(ring[at][n]) == _bits(records[n]), n


# ---------------------------------------------------------------------- bench


def _bench(tmp_path: Path, *args: str, timeout_s: float = 300.0) -> tuple[dict[str, Any], Proc]:
    out = run(tmp_path, "bench", *args, "--json", timeout_s=timeout_s)
    assert out.returncode == 0, str(out)
    return out.figures(), out


TIMING_KEYS = ["ticks", "lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us",
               "missed_deadlines", "missed_per_1e5_ticks", "compute_p50_us", "compute_p99_us"]


def _check_timing(fig: dict[str, Any], proc: Proc, seconds: float, prefix: str = "") -> None:
    """The loop timing figures of server.bench.loop.timing_figures over ≈ ``seconds`` at 2 kHz."""
    g = {k[len(prefix):]: v for k, v in fig.items() if k.startswith(prefix)}
    assert set(TIMING_KEYS) <= set(g), str(proc)
    ticks = _num(g, "ticks", 0.3 * 2000 * seconds, 1.3 * 2000 * seconds, proc)
    _ordered(g, ["lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us"], 0, 5e6, proc)
    missed = _num(g, "missed_deadlines", 0, ticks, proc)
    assert g["missed_per_1e5_ticks"] == pytest.approx(missed / ticks * 1e5), str(proc)
    assert (missed > 0) == (g["lateness_max_us"] > 250.0), str(proc)  # missed: more than half a period late
    _ordered(g, ["compute_p50_us", "compute_p99_us"], 1.0, 50_000, proc)


@pytest.mark.slow
def test_bench_core(tmp_path: Path) -> None:
    """test that `sealab bench core --quick` prints the tick timing of three presets and the
    speed of a 20 s preset, consistent with each other"""
    fig, proc = _bench(tmp_path, "core", "--quick")
    ticks = [f"tick_{p}_{q}_us" for p in ("fig4b", "fig5c", "fig6a") for q in ("median", "p99")]
    assert set(fig) == {*ticks, "preset_fig4b_20s_wall_s", "preset_speed_x_realtime"}, str(proc)  # --quick: no sweep
    for p in ("fig4b", "fig5c", "fig6a"):
        _ordered(fig, [f"tick_{p}_median_us", f"tick_{p}_p99_us"], 0.5, 10_000, proc)
    wall = _num(fig, "preset_fig4b_20s_wall_s", 0.05, 60, proc)
    assert fig["preset_speed_x_realtime"] == pytest.approx(20.0 / wall), str(proc)


def test_bench_refuses_an_option_its_benchmark_does_not_take(capsys: pytest.CaptureFixture[str]) -> None:
    """test that `sealab bench` refuses an unknown benchmark, and an option the chosen benchmark
    does not take, with exit status 2 naming the option and the ones it takes (nothing runs)"""
    cases = ((["bench", "core", "--rt"], "argument --rt: not an option of bench core (its options: --quick)"),
             (["bench", "shm", "--clients", "3"], "argument --clients: not an option of bench shm"),
             (["bench", "teleport"], "argument WHAT: invalid choice: 'teleport'"))
    for args, needle in cases:
        with pytest.raises(SystemExit) as exited:
            cli_main(args)
        err = capsys.readouterr().err
        assert exited.value.code == 2 and needle in err, (args, err)


@pytest.mark.slow
def test_bench_shm(tmp_path: Path) -> None:
    """test that `sealab bench shm --seconds 1` measures the record write, the window read
    by another process and the command round trip, and leaves no segment"""
    with leaves_nothing(shm_prefixes=("sealab-bshm-",)):
        fig, proc = _bench(tmp_path, "shm", "--seconds", "1")
    assert set(fig) == {"commit_us", "record_write_us", "window1000_p50_us", "window1000_p99_us",
                        "window1000_max_us", "wait_applied_after_ack_p50_us", "wait_applied_after_ack_p99_us",
                        "send_to_applied_p50_us"}, str(proc)
    assert 0 < fig["commit_us"] < fig["record_write_us"] < 1000, str(proc)  # filling every field costs more
    _ordered(fig, ["window1000_p50_us", "window1000_p99_us", "window1000_max_us"], 0.1, 1e6, proc)
    _num(fig, "wait_applied_after_ack_p50_us", 0, 1e6, proc)
    _num(fig, "send_to_applied_p50_us", fig["wait_applied_after_ack_p50_us"], 1e6, proc)
    assert "fill" in proc.stderr and "window(1000) read" in proc.stderr, str(proc)


@pytest.mark.slow
def test_bench_waiter(tmp_path: Path) -> None:
    """test that `sealab bench waiter --seconds 0.5 --period-us 1000` runs the periodic waiter
    for 500 ticks and reports its lateness percentiles"""
    fig, proc = _bench(tmp_path, "waiter", "--seconds", "0.5", "--period-us", "1000", "--spin-us", "50")
    assert (fig["seconds"], fig["period_us"], fig["spin_us"], fig["ticks"]) == (0.5, 1000.0, 50.0, 500.0), str(proc)
    _ordered(fig, ["p50_us", "p99_us", "p999_us", "max_us"], 0, 5e6, proc)
    _num(fig, "missed", 0, 500, proc)
    assert fig["warnings"] == 0, str(proc)  # no --priority or --cpu: nothing asked


@pytest.mark.slow
@pytest.mark.rt
def test_bench_start(tmp_path: Path) -> None:
    """test that `sealab bench start --quick` starts and stops a second control process twice
    beside a running one, reports the running loop's worst lateness meanwhile and with
    neither, says each round on stderr and leaves no segment"""
    with leaves_nothing(shm_prefixes=("sealab-bstart-",)):
        fig, proc = _bench(tmp_path, "start", "--quick")
    assert set(fig) == {"starts", "lateness_max_start_ms_median", "lateness_max_start_ms_max",
                        "lateness_max_stop_ms_median", "lateness_max_stop_ms_max", "lateness_max_quiet_ms_median",
                        "lateness_max_quiet_ms_max"}, str(proc)
    assert fig["starts"] == 2, str(proc)
    for what in ("start", "stop", "quiet"):
        # a loop's worst wake-up is late by more than nothing and (2 kHz, ring of 32 s) far below 32 s
        _ordered(fig, [f"lateness_max_{what}_ms_median", f"lateness_max_{what}_ms_max"], 1e-6, 32e3, proc)
    assert proc.stderr.count("while the second started") == 2, str(proc)


@pytest.mark.slow
@pytest.mark.rt
def test_bench_loop(tmp_path: Path) -> None:
    """test that `sealab bench loop --seconds 1` measures the control process (lateness,
    compute, command and read latencies) and, where cyclictest may run, the machine's own"""
    with leaves_nothing(shm_prefixes=("sealab-bloop-",)):
        fig, proc = _bench(tmp_path, "loop", "--seconds", "1")
    _num(fig, "seconds", 1.0, 30.0, proc)
    _check_timing(fig, proc, fig["seconds"])
    _num(fig, "loop_cpu_percent", 1.0, 110.0, proc)
    _num(fig, "command_applied_ticks_p99", 1, 400, proc)  # a command lands on the next tick or so
    _num(fig, "wait_applied_ms_p99", 0.0, 1000.0, proc)  # the command timeout is 1 s
    _num(fig, "read_latest_1000_ms_p99", 0.0, 100.0, proc)
    _num(fig, "commands_sent", 5, 21, proc)  # 2 s (as long as phase 1, at least 2 s), one every 100 ms at most
    ct = ["cyclictest_p50_us", "cyclictest_p99_us", "cyclictest_p999_us", "cyclictest_max_us"]
    if shutil.which("cyclictest") and cyclictest_permitted():
        _ordered(fig, ct, 0, 5e6, proc)
        _num(fig, "cyclictest_missed", 0, 4000, proc)
        assert fig["ratio_p99_loop_over_cyclictest"] == pytest.approx(
            fig["lateness_p99_us"] / max(fig["cyclictest_p99_us"], 1e-9)), proc
        assert "cyclictest" not in fig
    else:
        assert fig["cyclictest"].startswith("not run: ") and not set(ct) & set(fig), str(proc)


@pytest.mark.slow
def test_bench_recorder(tmp_path: Path) -> None:
    """test that `sealab bench recorder --seconds 1` prints the recording figures — size per
    sample, drain rate, loss at kill -9 — says its steps on stderr and removes its files"""
    with leaves_nothing(shm_prefixes=("sealab-brec-",), tmp_prefixes=("sealab-bench-rec-",)):
        fig, proc = _bench(tmp_path, "recorder", "--seconds", "1")
    assert set(fig) == {"live_samples", "live_drops", "bytes_per_sample", "live_max_lag_records",
                        "live_recorder_cpu_percent", "live_mismatched_samples", "records_channel_bytes_per_sample",
                        "drain_samples_per_s", "backlog_bytes_per_sample", "kill9_loss_s_max"}, proc
    _num(fig, "live_samples", 1000, 20_000, proc)  # ≈ 1 s at 2 kHz
    assert fig["live_drops"] == 0, str(proc)  # the ring holds 32 s: nothing can be lost in 1 s
    total = _num(fig, "bytes_per_sample", 20, 1000, proc)
    # below the total: the transform and event channels cost
    assert 20 < _num(fig, "records_channel_bytes_per_sample", 1, 1000, proc) < total, str(proc)
    assert fig["live_mismatched_samples"] == 0, str(proc)  # every sample as the writer committed it
    _num(fig, "live_recorder_cpu_percent", 0.0, 400.0, proc)
    _num(fig, "live_max_lag_records", 0, 20_000, proc)
    _num(fig, "drain_samples_per_s", 1000, 1e8, proc)
    _num(fig, "backlog_bytes_per_sample", 20, 1000, proc)
    _num(fig, "kill9_loss_s_max", 0.0, 5.0, proc)
    for step in ("live 2 kHz recording", "drain of a 65535-record backlog", "kill -9 loss"):
        assert step in proc.stderr, str(proc)


@pytest.mark.slow
def test_bench_export(tmp_path: Path) -> None:
    """test that `sealab bench export --seconds 2` writes a 4000-sample recording, exports it
    to Parquet and CSV in processes of their own, prints time, size and peak memory of each,
    says its steps on stderr and removes its files"""
    with leaves_nothing(tmp_prefixes=("sealab-bench-export-",)):
        fig, proc = _bench(tmp_path, "export", "--seconds", "2")
    assert _num(fig, "samples", 4000, 4000, proc) == 4000
    for fmt in ("parquet", "csv"):
        _num(fig, f"{fmt}_s", 0.0, 120.0, proc)
        _num(fig, f"{fmt}_mb", 0.01, 100.0, proc)
        _num(fig, f"{fmt}_peak_rss_mb", 10.0, 4000.0, proc)
        assert f"export to {fmt}" in proc.stderr, str(proc)
    assert fig["csv_mb"] > fig["parquet_mb"], str(proc)  # text is larger than compressed columns
    assert "recording of 2 s: 4000 samples" in proc.stderr, str(proc)


@pytest.mark.slow
@pytest.mark.parametrize("realtime", [pytest.param(False, id="plain"),
                                      pytest.param(True, id="rt", marks=pytest.mark.rt)])
def test_bench_can(tmp_path: Path, realtime: bool) -> None:
    """test that `sealab bench can --seconds 1 [--rt]` runs 2000 ticks on the emulated bus, the
    device in its own process, the simulator, the emulated moteus (2 kHz) and ODrive (1.6 kHz)
    each in a process of its own, with bus loads, costs and targets consistent"""
    fig, proc = _bench(tmp_path, "can", "--seconds", "1", *(["--rt"] if realtime else []))
    assert ((fig["seconds"], fig["tick_rate_hz"], fig["bitrate_bit_s"], fig["sim_seconds"])
            == (1.0, 2000.0, 1_000_000, 1.0))
    assert fig["can_ticks"] == fig["tcp_ticks"] == 2000, str(proc)
    for p in ("can", "tcp"):
        _num(fig, f"{p}_missed_feedback", 0, 2000, proc)
        _num(fig, f"{p}_max_consecutive_missed", 0, fig[f"{p}_missed_feedback"], proc)
        _ordered(fig, [f"{p}_rw_p50_us", f"{p}_rw_p99_us"], 1.0, 1e6, proc)
        _num(fig, f"{p}_bus_load_pct", 10, 100, proc)  # 2 frames each way per tick at 1 Mbit/s: ≈ 45 %
        _num(fig, f"{p}_overruns", 0, 2000, proc)
    assert fig["can_bus_load_nominal_pct"] < fig["can_bus_load_pct"], str(proc)  # stuff bits count
    _ordered(fig, ["device_reply_p50_us", "device_reply_p99_us", "device_reply_max_us"], 0, 1e6, proc)
    _ordered(fig, ["sim_rw_p50_us", "sim_rw_p99_us"], 0.5, 1e6, proc)
    _num(fig, "device_bus_load_pct", 10, 100, proc)
    # per tick, compute (read → write done) includes read + write: so do its percentiles
    _num(fig, "sim_compute_p99_us", fig["sim_rw_p99_us"], 1e6, proc)
    _num(fig, "can_compute_p99_us", fig["can_rw_p99_us"], 1e6, proc)
    assert fig["can_added_rw_p99_us"] == pytest.approx(fig["can_rw_p99_us"] - fig["sim_rw_p99_us"])
    assert fig["tcp_added_rw_p99_us"] == pytest.approx(fig["tcp_rw_p99_us"] - fig["sim_rw_p99_us"])
    assert fig["target_no_missed_frames"] == (fig["can_missed_feedback"] == 0 or fig["tcp_missed_feedback"] == 0)
    assert fig["target_added_p99_le_100us"] == (min(fig["can_added_rw_p99_us"], fig["tcp_added_rw_p99_us"]) <= 100)
    faults, reasons = fig["can_faults_resumed"], fig["can_fault_reasons"]
    assert len(reasons) <= faults and (faults == 0) == (reasons == []), str(proc)
    # the emulated moteus at 2 kHz and ODrive at the highest whole 100 Hz its 1 Mbit/s bus allows
    assert fig["odrive_max_tick_rate_hz"] == pytest.approx(0.8e6 / 475) and fig["odrive_bus_load_at_2khz_pct"] == 95
    # answers per tick: moteus one reply; the ODrive the encoder estimates of the motor's node
    # and of the load encoder's node
    for d, rate, answers in (("moteus", 2000.0, 1), ("odrive", 1600.0, 2)):
        assert (fig[f"{d}_tick_rate_hz"], fig[f"{d}_ticks"]) == (rate, rate), str(proc)
        assert fig[f"{d}_process"] is True, str(proc)  # the driver in its own process, as `serve` runs it
        _num(fig, f"{d}_missed_feedback", 0, rate, proc)
        # at most every answer late (as under coverage on a busy machine), and the few of the
        # start-up handshake
        _num(fig, f"{d}_device_late_answers", 0, answers * rate + 10, proc)
        _ordered(fig, [f"{d}_rw_p50_us", f"{d}_rw_p99_us"], 1.0, 1e6, proc)
        _num(fig, f"{d}_bus_load_pct", 10, 100, proc)  # moteus ≈ 43 %, ODrive ≈ 77 %
        assert fig[f"{d}_bus_load_nominal_pct"] < fig[f"{d}_bus_load_pct"], str(proc)
        assert fig[f"{d}_added_rw_p99_us"] == pytest.approx(fig[f"{d}_rw_p99_us"] - fig["sim_rw_p99_us"])
        _ordered(fig, [f"{d}_device_reply_p50_us", f"{d}_device_reply_p99_us"], 50, 1e6, proc)  # frame times
    if realtime:  # what configure_realtime refused: nothing where FIFO and the latency limit are permitted
        want = (not fifo_permitted(80)) + (not os.access(CPU_LATENCY_DEVICE, os.W_OK))
        assert isinstance(fig["rt_warnings"], list) and len(fig["rt_warnings"]) == want, str(proc)
    else:
        assert "rt_warnings" not in fig


@pytest.mark.slow
def test_bench_load(tmp_path: Path) -> None:
    """test that `sealab bench load --seconds 1 --clients 2 --rps 5` runs the whole system —
    a recording without drops, two streams, REST answered — and prints loop, CPU and memory"""
    with leaves_nothing(shm_prefixes=("sealab-load-",), tmp_prefixes=("sealab-load-",)):
        fig, proc = _bench(tmp_path, "load", "--seconds", "1", "--clients", "2", "--rps", "5")
    assert (fig["seconds"], fig["clients"], fig["rps_target"]) == (1.0, 2, 5.0), str(proc)
    _check_timing(fig, proc, 1.0)
    _num(fig, "recording_samples", 500, 20_000, proc)
    assert fig["recording_drops"] == 0, str(proc)
    _num(fig, "stream_frames_per_client_per_s", 1, 61, proc)  # streams at 30 frames/s
    _num(fig, "server_cpu_percent", 0, 200, proc)
    _num(fig, "loop_cpu_percent", 1, 110, proc)
    for k in ("server_rss_mb_start_end", "loop_rss_mb_start_end"):
        assert len(fig[k]) == 2 and all(10 < v < 4000 for v in fig[k]), str(proc)
    assert fig["server_rss_slope_mb_per_min"] is None and fig["loop_rss_slope_mb_per_min"] is None  # < 3 samples
    n = fig["rest_requests"]
    assert 1 <= n <= 6 and fig["rest_codes"] == {"200": n}, str(proc)
    assert fig["rest_achieved_rps"] == pytest.approx(n / 1.0)
    _num(fig, "rest_p95_ms", 0.01, 5000, proc)
    cpus = fig["clients_on_cpus"]
    assert cpus is None or (cpus and default_loop_cpu() not in cpus), str(proc)


@pytest.mark.slow
@pytest.mark.browser
def test_bench_panel(tmp_path: Path) -> None:
    """test that `sealab bench panel --seconds 1` (three 1 s phases) measures stream latency,
    the browser's redraw and latency, and the server's CPU with two browsers, with targets
    consistent with the figures"""
    from server.testing.browser import chromium_missing

    reason = chromium_missing()
    if reason:
        pytest.skip(reason)
    with leaves_nothing(tmp_prefixes=("sealab-bench-panel-",)):
        fig, proc = _bench(tmp_path, "panel", "--seconds", "1", timeout_s=400)
    assert fig["phase_s"] == 1.0, str(proc)
    _num(fig, "ws_frames_per_s", 1, 61, proc)  # the panel asks 60 frames/s
    _num(fig, "ws_records_lost", 0, 20_000, proc)
    _ordered(fig, ["ws_latency_p50_ms", "ws_latency_p95_ms", "ws_latency_max_ms"], 0, 10_000, proc)
    assert (fig["browser_plots"], fig["browser_window_s"]) == (4, 10), str(proc)
    _num(fig, "browser_raf_fps", 1, 250, proc)
    _num(fig, "browser_redraw_fps", 1, 250, proc)
    _ordered(fig, ["sample_to_browser_p50_ms", "sample_to_browser_p95_ms", "sample_to_browser_max_ms"], 0, 10_000, proc)
    _ordered(fig, ["sample_to_onmessage_p50_ms", "sample_to_onmessage_p95_ms"], 0, 10_000, proc)
    assert fig["sample_to_onmessage_p50_ms"] <= fig["sample_to_browser_p50_ms"], str(proc)  # drawn after it arrived
    _num(fig, "server_cpu_idle_pct", 0, 200, proc)
    _num(fig, "server_cpu_2_clients_pct", 0, 200, proc)
    assert len(fig["two_clients_redraw_fps"]) == 2 and all(f > 0 for f in fig["two_clients_redraw_fps"]), str(proc)
    _check_timing(fig, proc, 1.0, prefix="loop_2_clients_")
    assert fig["target_latency_p95_le_50ms"] == (fig["sample_to_browser_p95_ms"] <= 50), str(proc)
    assert fig["target_redraw_ge_30fps"] == (fig["browser_redraw_fps"] >= 30), str(proc)
    assert fig["target_server_cpu_le_30pct"] == (fig["server_cpu_2_clients_pct"] <= 30), str(proc)


@pytest.mark.slow
@pytest.mark.browser
def test_bench_scope(tmp_path: Path) -> None:
    """test that `sealab bench scope --quick --seconds 1` measures every part of the
    oscilloscope on a tenth of the sizes (scroll-back, statistics, spectrum, trigger to a
    capture shown in Chromium, pan/zoom of the capture, the loop's lateness with a trigger
    armed) and gives no target verdicts for sizes smaller than the targets'"""
    from server.bench.scope import QUICK
    from server.testing.browser import chromium_missing

    reason = chromium_missing()
    if reason:
        pytest.skip(reason)
    with leaves_nothing(tmp_prefixes=("sealab-bench-scope-",)):
        fig, proc = _bench(tmp_path, "scope", "--quick", "--seconds", "1", timeout_s=300)
    assert fig["quick"] is True, str(proc)
    assert (fig["scroll_back_samples"], fig["stats_samples"]) == (QUICK.scroll_samples, QUICK.stats_samples), str(proc)
    for k in ("scroll_back_full_rate", "stats_request", "stats_compute", "spectrum_request",
              "trigger_to_capture_in_long_poll", "trigger_to_capture_shown"):
        _ordered(fig[k], ["p50_ms", "p99_ms", "max_ms"], 0.0, 60_000, proc)
    # a capture of 2 s at 2 kHz shown whole in the panel, then zoomed and panned on every frame
    capture = QUICK.pan_zoom_capture_s * 2000
    _num(fig, "pan_zoom_capture_samples", 0.98 * capture, capture + 2, proc)
    _num(fig, "pan_zoom_fps", 1, 250, proc)
    _num(fig, "pan_zoom_views_redrawn_per_s", 0.5, 1000, proc)
    assert fig["pan_zoom_capture"].startswith("capture"), str(proc)
    for k in ("lateness_no_trigger", "lateness_trigger_armed"):
        _ordered(fig[k], ["p99_us", "max_us"], 0.0, 5e6, proc)
    _num(fig, "trigger_hysteresis_Nm", 1e-6, 10, proc)  # about the chattering torque's median
    _num(fig, "captures_taken_meanwhile", 1, 1000, proc)  # a normal-mode trigger on that torque, in 1 s
    targets = [k for k in fig if k.startswith("target_")]
    assert len(targets) == 4 and all(fig[k] is None for k in targets), str(proc)


@pytest.mark.slow
@pytest.mark.rt
def test_bench_foxglove(tmp_path: Path) -> None:
    """test that `sealab bench foxglove --seconds 1` streams every record to a Foxglove client
    with no seq gap, and prints the server's and the bridge's CPU and the loop's timing without
    and with the client (and cyclictest's where it may run), targets consistent"""
    with leaves_nothing(tmp_prefixes=("sealab-bench-fox-",)):
        fig, proc = _bench(tmp_path, "foxglove", "--seconds", "1")
    assert fig["client_error"] is None, str(proc)
    n = _num(fig, "messages", 1000, 3000, proc)  # ≈ 1 s at 2 kHz
    assert fig["samples_lost"] == 0 and fig["seq_span"] == n, str(proc)  # the SDK queues 8 s per client
    _ordered(fig, ["delay_p50_ms", "delay_p99_ms", "delay_max_ms"], 0, 10_000, proc)
    # the bridge is part of the server; the two are read from /proc a moment apart, each to a
    # clock tick: up to two ticks of a 1 s phase apart
    ticks_pct = 2 * 100 / (os.sysconf("SC_CLK_TCK") * min(fig["seconds"], fig["baseline_seconds"]))
    for phase in ("idle", "1_client"):
        server = _num(fig, f"server_cpu_{phase}_pct", 0, 200, proc)
        assert 0 <= fig[f"bridge_cpu_{phase}_pct"] <= server + ticks_pct, str(proc)
    _check_timing(fig, proc, fig["baseline_seconds"], prefix="loop_baseline_")
    _check_timing(fig, proc, fig["seconds"], prefix="loop_1_client_")
    assert fig["loop_ratio_lateness_p99_us"] == pytest.approx(
        fig["loop_1_client_lateness_p99_us"] / max(fig["loop_baseline_lateness_p99_us"], 1e-9)), str(proc)
    ct = ["cyclictest_p50_us", "cyclictest_p99_us", "cyclictest_p999_us", "cyclictest_max_us"]
    if shutil.which("cyclictest") and cyclictest_permitted():
        _ordered(fig, ct, 0, 5e6, proc)
        assert "cyclictest" not in fig, str(proc)
    else:
        assert fig["cyclictest"].startswith("not run: ") and not set(ct) & set(fig), str(proc)
    assert fig["target_no_samples_lost"] is True, str(proc)
    assert fig["target_bridge_cpu_le_20pct"] == (fig["bridge_cpu_1_client_pct"] <= 20), str(proc)
    cpus = fig["client_on_cpus"]
    assert cpus is None or (cpus and default_loop_cpu() not in cpus), str(proc)


@pytest.mark.slow
def test_bench_approach(tmp_path: Path) -> None:
    """test that `sealab bench approach --quick` (the worst start only) prints the safe start's
    figures within the approach settings' limits (the defaults: 1 rad/s, 4 rad/s², the
    motor's 8 N·m) and the experiment after it tracking"""
    from control_core.approach import ApproachSettings

    limits = ApproachSettings()
    fig, proc = _bench(tmp_path, "approach", "--quick")
    assert fig["worst_start_rad"] == -1.0 and fig["approach_phases"] == "move → settle", str(proc)
    _num(fig, "approach_s", 0.1, 10.0, proc)
    _num(fig, "approach_peak_torque_Nm", 0.01, 8.0, proc)
    assert fig["approach_saturated_ticks"] == 0, str(proc)
    _num(fig, "approach_max_torque_step_Nm", 1e-6, 8.0, proc)
    _num(fig, "reference_peak_velocity_rad_s", 0.1, limits.v_max_rad_s + 1e-9, proc)
    _num(fig, "reference_peak_acceleration_rad_s2", 0.1, limits.a_max_rad_s2 + 1e-9, proc)
    _num(fig, "reference_peak_jerk_rad_s3", 0.1, limits.j_max_rad_s3 + 1e-9, proc)
    assert fig["engagement_max_torque_step_Nm"] <= fig["engagement_rate_limit_step_Nm"] + 1e-9, str(proc)
    _num(fig, "compute_p99_us_approach", 0.1, 50_000, proc)
    _num(fig, "compute_p99_us_experiment", 0.1, 50_000, proc)
    _num(fig, "experiment_rms_error_rad", 1e-6, 0.05, proc)


@pytest.mark.slow
def test_bench_tune(tmp_path: Path) -> None:
    """test that `sealab bench tune --quick` runs fig4b trials on the local pool and on a
    2-worker Dask cluster of its own on loopback, and prints rates whose overhead figure is
    the one the rates give (no 200-trial study with --quick)"""
    with leaves_nothing(tmp_prefixes=("sealab-bench-tune-",)):
        fig, proc = _bench(tmp_path, "tune", "--quick")
    assert (fig["run_s"], fig["trials_per_round"], fig["rounds"]) == (10.0, 8, 2), str(proc)
    local, dask = _num(fig, "local_trials_per_s", 0.1, 1000, proc), _num(fig, "dask_trials_per_s", 0.1, 1000, proc)
    assert len(fig["local_rounds_trials_per_s"]) == len(fig["dask_rounds_trials_per_s"]) == 2, str(proc)
    assert local == max(fig["local_rounds_trials_per_s"]) and dask == max(fig["dask_rounds_trials_per_s"]), str(proc)
    assert fig["dask_overhead_pct"] == pytest.approx(100 * (local / dask - 1)), str(proc)
    assert fig["dask_overhead_limit_pct"] == 15.0 and "study_200_trials_s" not in fig, str(proc)  # --quick
    _num(fig, "dask_start_s", 0.0, 60.0, proc)
