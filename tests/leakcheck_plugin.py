"""pytest plugin: a test session leaves no shared-memory segment and no process behind.

Registered in ``tests/conftest.py`` (``pytest_plugins = [..., "tests.leakcheck_plugin"]``).

Other pytest runs may go on at the same time on the machine, so the session marks what is its
own precisely, with a token made at its start:

- ``SEALAB_TEST_SESSION=<token>`` is put in the environment, so every process the suite
  starts (and what those start) carries it;
- test segments are named by :func:`test_segment_name` (``sealab-t<token>-<kind>-<8 hex>``);
- ``SEALAB_SHM_CLEANUP_PREFIX`` is set to that prefix: the ``sealab serve`` / ``sealab
  control`` processes of this session remove only this session's stale segments at start,
  never those of another run (:func:`server.ipc.shm.remove_stale_segments`).

The suite's own, then, are: the processes that carry the token (environment or command line)
or descend from the pytest process (multiprocessing's resource tracker excepted), and the
segments whose name holds the token or whose writer, seen alive after some test, was the
pytest process or one of the suite's processes.  After every test the plugin notes which of
them exist (so a leak can be traced to the test it first appeared after).  At the end of the
session it waits up to ``SEALAB_LEAKCHECK_GRACE_S`` (default 10 s) for them to go away; any
left fail the run, each named (segment name, size and writer; process pid and command line;
the test after which it was first seen), and are then removed so that they do not pile up.

Python's multiprocessing leaves one more kind of file there: the named semaphores of a
``spawn`` pool (``sem.mp-*``, five per ``ProcessPoolExecutor``).  They are unlinked by their
maker or its resource tracker; a process group killed with SIGKILL (the resource tracker
with it) leaves them for good.  A semaphore made during the session that no process maps
any more at its end is such a leftover: it fails the run too (:func:`orphan_semaphores`).
A semaphore does not name its maker: a session cannot tell another session's orphan from its
own, so tests that run a session inside the suite keep away from tests that orphan one (the
xdist group "leak-check").
"""

from __future__ import annotations

import os
import signal
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.ipc.shm import CLEANUP_PREFIX_ENV, SHM_DIR, read_header
from server.protocol.layout import MAGIC

TOKEN_ENV = "SEALAB_TEST_SESSION"
"""Environment variable holding the session token (inherited by every subprocess)."""

GRACE_ENV = "SEALAB_LEAKCHECK_GRACE_S"
"""Environment variable: how long the end-of-session check waits for leftovers to go, s."""

DEFAULT_GRACE_S = 10.0

_config: pytest.Config | None = None
_log_dir: Path | None = None


def _new_token() -> str:
    # uuid4 reads os.urandom: pytest-randomly's reseeding of `random` cannot repeat it
    return uuid.uuid4().hex[:10]


def session_token() -> str:
    """This session's token (made on first use when the plugin is not registered)."""
    token = os.environ.get(TOKEN_ENV)
    if not token:
        _start_session_env(_new_token())
        token = os.environ[TOKEN_ENV]
    return token


def segment_prefix() -> str:
    """The name prefix of every shared-memory segment made by this session's tests."""
    return f"sealab-t{session_token()}-"


def test_segment_name(kind: str = "test") -> str:
    """A fresh segment name of this session: ``sealab-t<token>-<kind>-<8 hex>``."""
    return f"{segment_prefix()}{kind}-{uuid.uuid4().hex[:8]}"


test_segment_name.__test__ = False  # type: ignore[attr-defined]  # a helper, not a test to collect


def log_dir() -> Path:
    """A folder for the output of the subprocesses tests start (in pytest's temporary
    folder when the plugin is registered, else a new temporary folder)."""
    global _log_dir
    if _log_dir is None:
        factory = getattr(_config, "_tmp_path_factory", None)
        if factory is not None:
            _log_dir = factory.mktemp("subprocess-logs")
        else:
            _log_dir = Path(tempfile.mkdtemp(prefix=f"sealab-t{session_token()}-logs-"))
    return _log_dir


def use_log_dir(folder: Path) -> None:
    """Put the output of the subprocesses started from now on into ``folder`` (made here): a
    helper process of the session keeps its children's output with its own."""
    global _log_dir
    folder.mkdir(parents=True, exist_ok=True)
    _log_dir = folder


def _start_session_env(token: str) -> None:
    os.environ[TOKEN_ENV] = token
    os.environ[CLEANUP_PREFIX_ENV] = f"sealab-t{token}-"


# ---------------------------------------------------------------------- what exists


@dataclass(frozen=True)
class Proc:
    """A process of the session: ``pid`` and its start (clock ticks since boot) identify it."""

    pid: int
    start_ticks: int
    cmdline: str

    def describe(self) -> str:
        return f"process pid {self.pid}: {self.cmdline[:300]}"


