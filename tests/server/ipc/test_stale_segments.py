"""Segments of crashed writers are removed at start (server.ipc.shm.remove_stale_segments, called by
`sealab serve` and `sealab control`), never a live or a foreign one; and the session's leak
check (tests/leakcheck_plugin.py) fails a run that leaves a segment or a process behind.

Every segment here is named with this session's prefix, and every removal is limited to
names of this test (``prefix=``) or of this session (the serve/control processes inherit
``SEALAB_SHM_CLEANUP_PREFIX``): other test runs on the machine are never touched.  The
other way round, a `sealab serve`/`control` started on the machine *without* that variable
(by hand, or by a test run without the leak-check plugin) removes every dead writer's segment
whose beat is older than 1 s, this session's too: the tests that start serve/control over
such a segment can then fail (the segment is gone, but not by the process under test).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from server.ipc.client import LoopClient
from server.ipc.shm import (
    CLEANUP_PREFIX_ENV,
    RemovedSegment,
    StateSegment,
    pid_alive,
    remove_stale_segments,
)
from server.protocol.layout import DEFAULT_RING_CAPACITY, HEADER_DTYPE, MAGIC, RING_OFFSET, WriterState, segment_size
from server.testing.waiting import wait_until
from tests.leakcheck_plugin import GRACE_ENV, TOKEN_ENV, segment_prefix, session_token
from tests.loop_helpers import (
    control_process,
    output_tail,
    popen_logged,
    segment_exists,
    stop_process,
    test_segment_name,
)
from tests.serve_helpers import serve, writer_pid
from tests.state_helpers import live_status

REPO = Path(__file__).resolve().parents[3]

WRITER = """
import sys, time
from server.ipc.shm import StateSegment
seg = StateSegment.create(sys.argv[1], capacity=16)
seg.commit()
while True:
    time.sleep(0.01)
    seg.commit()
"""


def _path(name: str) -> str:
    return os.path.join("/dev/shm", name)


def _header(name: str) -> np.void:
    with open(_path(name), "rb") as f:
        return np.frombuffer(f.read(HEADER_DTYPE.itemsize), HEADER_DTYPE)[0].copy()


def _heartbeat_age_s(name: str) -> float:
    return (time.monotonic_ns() - int(_header(name)["heartbeat_ns"])) / 1e9


def _unlink(*names: str) -> None:
    for n in names:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(_path(n))


def _killed_writer(name: str) -> int:
    """Start a writer of segment ``name`` (a tiny script), SIGKILL it once it writes, reap it;
    return its pid.  The segment stays behind."""
    proc = popen_logged([sys.executable, "-c", textwrap.dedent(WRITER), name], f"writer-{name}", cwd=REPO)

    def writing() -> bool:
        with StateSegment.attach(name) as seg:
            return seg.writer_pid == proc.pid and seg.write_count > 0 and seg.is_alive(1.0)

    try:
        wait_until(lambda: proc.poll() is not None or writing(), timeout_s=30,
                   what=f"writer of {name!r} running", describe=lambda: output_tail(proc))
        assert proc.poll() is None, output_tail(proc)
    finally:
        proc.kill()
        proc.wait()
    assert segment_exists(name) and int(_header(name)["writer_pid"]) == proc.pid
    return proc.pid


def _dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def _rewrite_header(name: str, **fields: int) -> None:
    fd = os.open(_path(name), os.O_RDWR)
    try:
        h = np.frombuffer(os.pread(fd, HEADER_DTYPE.itemsize, 0), HEADER_DTYPE).copy()
        for k, v in fields.items():
            h[0][k] = v
        os.pwrite(fd, h.tobytes(), 0)
    finally:
        os.close(fd)


def _left_segment(name: str, **fields: int) -> None:
    """A SEA Lab segment ``name`` left without its writer, header fields overwritten.

    Its heartbeat is fresh unless overwritten: the start-up clean-up of a `sealab serve` of
    another run (which waits for a beat older than 1 s) cannot take it away mid-test."""
    seg = StateSegment.create(name, capacity=16)
    seg.commit()
    seg.close(unlink=False)
    _rewrite_header(name, **fields)


@pytest.fixture
def base() -> Iterator[str]:
    """A name prefix of this test only; whatever was made under it is removed afterwards."""
    b = test_segment_name("stale")
    yield b
    _unlink(*[n for n in os.listdir("/dev/shm") if n.startswith(b)])


# ---------------------------------------------------------------------- the function


def test_segment_of_a_sigkilled_writer_is_removed_and_named(base):
    """test that remove_stale_segments removes the segment a SIGKILLed writer left, once its
    heartbeat is older than stale_after_s, and reports its name, writer pid, reason and size"""
    name = f"{base}-dead"
    pid = _killed_writer(name)
    assert remove_stale_segments(prefix=base, stale_after_s=60.0) == []  # the beat is recent
    assert segment_exists(name)
    wait_until(lambda: _heartbeat_age_s(name) > 0.3, timeout_s=10, what="the heartbeat ages")
    size = os.stat(_path(name)).st_size
    removed = remove_stale_segments(prefix=base, stale_after_s=0.2)
    assert len(removed) == 1 and isinstance(removed[0], RemovedSegment), removed
    r = removed[0]
    assert (r.name, r.writer_pid, r.size_bytes) == (name, pid, size)
    assert f"its writer pid {pid} is dead" in r.reason
    assert not segment_exists(name)
    assert r.message().startswith(f"removed stale shared memory {name!r} ({size / 1e6:.1f} MB): its writer pid {pid}")
    assert remove_stale_segments(prefix=base, stale_after_s=0.0) == []  # nothing more to do


def test_segment_of_a_live_writer_is_kept_whatever_its_heartbeat(base):
    """test that a segment whose writer lives is kept, even with a heartbeat far older than
    stale_after_s or the state STOPPED"""
    with StateSegment.create(f"{base}-live", capacity=16) as seg:
        _rewrite_header(seg.name, heartbeat_ns=time.monotonic_ns() - 3_600 * 10**9)
        assert remove_stale_segments(prefix=base, stale_after_s=0.0) == []
        seg.set_state(WriterState.STOPPED)
        _rewrite_header(seg.name, heartbeat_ns=time.monotonic_ns() - 3_600 * 10**9)
        assert remove_stale_segments(prefix=base, stale_after_s=0.0) == []
        assert segment_exists(seg.name) and seg.writer_pid == os.getpid()
    assert not segment_exists(seg.name)  # its writer removes it


def test_segment_whose_writer_pid_was_reused_is_removed(base):
    """test that a segment whose writer pid now belongs to a process started after the segment was
    made counts as dead"""
    name = f"{base}-reused"
    later = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        wait_until(lambda: pid_alive(later.pid), timeout_s=10)
        _left_segment(name, writer_pid=later.pid, start_monotonic_ns=time.monotonic_ns() - 60 * 10**9)
        removed = remove_stale_segments(prefix=base, stale_after_s=0.0)
        assert [r.name for r in removed] == [name]
        assert "belongs to a process started later" in removed[0].reason
        assert later.poll() is None  # the process itself is left alone
    finally:
        later.kill()
        later.wait()


def test_foreign_files_named_like_ours_are_kept(base):
    """test that files in /dev/shm named like SEA Lab segments but without a valid SEA Lab header of
    this layout are left untouched, even with a dead 'writer pid' in them"""
    dead = _dead_pid()
    old_ns = time.monotonic_ns() - 60 * 10**9
    foreign = {
        f"{base}-small": b"not ours" * 16,  # smaller than a header
        f"{base}-zeros": bytes(2 * 1024 * 1024),  # big enough, no magic
        f"{base}-text": b"some other program's data\n" * 100_000,
    }
    for n, data in foreign.items():
        with open(_path(n), "wb") as f:
            f.write(data)
    # SEA Lab magic and a dead writer, but another layout, or cut short
    _left_segment(f"{base}-otherlayout", writer_pid=dead, heartbeat_ns=old_ns, layout_hash=12345)
    _left_segment(f"{base}-truncated", writer_pid=dead, heartbeat_ns=old_ns)
    os.truncate(_path(f"{base}-truncated"), RING_OFFSET + 8)  # a header, but not the whole ring
    # the same magic number a SEA Lab segment has, in a file of another program
    fake = bytearray(2 * 1024 * 1024)
    fake[:8] = MAGIC.to_bytes(8, "little")
    foreign[f"{base}-magiconly"] = bytes(fake)
    with open(_path(f"{base}-magiconly"), "wb") as f:
        f.write(fake)
    before = {n: Path(_path(n)).read_bytes() for n in os.listdir("/dev/shm") if n.startswith(base)}
    assert len(before) == 6
    assert remove_stale_segments(prefix=base, stale_after_s=0.0) == []
    after = {n: Path(_path(n)).read_bytes() for n in os.listdir("/dev/shm") if n.startswith(base)}
    assert after == before
    # and the control: the same dead writer with this layout is removed
    _left_segment(f"{base}-ours", writer_pid=dead)
    assert [r.name for r in remove_stale_segments(prefix=base, stale_after_s=0.0)] == [f"{base}-ours"]


def test_only_names_with_the_prefix_or_the_given_name_are_considered(base, monkeypatch):
    """test that prefix= (default: $SEALAB_SHM_CLEANUP_PREFIX) and name= limit which dead segments are removed"""
    dead = _dead_pid()
    a, b = f"{base}-a-x", f"{base}-b-x"
    _left_segment(a, writer_pid=dead)
    _left_segment(b, writer_pid=dead)
    assert [r.name for r in remove_stale_segments(name=b, prefix="", stale_after_s=0.0)] == [b]
    _left_segment(b, writer_pid=dead)
    monkeypatch.setenv(CLEANUP_PREFIX_ENV, f"{base}-b")
    assert [r.name for r in remove_stale_segments(stale_after_s=0.0)] == [b]
    assert segment_exists(a)
    assert [r.name for r in remove_stale_segments(prefix=f"{base}-a", stale_after_s=0.0)] == [a]


# ---------------------------------------------------------------------- at start of serve / control


def _stopped_control_process(name: str) -> subprocess.Popen:
    """A `sealab control` on ``name``, writing, then SIGSTOPped: its segment's beat ages, but
    no clean-up removes it while the writer lives."""
    proc = popen_logged([sys.executable, "-m", "server.cli", "control", "--shm", name, "--no-rt",
                         "--cpu-latency-us", "off"], f"writer-{name}", cwd=REPO)

    def writing() -> bool:
        with StateSegment.attach(name) as seg:
            return seg.writer_pid == proc.pid and seg.write_count > 0 and seg.is_alive(1.0)

    try:
        wait_until(lambda: proc.poll() is not None or writing(), timeout_s=30,
                   what=f"sealab control on {name!r} running", describe=lambda: output_tail(proc))
        assert proc.poll() is None, output_tail(proc)
        proc.send_signal(signal.SIGSTOP)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc


def _check_start_up_clean_up(prog: str, start: Callable[[], contextlib.AbstractContextManager[Callable[[], str]]]
                             ) -> None:
    """Start ``prog`` (``start()`` yields a function that returns its output so far) over the
    segment of a SIGKILLed control process (beat > 1 s old), a live writer's segment (this
    process, beat as old) and a foreign file named like ours; assert that only the first is
    removed, and said so.

    The control process is killed just before the start, so that a `sealab serve` of another
    run (see the module docstring) has only the start-up time of ``prog`` to take the segment
    first; if it did (gone, and ``prog`` said nothing), the check is tried again, up to 3 times.
    """
    for attempt in range(3):
        names = {"dead": test_segment_name("dead"), "live": test_segment_name("live"),
                 "foreign": test_segment_name("foreign")}
        writer = live = None
        try:
            writer = _stopped_control_process(names["dead"])
            live = StateSegment.create(names["live"], capacity=16)
            with open(_path(names["foreign"]), "wb") as f:
                f.write(b"\x00" * 8 + b"foreign" * 300_000)
            dead, alive = names["dead"], names["live"]
            wait_until(lambda d=dead, a=alive: min(_heartbeat_age_s(d), _heartbeat_age_s(a)) > 1.5,
                       timeout_s=20, what="the heartbeats older than the 1 s of the start-up clean-up")
            writer.kill()
            writer.wait()
            assert segment_exists(names["dead"]), "the killed writer's segment should stay behind"
            names["dead_pid"] = str(writer.pid)
            with start() as output:
                log = output()
                interfered = not segment_exists(names["dead"]) and names["dead"] not in log
                if not (interfered and attempt < 2):
                    _assert_cleaned(names, log, prog)
                    return
        finally:
            if writer is not None and writer.poll() is None:
                writer.kill()
                writer.wait()
            if live is not None:
                live.close()
            _unlink(names["dead"], names["foreign"])


def _assert_cleaned(names: dict[str, str], log: str, prog: str) -> None:
    assert not segment_exists(names["dead"]), log
    assert segment_exists(names["live"]) and segment_exists(names["foreign"]), log
    size_mb = segment_size(DEFAULT_RING_CAPACITY) / 1e6  # a control process's segment
    said = (f"{prog}: removed stale shared memory {names['dead']!r} ({size_mb:.1f} MB): "
            f"its writer pid {names['dead_pid']} is dead")
    assert said in log, (f"{names['dead']} is gone, but {prog} did not say it removed it (another `sealab serve` "
                         f"without {CLEANUP_PREFIX_ENV} started meanwhile?); its output:\n{log}")
    assert names["live"] not in log and names["foreign"] not in log, log


@contextlib.contextmanager
def _sealab_control() -> Iterator[Callable[[], str]]:
    """`sealab control` on a fresh segment, running; yields its output so far; checks on exit
    that SIGTERM stops it (status 0) and that it removes its segment."""
    name = test_segment_name("ctl")
    proc = popen_logged([sys.executable, "-m", "server.cli", "control", "--shm", name, "--no-rt",
                         "--cpu-latency-us", "off"], f"control-{name}", cwd=REPO)
    try:
        client = wait_until(lambda: proc.poll() is not None or LoopClient.attach(name, 0.5), timeout_s=30,
                            what="sealab control running", describe=lambda: output_tail(proc))
        assert proc.poll() is None, output_tail(proc)
        client.close()
        yield proc.log_path.read_text
    finally:
        assert stop_process(proc) == 0, output_tail(proc)
    assert not segment_exists(name)


@contextlib.contextmanager
def _sealab_serve(recordings: Path) -> Iterator[Callable[[], str]]:
    """`sealab serve` (the serve() helper: it checks the clean-up on exit); yields its output."""
    with serve("--no-viser", recordings=str(recordings)) as (proc, api, _shm, _port):
        live_status(api)
        yield proc.log_path.read_text


@pytest.mark.slow
def test_control_start_removes_the_segment_of_a_sigkilled_control_process():
    """test that `sealab control` at start removes the segment a SIGKILLed control process left and
    says so, and keeps a live writer's segment and a foreign file"""
    _check_start_up_clean_up("sealab control", _sealab_control)