@dataclass(frozen=True)
class Segment:
    """A shared-memory segment of the session: its name and creation time identify it."""

    name: str
    start_time_ns: int
    size_bytes: int
    writer_pid: int | None

    def describe(self) -> str:
        writer = ""
        if self.writer_pid is not None:
            alive = "alive" if _pid_exists(self.writer_pid) else "dead"
            writer = f", writer pid {self.writer_pid} {alive}"
        return f"shared memory {os.path.join(SHM_DIR, self.name)} ({self.size_bytes / 1e6:.1f} MB{writer})"


def _pid_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read(path: str) -> bytes | None:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError:
        return None


def _stat(pid: int) -> tuple[int, int, bytes] | None:
    """(ppid, start ticks, state) of ``pid`` from /proc, or None if gone."""
    raw = _read(f"/proc/{pid}/stat")
    if raw is None:
        return None
    rest = raw[raw.rfind(b")") + 2 :].split()
    try:
        return int(rest[1]), int(rest[19]), rest[0]
    except (IndexError, ValueError):
        return None


def _header(path: str) -> tuple[np.void, int] | None:
    """(header, file size) of a SEA Lab segment file (the product's own reader), None for
    anything else."""
    got = read_header(path)
    if got is None or int(got[0]["magic"]) != MAGIC:
        return None
    return got[0], got[1].st_size