@pytest.mark.slow
def test_serve_start_removes_the_segment_of_a_sigkilled_control_process(tmp_path):
    """test that `sealab serve` at start removes the segment a SIGKILLed control process left and
    says so (before its control process starts), and keeps a live writer's segment and a foreign
    file"""
    logs: list[str] = []

    @contextlib.contextmanager
    def start() -> Iterator[Callable[[], str]]:
        with _sealab_serve(tmp_path) as output:
            yield output
            logs.append(output())

    _check_start_up_clean_up("sealab serve", start)
    assert "sealab control: removed" not in logs[-1]  # the server's clean-up ran first, the loop found nothing


@pytest.mark.slow
def test_serve_helper_fails_naming_a_control_process_and_segment_left_behind(tmp_path):
    """test that serve() does not hide a loop left running (here the server was SIGKILLed, so nobody
    stopped it): it fails naming the process and the segment, and removes them only then"""
    with pytest.raises(AssertionError) as failure:
        with serve("--no-viser", recordings=str(tmp_path), cleanup_timeout_s=2.0) as (proc, _api, shm, _port):
            loop_pid = writer_pid(shm)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    msg = str(failure.value)
    assert "did not clean up" in msg and f"process {loop_pid} (" in msg and f"segment /dev/shm/{shm}" in msg, msg
    assert "server.cli control" in msg, msg
    assert not pid_alive(loop_pid) and not segment_exists(shm)


@pytest.mark.slow
def test_serve_helper_with_keep_loop_stops_the_kept_loop_itself(tmp_path):
    """test that with --keep-loop the loop outlives the server (serve() checks it) and that serve()
    then stops it by SIGTERM, leaving nothing"""
    with serve("--no-viser", "--keep-loop", recordings=str(tmp_path)) as (proc, _api, shm, _port):
        loop_pid = writer_pid(shm)
    assert proc.returncode == 0
    assert not pid_alive(loop_pid) and not segment_exists(shm)


def test_control_process_helper_uses_the_session_prefix():
    """test that control_process() names its segment with this session's prefix and captures the
    process's output in a file"""
    with control_process("--no-rt", "--cpu-latency-us", "off") as (proc, client):
        assert client.seg.name.startswith(segment_prefix()) and client.seg.writer_pid == proc.pid
        assert "sealab control: sim backend" in wait_until(lambda: proc.log_path.read_text(), timeout_s=10)
    assert proc.returncode == 0 and not segment_exists(client.seg.name)


# ---------------------------------------------------------------------- the session's leak check

# An inner session's leak check counts every orphaned multiprocessing semaphore made since it
# started (a semaphore does not name its maker), so it must not run beside a test that orphans
# one for a moment: these tests, and those that SIGKILL a pool or a Dask worker (test_tune_cli,
# test_dask), share the xdist group "leak-check", on one worker, one after another.  (Beside
# each other on two workers, the tidy session reported and removed the leaky one's semaphore.)
INNER_LEAKY = '''
import os, subprocess, sys
from tests.leakcheck_plugin import test_segment_name

def test_leaks(tmp_path_factory):
    name = test_segment_name("leaky")
    with open(os.path.join("/dev/shm", name), "wb") as f:
        f.write(bytes(4096))
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    # a grandchild whose parent exits: not a descendant any more, only the token marks it
    mid = subprocess.run([sys.executable, "-c", "import subprocess, sys; "
                          "print(subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'], "
                          "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).pid)"],
                         capture_output=True, text=True, check=True)
    # a spawn pool's semaphore, its maker killed with its resource tracker (SIGKILL to the group)
    pool = subprocess.run([sys.executable, "-c", "import multiprocessing as mp, os, signal; "
                           "lock = mp.get_context('spawn').Lock(); print(lock._semlock.name, flush=True); "
                           "os.killpg(0, signal.SIGKILL)"],
                          capture_output=True, text=True, start_new_session=True)
    sem = "sem." + pool.stdout.strip().lstrip("/")
    with open(os.environ["LEAK_NOTE"], "w") as f:
        f.write(f"{name} {child.pid} {mid.stdout.strip()} {sem}")
'''