@dataclass
class Tracker:
    """Finds the session's processes and segments, and remembers when each was first seen."""

    token: str
    pytest_pid: int = field(default_factory=os.getpid)
    session_start_ns: int = field(default_factory=time.time_ns)
    first_seen: dict[Proc | Segment, str] = field(default_factory=dict)
    _marked: dict[tuple[int, int], bool] = field(default_factory=dict)
    _our_segments: set[tuple[str, int]] = field(default_factory=set)

    def _token_marked(self, pid: int, start: int) -> bool:
        """The process carries the token in its environment or command line (cached)."""
        key = (pid, start)
        if key not in self._marked:
            needle = self.token.encode()
            env = _read(f"/proc/{pid}/environ") or b""
            cmd = _read(f"/proc/{pid}/cmdline") or b""
            self._marked[key] = needle in env or needle in cmd
        return self._marked[key]

    def processes(self) -> set[Proc]:
        """The live (non-zombie) processes of the session, this pytest process excepted."""
        table: dict[int, tuple[int, int, bytes]] = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                st = _stat(int(entry))
                if st is not None:
                    table[int(entry)] = st
        ours: set[Proc] = set()
        for pid, (ppid, start, state) in table.items():
            if pid == self.pytest_pid or state in (b"Z", b"X"):
                continue
            descendant, up, depth = False, ppid, 0
            while up > 1 and depth < 64:
                if up == self.pytest_pid:
                    descendant = True
                    break
                up = table.get(up, (0, 0, b""))[0]
                depth += 1
            if not (descendant or self._token_marked(pid, start)):
                continue
            cmd = (_read(f"/proc/{pid}/cmdline") or b"").replace(b"\0", b" ").decode(errors="replace").strip()
            if ppid == self.pytest_pid and "multiprocessing.resource_tracker" in cmd:
                continue  # Python's own helper of this process, ends with it
            ours.add(Proc(pid, start, cmd))
        return ours

    def segments(self, procs: set[Proc]) -> set[Segment]:
        """The session's segments: named with the token, or written (as seen now or after an
        earlier test) by this process or one of ``procs`` since the session started."""
        writers = {self.pytest_pid} | {p.pid for p in procs}
        try:
            names = os.listdir(SHM_DIR)
        except OSError:
            return set()
        found: set[Segment] = set()
        for name in names:
            got = _header(os.path.join(SHM_DIR, name))
            h, size = got if got is not None else (None, 0)
            start = int(h["start_time_ns"]) if h is not None else 0
            pid = int(h["writer_pid"]) if h is not None else None
            if h is not None and pid in writers and start >= self.session_start_ns:
                self._our_segments.add((name, start))
            if self.token in name or (name, start) in self._our_segments:
                if h is None:
                    try:
                        size = os.stat(os.path.join(SHM_DIR, name)).st_size
                    except OSError:
                        continue
                found.add(Segment(name, start, size, pid))
        return found

    def observe(self, where: str) -> tuple[set[Proc], set[Segment]]:
        """What of the session exists now; note ``where`` for what is seen for the first time."""
        procs = self.processes()
        segs = self.segments(procs)
        for thing in (*procs, *segs):
            self.first_seen.setdefault(thing, where)
        return procs, segs

    def wait_gone(self, grace_s: float) -> tuple[set[Proc], set[Segment]]:
        """Wait up to ``grace_s`` for the session's processes and segments to go; return the rest."""
        deadline = time.monotonic() + grace_s
        while True:
            procs, segs = self.observe("the end of the session")
            if (not procs and not segs) or time.monotonic() >= deadline:
                return procs, segs
            time.sleep(0.2)

    def remove(self, procs: set[Proc], segs: set[Segment]) -> None:
        """End ``procs`` (SIGTERM, then SIGKILL after 5 s) and unlink ``segs``."""
        def same(p: Proc) -> bool:
            st = _stat(p.pid)
            return st is not None and st[1] == p.start_ticks and st[2] not in (b"Z", b"X")

        for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 2.0)):
            left = [p for p in procs if same(p)]
            for p in left:
                try:
                    os.kill(p.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait_s
            while any(same(p) for p in left) and time.monotonic() < deadline:
                time.sleep(0.05)
        for s in segs:
            try:
                os.unlink(os.path.join(SHM_DIR, s.name))
            except OSError:
                pass


SEMAPHORE_PREFIX = "sem.mp-"
"""How multiprocessing names its semaphores in /dev/shm (``sem.`` is glibc's, ``mp-`` Python's)."""


def mapped_semaphores(pids: list[int] | None = None) -> set[str]:
    """The names of the multiprocessing semaphores that ``pids`` (every process if None) map."""
    needle = f"{SHM_DIR.rstrip('/')}/{SEMAPHORE_PREFIX}".encode()
    if pids is None:
        pids = [int(e) for e in os.listdir("/proc") if e.isdigit()]
    mapped: set[str] = set()
    for pid in pids:
        for line in (_read(f"/proc/{pid}/maps") or b"").splitlines():
            at = line.find(needle)
            if at >= 0:
                mapped.add(os.path.basename(line[at:].split()[0].decode(errors="replace")))
    return mapped


def group_pids(pgid: int) -> list[int]:
    """The live processes of process group ``pgid``."""
    out = []
    for pid in (int(e) for e in os.listdir("/proc") if e.isdigit()):
        try:
            in_group = os.getpgid(pid) == pgid
        except OSError:
            continue
        st = _stat(pid)
        if in_group and st is not None and st[2] not in (b"Z", b"X"):
            out.append(pid)
    return out


def orphan_semaphores(since_ns: int) -> list[str]:
    """The multiprocessing semaphores in /dev/shm made at or after ``since_ns`` (wall clock,
    ns) that no process maps: their makers are gone without unlinking them.  (``sem_open``
    maps the file before it gives it its name, so a semaphore in use is always mapped.)"""
    try:
        names = [n for n in os.listdir(SHM_DIR) if n.startswith(SEMAPHORE_PREFIX)]
    except OSError:
        return []
    if not names:
        return []
    mapped = mapped_semaphores()
    left = []
    for name in names:
        try:
            made_ns = os.stat(os.path.join(SHM_DIR, name)).st_mtime_ns
        except OSError:
            continue
        if made_ns >= since_ns and name not in mapped:
            left.append(name)
    return sorted(left)


def remove_semaphores(names: list[str]) -> None:
    """Unlink these semaphores from /dev/shm (gone already is fine)."""
    for name in names:
        try:
            os.unlink(os.path.join(SHM_DIR, name))
        except OSError:
            pass


# ---------------------------------------------------------------------- hooks

_tracker: Tracker | None = None
_report: list[str] = []


def _is_xdist_worker() -> bool:
    return bool(os.environ.get("PYTEST_XDIST_WORKER"))


@pytest.hookimpl(trylast=True)
def pytest_configure(config: pytest.Config) -> None:
    global _config, _tracker
    _config = config
    if _is_xdist_worker() and os.environ.get(TOKEN_ENV):
        return  # the controller made the token and checks at its end
    _start_session_env(_new_token())
    _tracker = Tracker(os.environ[TOKEN_ENV])


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> Any:
    yield
    if _tracker is not None:
        _tracker.observe(item.nodeid)


@pytest.hookimpl(trylast=True)  # after the session fixtures are torn down
def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if _tracker is None:
        return
    grace_s = float(os.environ.get(GRACE_ENV, DEFAULT_GRACE_S))
    procs, segs = _tracker.wait_gone(grace_s)
    sems = orphan_semaphores(_tracker.session_start_ns)
    if not procs and not segs and not sems:
        return
    _report.append(f"{len(procs) + len(segs) + len(sems)} left behind by this test session "
                   f"(token {_tracker.token}, after waiting {grace_s:g} s):")
    for thing in sorted(segs, key=lambda s: s.name) + sorted(procs, key=lambda p: p.pid):
        _report.append(f"  {thing.describe()}  [first seen after {_tracker.first_seen.get(thing, '?')}]")
    for name in sems:
        _report.append(f"  multiprocessing semaphore {os.path.join(SHM_DIR, name)}, mapped by no process "
                       "(a pool killed with its resource tracker?)")
    _tracker.remove(procs, segs)
    remove_semaphores(sems)
    _report.append("(they have now been removed)")
    if session.exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if _report:
        terminalreporter.section("leak check", red=True)
        for line in _report:
            terminalreporter.line(line, red=True)
        terminalreporter.line("LEAK CHECK FAILED", red=True, bold=True)