INNER_CLEAN = '''
import os, subprocess, sys
from tests.leakcheck_plugin import test_segment_name

def test_tidy():
    name = test_segment_name("tidy")
    with open(os.path.join("/dev/shm", name), "wb") as f:
        f.write(bytes(4096))
    os.unlink(os.path.join("/dev/shm", name))
    subprocess.run([sys.executable, "-c", "pass"], check=True)
'''


def _run_inner_session(tmp_path: Path, code: str) -> subprocess.CompletedProcess:
    test = tmp_path / "inner" / "test_inner.py"
    test.parent.mkdir()
    test.write_text(code)
    env = {k: v for k, v in os.environ.items() if k not in (TOKEN_ENV, CLEANUP_PREFIX_ENV)}
    env.update({"PYTHONPATH": str(REPO), GRACE_ENV: "1", "LEAK_NOTE": str(tmp_path / "note")})
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "tests.leakcheck_plugin", "-p", "no:randomly",
                           "-p", "no:cacheprovider", "-q", "--rootdir", str(test.parent),
                           "--basetemp", str(tmp_path / "basetemp"), str(test)],
                          check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
@pytest.mark.xdist_group("leak-check")  # (see INNER_LEAKY)
def test_leak_check_fails_the_run_naming_each_segment_and_process_left(tmp_path):
    """test that a session whose test leaves a segment, a child process, an orphaned grandchild
    and a semaphore of a killed spawn pool fails (exit 1) with each named (the first three
    traced to the test), and that they are removed afterwards"""
    out = _run_inner_session(tmp_path, INNER_LEAKY)
    note = (tmp_path / "note").read_text().split() if (tmp_path / "note").exists() else []
    try:
        text = out.stdout + out.stderr
        assert len(note) == 4, text
        name, child, grandchild, sem = note[0], int(note[1]), int(note[2]), note[3]
        assert out.returncode == 1, text
        assert "1 passed" in text and "LEAK CHECK FAILED" in text, text
        assert "4 left behind by this test session" in text, text
        assert f"multiprocessing semaphore /dev/shm/{sem}, mapped by no process" in text, text
        assert not os.path.exists(f"/dev/shm/{sem}")
        where = "[first seen after test_inner.py::test_leaks]"
        assert f"shared memory /dev/shm/{name} (0.0 MB)  {where}" in text, text
        assert f"process pid {child}: {sys.executable} -c import time; time.sleep(120)  {where}" in text, text
        assert f"process pid {grandchild}: " in text, text
        # removed after the report
        assert not segment_exists(name) and not pid_alive(child) and not pid_alive(grandchild)
    finally:
        if len(note) == 4:
            _unlink(note[0])
            _unlink(note[3])
            for pid in note[1:3]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(int(pid), signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.xdist_group("leak-check")  # (see INNER_LEAKY)
def test_leak_check_passes_a_tidy_session_and_ignores_what_is_not_its_own(tmp_path):
    """test that a session that removes what it made passes, and that another session's segment and
    process (this one's) are not counted as its leaks"""
    mine = test_segment_name("other-session")
    with open(_path(mine), "wb") as f:
        f.write(bytes(4096))
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])  # carries this session's token
    try:
        out = _run_inner_session(tmp_path, INNER_CLEAN)
        assert out.returncode == 0 and "1 passed" in out.stdout, out.stdout + out.stderr
        assert "leak check" not in out.stdout
        assert segment_exists(mine) and other.poll() is None
        assert session_token() in Path(f"/proc/{other.pid}/environ").read_bytes().decode(errors="replace")
    finally:
        other.kill()
        other.wait()
        _unlink(mine)
