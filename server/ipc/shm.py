"""Shared-memory segment between the 2 kHz control process (writer) and its readers.

One POSIX shared-memory segment holds the header, the command block and the ring of state
records defined in :mod:`server.protocol.layout`. The control process is the only record writer::

    seg = StateSegment.create("sealab", tick_rate_hz=2000.0)
    try:
        seg.set_state(WriterState.RUNNING)
        while running:
            rec = seg.next_record()          # reusable RecordStruct, no allocation
            rec.t_ns = wake_ns
            rec.q_rad = q
            ...
            seg.commit()                     # copies into the ring, bumps write_count
            cmd = seg.poll_command()         # None unless a new command arrived
            if cmd is not None:
                version, payload = cmd
                seg.ack_command(version, ACK_OK, "")
    finally:
        seg.close()                          # marks STOPPED and unlinks the segment

Readers (server, recorder, scripts) attach, never lock, and never block the writer::

    seg = StateSegment.attach("sealab")
    rec = seg.latest()                       # numpy.void copy, or None before the first tick
    last = seg.window(1000)                  # structured array copy of the last 1000 records
    res = seg.since(last_seq)                # records after last_seq, plus how many were lost
    version = seg.send_command({"mode": "position"})
    status, message = seg.wait_applied(version, timeout_s=0.5)

Ownership: both sides take the segment out of Python's resource tracker, so neither a
reader's exit nor the tracker of a crashed writer ever unlinks a segment it did not create
this run. The writer unlinks on :meth:`StateSegment.close`. A segment left by a crashed
writer is replaced by the next :meth:`StateSegment.create` of the same name, and removed,
whatever its name, by :func:`remove_stale_segments`, which ``sealab serve`` and ``sealab
control`` call at start::

    for r in remove_stale_segments():        # SEA Lab segments whose writer is dead
        print(r.message())                   # "removed stale shared memory 'x' (14.8 MB): ..."

Exceptions: :class:`ShmError` and its subclasses :class:`SegmentNotFound`,
:class:`SegmentBusy`, :class:`LayoutMismatch`, :class:`RingOverrun`,
:class:`CommandDecodeError`.
"""

from __future__ import annotations

import ctypes
import fcntl
import json
import logging
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing import resource_tracker
from multiprocessing.shared_memory import SharedMemory
from stat import S_ISREG
from typing import Any, NamedTuple

import numpy as np

from server.protocol.layout import (
    ACK_DTYPE,
    ACK_HISTORY,
    ACK_MESSAGE_CAPACITY,
    ACK_OK,
    ACK_SUPERSEDED,
    CMD_OFFSET,
    CMD_PAYLOAD_CAPACITY,
    COMMAND_DTYPE,
    DEFAULT_RING_CAPACITY,
    DEFAULT_TICK_RATE_HZ,
    HEADER_DTYPE,
    LAYOUT_HASH,
    LAYOUT_VERSION,
    MAGIC,
    RECORD_DTYPE,
    RING_OFFSET,
    STATUS_CAPACITY,
    STATUS_DTYPE,
    STATUS_OFFSET,
    RecordStruct,
    WriterState,
    empty_records,
    segment_size,
)
from server.settings import ENV_SHM_CLEANUP_PREFIX

__all__ = [
    "CommandDecodeError",
    "LayoutMismatch",
    "ReadResult",
    "RemovedSegment",
    "RingOverrun",
    "SegmentBusy",
    "SegmentNotFound",
    "ShmError",
    "StateSegment",
    "pid_alive",
    "read_header",
    "remove_stale_segments",
]

SHM_DIR = "/dev/shm"
"""Where Linux keeps POSIX shared-memory segments (one file per segment name)."""

CLEANUP_PREFIX_ENV = ENV_SHM_CLEANUP_PREFIX
"""Environment variable: :func:`remove_stale_segments` only considers names starting with it
(unset or empty: every name).  The test suite sets it so that its runs never touch the
segments of another run on the same machine."""

_log = logging.getLogger(__name__)


class ShmError(Exception):
    """Base class of every shared-memory error."""


class SegmentNotFound(ShmError, FileNotFoundError):
    """No segment with that name exists (or it is still being initialised)."""


class SegmentBusy(ShmError):
    """A live writer owns the segment, or the name belongs to something else."""


class LayoutMismatch(ShmError):
    """The segment was written with a different layout (magic, version, hash or sizes)."""


class RingOverrun(ShmError):
    """The writer lapped the records a reader was copying, on every retry."""


class CommandDecodeError(ShmError, ValueError):
    """A command payload is not a JSON object; ``version`` says which command."""

    def __init__(self, version: int, message: str) -> None:
        super().__init__(f"command version {version}: {message}")
        self.version = version


class ReadResult(NamedTuple):
    """Records returned by :meth:`StateSegment.since`.

    ``records`` is a structured array (RECORD_DTYPE) in seq order; ``lost`` counts the
    records that were wanted but had already been overwritten; ``last_seq`` is the seq to
    pass to the next ``since()`` call (covers returned and lost records, so it advances even
    when ``records`` is empty).
    """

    records: np.ndarray
    lost: int
    last_seq: int


def _field_offset(dtype: np.dtype, name: str) -> int:
    return int(dtype.fields[name][1])


_H = {name: _field_offset(HEADER_DTYPE, name) for name in HEADER_DTYPE.names}
_C = {name: CMD_OFFSET + _field_offset(COMMAND_DTYPE, name) for name in COMMAND_DTYPE.names}
_ACK_STRIDE = ACK_DTYPE.itemsize
_ACK = {name: _field_offset(ACK_DTYPE, name) for name in ACK_DTYPE.names}
_S = {name: _field_offset(STATUS_DTYPE, name) for name in STATUS_DTYPE.names}


def _untrack(shm: SharedMemory) -> None:
    """Take ``shm`` out of this process's resource tracker (Python < 3.13 always tracks)."""
    resource_tracker.unregister(shm._name, "shared_memory")


def _open_shm(name: str, *, create: bool = False, size: int = 0) -> SharedMemory:
    """Open or create a POSIX segment that no resource tracker will unlink."""
    try:
        return SharedMemory(name, create=create, size=size, track=False)  # type: ignore[call-arg]
    except TypeError:  # Python < 3.13: no track argument
        pass
    shm = SharedMemory(name, create=create, size=size)
    _untrack(shm)
    return shm


def _unlink_shm(shm: SharedMemory) -> None:
    """Unlink ``shm`` by name, keeping the resource tracker's books balanced."""
    if getattr(shm, "_track", True):
        # SharedMemory.unlink() unregisters; register first so the tracker is not confused.
        resource_tracker.register(shm._name, "shared_memory")
    shm.unlink()


def pid_alive(pid: int) -> bool:
    """Return True if process ``pid`` exists and is not a zombie (Linux ``/proc`` check)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return True  # no procfs: trust kill(0)
    # state is the field after the parenthesised command name, which may contain spaces
    state = stat[stat.rfind(b")") + 2 : stat.rfind(b")") + 3]
    return state not in (b"Z", b"X")


def _process_start_monotonic_ns(pid: int) -> int | None:
    """CLOCK_MONOTONIC time at which process ``pid`` started, ns (None if unknown).

    ``/proc/PID/stat`` gives the start in clock ticks since boot (CLOCK_BOOTTIME); the time
    spent suspended since is subtracted, so a suspend can only make the start look earlier.
    """
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat_line = f.read()
        ticks = int(stat_line[stat_line.rfind(b")") + 2 :].split()[19])  # field 22: starttime
        hz = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
    suspended_ns = time.clock_gettime_ns(time.CLOCK_BOOTTIME) - time.monotonic_ns()
    return ticks * 1_000_000_000 // hz - suspended_ns


def _writer_gone(header: np.void) -> str | None:
    """Why the writer of a segment with ``header`` is gone, or None if it lives.

    Gone: its pid is dead or a zombie, or the pid now belongs to a process that started after
    the segment was created (a reused pid).
    """
    pid = int(header["writer_pid"])
    if not pid_alive(pid):
        return f"its writer pid {pid} is dead"
    started_ns = _process_start_monotonic_ns(pid)
    if started_ns is not None and started_ns > int(header["start_monotonic_ns"]) + 1_000_000_000:
        return f"its writer pid {pid} is dead (the pid now belongs to a process started later)"
    return None


def _layout_problem(header: np.void, size_bytes: int) -> str | None:
    """What makes a segment of ``size_bytes`` with ``header`` unreadable by this code, or
    None if it is a SEA Lab segment of this layout (magic, version, hash, sizes)."""
    magic = int(header["magic"])
    if magic == 0:
        return "it is still being initialised (magic 0)"
    if magic != MAGIC:
        return "it is not a SEA Lab segment"
    checks = {
        "layout_version": LAYOUT_VERSION,
        "layout_hash": LAYOUT_HASH,
        "record_size": RECORD_DTYPE.itemsize,
        "ring_offset": RING_OFFSET,
        "cmd_offset": CMD_OFFSET,
    }
    for key, want in checks.items():
        if int(header[key]) != want:
            return f"it has {key}={int(header[key])}, this code expects {want}"
    capacity = int(header["ring_capacity"])
    if capacity < 2 or size_bytes < segment_size(capacity):
        return f"it is smaller ({size_bytes} bytes) than its ring capacity ({capacity} records)"
    return None


class RemovedSegment(NamedTuple):
    """A segment removed by :func:`remove_stale_segments`."""

    name: str
    writer_pid: int
    reason: str
    size_bytes: int

    def message(self) -> str:
        """One line for the user: which segment, how big, why it was removed."""
        return (
            f"removed stale shared memory {self.name!r} "
            f"({self.size_bytes / 1e6:.1f} MB): {self.reason}"
        )


def read_header(path: str) -> tuple[np.void, os.stat_result] | None:
    """The header of the regular file ``path`` and its stat, or None if it is not a regular
    file big enough for a segment, or cannot be read.  Reads only; maps nothing."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not S_ISREG(st.st_mode) or st.st_size < RING_OFFSET:
            return None
        data = os.pread(fd, HEADER_DTYPE.itemsize, 0)
    except OSError:
        return None
    finally:
        os.close(fd)
    if len(data) < HEADER_DTYPE.itemsize:
        return None
    return np.frombuffer(data, HEADER_DTYPE)[0].copy(), st


def remove_stale_segments(
    prefix: str | None = None,
    *,
    name: str | None = None,
    stale_after_s: float = 1.0,
    shm_dir: str = SHM_DIR,
) -> list[RemovedSegment]:
    """Remove the SEA Lab segments whose writer is dead; return what was removed.

    A writer that crashes (kill -9, a segfault, power loss of a process) leaves its segment
    behind, and since names usually differ from run to run, no :meth:`StateSegment.create`
    of the same name ever replaces it.  ``sealab serve`` and ``sealab control`` call this at
    start and print each :meth:`RemovedSegment.message`.

    A segment is removed only when all of these hold:

    - it is a SEA Lab segment of this layout: the header's magic, layout version and hash,
      record size and offsets match and the file is as large as its ring (any other file in
      ``shm_dir`` is left alone, whatever its name);
    - its writer is gone: the writer pid is dead or a zombie, or now belongs to a process that
      started after the segment was created;
    - its heartbeat is older than ``stale_after_s`` (a writer that beat that recently is taken
      as alive, e.g. one whose pid this process cannot see from another pid namespace).

    A segment whose writer lives is never removed, however old its heartbeat: a stalled or
    stopped writer resumes (:meth:`StateSegment.create` of that very name is the one place
    that replaces a live writer's segment after ``stale_after_s`` without a beat).  Runs under
    the same lock as :meth:`StateSegment.create`, so a segment being created is never seen
    half-made.

    Args:
        prefix: consider only names starting with this; None: the environment variable
            ``SEALAB_SHM_CLEANUP_PREFIX`` (unset or empty: every name).
        name: consider only the segment of this name.
        stale_after_s: heartbeat age, s, beyond which a segment of a dead writer is removed.
        shm_dir: the folder of POSIX shared memory; nothing is done if it does not exist.
    """
    if prefix is None:
        prefix = os.environ.get(CLEANUP_PREFIX_ENV, "")
    try:
        names = sorted(os.listdir(shm_dir)) if name is None else [name]
    except OSError:
        return []
    removed: list[RemovedSegment] = []
    with _create_lock():
        for entry in names:
            if not entry.startswith(prefix) or "/" in entry:
                continue
            path = os.path.join(shm_dir, entry)
            got = read_header(path)
            if got is None:
                continue
            header, st = got
            if _layout_problem(header, st.st_size) is not None:
                continue
            gone = _writer_gone(header)
            if gone is None:
                continue
            age_s = (time.monotonic_ns() - int(header["heartbeat_ns"])) / 1e9
            if age_s <= stale_after_s:
                continue
            try:
                now = os.stat(path, follow_symlinks=False)
                if (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
                    continue  # replaced since it was read
                os.unlink(path)
            except OSError:
                continue  # removed meanwhile, or not ours to remove
            reason = f"{gone}, last heartbeat {age_s:.1f} s ago"
            _log.info("removed stale shared memory %r: %s", entry, reason)
            removed.append(RemovedSegment(entry, int(header["writer_pid"]), reason, int(st.st_size)))
    return removed


@contextmanager
def _create_lock() -> Iterator[None]:
    """Serialise create/replace of segments across processes (advisory flock, one file)."""
    path = os.path.join(tempfile.gettempdir(), "sealab-shm-create.lock")
    fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the flock


class StateSegment:
    """One shared-memory segment: header, command block and ring of state records.

    Build with :meth:`create` (the control process, sole record writer) or :meth:`attach`
    (readers and command senders); do not call the constructor directly. Methods marked
    *writer* may only be called on a created segment; they raise :class:`ShmError` otherwise.
    Not thread-safe except :meth:`send_command`, which serialises concurrent senders across
    threads and processes.
    """

    def __init__(self, shm: SharedMemory, *, owner: bool) -> None:
        self._shm: SharedMemory | None = shm
        self._owner = owner
        self._name = shm.name.lstrip("/")
        buf = shm.buf
        self._buf = buf
        self._header = np.ndarray((), HEADER_DTYPE, buffer=buf, offset=0)
        # scalar views used on hot paths (ctypes .value reads/writes cost ~50 ns)
        self._write_count = ctypes.c_uint64.from_buffer(buf, _H["write_count"])
        self._heartbeat_ns = ctypes.c_int64.from_buffer(buf, _H["heartbeat_ns"])
        self._writer_pid = ctypes.c_int64.from_buffer(buf, _H["writer_pid"])
        self._state = ctypes.c_uint32.from_buffer(buf, _H["state"])
        self._fault = ctypes.c_uint32.from_buffer(buf, _H["fault"])
        self._cmd_seq = ctypes.c_uint64.from_buffer(buf, _C["seq"])
        self._cmd_version = ctypes.c_uint64.from_buffer(buf, _C["version"])
        self._cmd_length = ctypes.c_uint32.from_buffer(buf, _C["length"])
        self._ack_seq = ctypes.c_uint64.from_buffer(buf, _C["ack_seq"])
        self._applied_version = ctypes.c_uint64.from_buffer(buf, _C["applied_version"])
        self._status_seq = ctypes.c_uint64.from_buffer(buf, STATUS_OFFSET + _S["seq"])
        self._status_version = ctypes.c_uint64.from_buffer(buf, STATUS_OFFSET + _S["version"])
        self._status_length = ctypes.c_uint32.from_buffer(buf, STATUS_OFFSET + _S["length"])
        self._capacity = int(self._header["ring_capacity"])
        self._tick_rate_hz = float(self._header["tick_rate_hz"])
        self._itemsize = RECORD_DTYPE.itemsize
        self._ring_u8 = np.ndarray(
            (self._capacity, self._itemsize), np.uint8, buffer=buf, offset=RING_OFFSET
        )
        # writer staging record: filled by the loop, copied into the ring by commit()
        self._staging = empty_records(1)
        self._staging_mv = memoryview(self._staging.view(np.uint8))
        self._record = RecordStruct.from_buffer(self._staging)
        self._n = int(self._write_count.value)
        # command reader / sender state
        self._seen_version = int(self._cmd_version.value)
        self._send_lock = threading.Lock()

    # ------------------------------------------------------------------ construction

    @classmethod
    def create(
        cls,
        name: str,
        tick_rate_hz: float = DEFAULT_TICK_RATE_HZ,
        *,
        capacity: int = DEFAULT_RING_CAPACITY,
        stale_after_s: float = 1.0,
    ) -> StateSegment:
        """Create the segment ``name`` as its writer, replacing a stale one.

        Args:
            name: segment name (no slash), e.g. ``"sealab"``.
            tick_rate_hz: control rate written into the header, Hz.
            capacity: ring capacity in records (default 65536 = 32.8 s at 2 kHz).
            stale_after_s: an existing segment whose heartbeat is older than this, s, or whose
                writer process is dead or stopped, is unlinked and replaced.

        Raises:
            SegmentBusy: a live writer owns ``name``, or ``name`` is not a SEA Lab segment.
            ValueError: ``capacity`` < 2 or ``tick_rate_hz`` not positive.
        """
        if not tick_rate_hz > 0:
            raise ValueError(f"tick_rate_hz must be positive, got {tick_rate_hz}")
        size = segment_size(capacity)
        with _create_lock():
            try:
                shm = _open_shm(name, create=True, size=size)
            except FileExistsError:
                cls._remove_stale(name, stale_after_s)
                shm = _open_shm(name, create=True, size=size)
            header = np.ndarray((), HEADER_DTYPE, buffer=shm.buf, offset=0)
            now_ns = time.monotonic_ns()
            header["layout_version"] = LAYOUT_VERSION
            header["layout_hash"] = LAYOUT_HASH
            header["record_size"] = RECORD_DTYPE.itemsize
            header["tick_rate_hz"] = tick_rate_hz
            header["ring_capacity"] = capacity
            header["ring_offset"] = RING_OFFSET
            header["cmd_offset"] = CMD_OFFSET
            header["write_count"] = 0
            header["heartbeat_ns"] = now_ns
            header["writer_pid"] = os.getpid()
            header["start_time_ns"] = time.time_ns()
            header["start_monotonic_ns"] = now_ns
            header["state"] = WriterState.STARTING
            header["magic"] = MAGIC  # last: readers treat magic 0 as "being initialised"
            del header
            return cls(shm, owner=True)

    @staticmethod
    def _remove_stale(name: str, stale_after_s: float) -> None:
        """Unlink the existing segment ``name`` if its writer is gone; raise if it is live."""
        try:
            old = _open_shm(name)
        except FileNotFoundError:
            return  # vanished meanwhile
        try:
            if old.size < HEADER_DTYPE.itemsize:
                reason = "it is truncated"
            else:
                h = np.ndarray((), HEADER_DTYPE, buffer=old.buf, offset=0).copy()
                if int(h["magic"]) not in (0, MAGIC):
                    raise SegmentBusy(
                        f"shared memory {name!r} exists and is not a SEA Lab segment; "
                        "choose another name"
                    )
                pid = int(h["writer_pid"])
                age_s = (time.monotonic_ns() - int(h["heartbeat_ns"])) / 1e9
                gone = _writer_gone(h)
                if gone is not None:
                    reason = gone
                elif int(h["state"]) == WriterState.STOPPED:
                    reason = f"its writer pid {pid} stopped"
                elif age_s > stale_after_s:
                    reason = f"its heartbeat is {age_s:.3f} s old"
                else:
                    raise SegmentBusy(
                        f"shared memory {name!r} is owned by live writer pid {pid} "
                        f"(heartbeat {age_s * 1e3:.1f} ms ago); stop it first"
                    )
            _log.warning("replacing shared memory %r: %s", name, reason)
            _unlink_shm(old)
        finally:
            old.close()

    @classmethod
    def attach(cls, name: str) -> StateSegment:
        """Attach to the existing segment ``name`` as a reader and command sender.

        The segment is removed from this process's resource tracker, so exiting never
        unlinks it.

        Raises:
            SegmentNotFound: no segment ``name`` exists, or its writer is still initialising it.
            LayoutMismatch: the segment uses another layout (magic, version, hash, sizes).
        """
        try:
            shm = _open_shm(name)
        except FileNotFoundError:
            raise SegmentNotFound(f"no shared memory segment {name!r}") from None
        except ValueError:  # "cannot mmap an empty file": created, not yet sized (ftruncate)
            raise SegmentNotFound(f"segment {name!r} is still being created") from None
        try:
            if shm.size < RING_OFFSET:
                raise LayoutMismatch(f"segment {name!r} is {shm.size} bytes, too small")
            h = np.ndarray((), HEADER_DTYPE, buffer=shm.buf, offset=0).copy()
            if int(h["magic"]) == 0:
                raise SegmentNotFound(f"segment {name!r} is still being initialised")
            problem = _layout_problem(h, shm.size)
            if problem is not None:
                raise LayoutMismatch(f"segment {name!r}: {problem}")
        except BaseException:
            shm.close()
            raise
        return cls(shm, owner=False)

    # ------------------------------------------------------------------ properties

    @property
    def name(self) -> str:
        """Segment name."""
        return self._name

    @property
    def is_writer(self) -> bool:
        """True for the segment made by :meth:`create`."""
        return self._owner

    @property
    def capacity(self) -> int:
        """Ring capacity, records."""
        return self._capacity

    @property
    def tick_rate_hz(self) -> float:
        """Control rate declared by the writer, Hz."""
        return self._tick_rate_hz

    @property
    def write_count(self) -> int:
        """Records written so far (the seq of the next record)."""
        return int(self._write_count.value)

    @property
    def heartbeat_ns(self) -> int:
        """CLOCK_MONOTONIC of the writer's last commit or touch, ns."""
        return int(self._heartbeat_ns.value)

    @property
    def writer_pid(self) -> int:
        """Process id of the writer."""
        return int(self._writer_pid.value)

    @property
    def state(self) -> WriterState:
        """Writer lifecycle state."""
        return WriterState(self._state.value)

    @property
    def fault(self) -> int:
        """Writer-level fault bitmask."""
        return int(self._fault.value)

    def header(self) -> np.void:
        """Return a copy of the header (HEADER_DTYPE)."""
        return self._header.copy()[()]

    # ------------------------------------------------------------------ writer

    def _require_writer(self) -> None:
        if not self._owner:
            raise ShmError("only the segment's writer (StateSegment.create) may do this")

    def next_record(self) -> RecordStruct:
        """*Writer*: return the staging record to fill for this tick (same object every tick).

        Fields keep the values of the previous tick until overwritten; float fields start
        NaN. ``seq`` is set by :meth:`commit`.
        """
        return self._record

    def commit(self) -> int:
        """*Writer*: append the staging record to the ring; return its seq.

        Sets ``seq``, copies the record into its slot, then bumps ``write_count`` and the
        heartbeat. Costs about a microsecond and allocates nothing sizeable.

        Raises:
            ShmError: called on an attached (reader) segment.
        """
        if not self._owner:
            self._require_writer()
        n = self._n
        self._record.seq = n
        off = RING_OFFSET + (n % self._capacity) * self._itemsize
        self._buf[off : off + self._itemsize] = self._staging_mv
        self._n = n + 1
        self._write_count.value = n + 1  # publish after the slot is complete
        self._heartbeat_ns.value = time.monotonic_ns()
        return n

    def touch(self) -> None:
        """*Writer*: refresh the heartbeat without writing a record (e.g. while starting)."""
        self._require_writer()
        self._heartbeat_ns.value = time.monotonic_ns()

    def set_state(self, state: WriterState) -> None:
        """*Writer*: publish the writer lifecycle state and refresh the heartbeat."""
        self._require_writer()
        self._state.value = int(state)
        self._heartbeat_ns.value = time.monotonic_ns()

    def set_fault(self, bits: int) -> None:
        """*Writer*: publish the writer-level fault bitmask."""
        self._require_writer()
        self._fault.value = bits

    # ------------------------------------------------------------------ readers

    def is_alive(self, timeout_s: float = 0.1) -> bool:
        """Return True if the writer lives, is not STOPPED, and beat within ``timeout_s`` s."""
        if self._state.value == WriterState.STOPPED:
            return False
        age_ns = time.monotonic_ns() - self._heartbeat_ns.value
        if age_ns > timeout_s * 1e9:
            return False
        return pid_alive(int(self._writer_pid.value))

    def _copy(self, first: int, end: int) -> np.ndarray:
        """Copy records with seq in [first, end) out of the ring (no validity check)."""
        n = end - first
        out = np.empty(n, RECORD_DTYPE)
        if n == 0:
            return out
        dst = out.view(np.uint8).reshape(n, self._itemsize)
        cap = self._capacity
        i0 = first % cap
        k = min(n, cap - i0)
        dst[:k] = self._ring_u8[i0 : i0 + k]
        if k < n:
            dst[k:] = self._ring_u8[: n - k]
        return out

    def window(self, n: int, *, retries: int = 3) -> np.ndarray:
        """Return a copy of the last ``n`` records (fewer if fewer exist), oldest first.

        ``n`` is clipped to ``capacity - 1`` (one slot may be mid-write).

        Raises:
            RingOverrun: the writer lapped the copy on every one of ``1 + retries`` tries.
            ValueError: ``n`` is negative.
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        n = min(n, self._capacity - 1)
        for _ in range(retries + 1):
            w1 = self._write_count.value
            first = max(0, w1 - n)
            out = self._copy(first, w1)
            w2 = self._write_count.value
            if first > w2 - self._capacity:
                return out
        raise RingOverrun(
            f"writer lapped a {n}-record window {retries + 1} times (capacity {self._capacity})"
        )

    def latest(self) -> np.void | None:
        """Return a copy of the newest record, or None before the first commit.

        Raises:
            RingOverrun: see :meth:`window` (practically impossible for one record).
        """
        out = self.window(1)
        return out[0] if len(out) else None

    def since(self, seq: int, *, max_records: int | None = None) -> ReadResult:
        """Return the records with seq > ``seq`` (pass -1 for all available), oldest first.

        Records overwritten before or during the copy are left out and counted in ``lost``;
        the ones returned are always intact. Continue with ``since(result.last_seq)``.

        Args:
            seq: last seq the caller already has, or -1.
            max_records: return at most this many records (the oldest ones), or all if None.

        Raises:
            ValueError: ``max_records`` is negative.
        """
        if max_records is not None and max_records < 0:
            raise ValueError(f"max_records must be >= 0, got {max_records}")
        cap = self._capacity
        w1 = self._write_count.value
        first = max(int(seq) + 1, 0)
        if first >= w1:
            return ReadResult(np.empty(0, RECORD_DTYPE), 0, first - 1)
        lost = 0
        oldest = w1 - cap + 1
        if first < oldest:
            lost = oldest - first
            first = oldest
        end = w1 if max_records is None else min(w1, first + max_records)
        out = self._copy(first, end)
        valid_from = self._write_count.value - cap + 1
        if first < valid_from:
            k = min(valid_from - first, len(out))
            lost += k
            out = out[k:]
        return ReadResult(out, lost, end - 1)

    # ------------------------------------------------------------------ status block

    def write_status(self, status: dict[str, Any]) -> int:
        """*Writer*: publish the loop's state as JSON (seqlock); return its version.

        Raises:
            ValueError: the JSON exceeds the block (64 KiB) or holds NaN/inf.
        """
        self._require_writer()
        data = json.dumps(status, allow_nan=False, separators=(",", ":")).encode()
        if len(data) > STATUS_CAPACITY:
            raise ValueError(f"status is {len(data)} bytes, capacity {STATUS_CAPACITY}")
        seq = self._status_seq.value
        self._status_seq.value = seq + 1 + (seq & 1)  # odd
        off = STATUS_OFFSET + _S["payload"]
        self._buf[off : off + len(data)] = data
        self._status_length.value = len(data)
        version = self._status_version.value + 1
        self._status_version.value = version
        self._status_seq.value = self._status_seq.value + 1  # even
        return int(version)

    @property
    def status_version(self) -> int:
        """Version of the newest published status (0: none yet)."""
        return int(self._status_version.value)

    def read_status(self, *, retries: int = 50) -> dict[str, Any] | None:
        """The newest published status (None if none yet or it stayed torn)."""
        off = STATUS_OFFSET + _S["payload"]
        for _ in range(retries):
            s1 = self._status_seq.value
            if s1 & 1:
                time.sleep(20e-6)
                continue
            n = min(self._status_length.value, STATUS_CAPACITY)
            data = bytes(self._buf[off : off + n])
            if self._status_seq.value == s1:
                if n == 0:
                    return None
                return json.loads(data)
        return None

    # ------------------------------------------------------------------ commands

    def send_command(self, payload: dict[str, Any]) -> int:
        """Write ``payload`` as JSON into the command block; return its version.

        Safe from several threads and processes at once (flock + thread lock). A command the
        loop has not read yet is replaced by the next one; :meth:`wait_applied` then reports
        :data:`~server.protocol.layout.ACK_SUPERSEDED` for it.

        Raises:
            TypeError: ``payload`` is not a dict or is not JSON-serialisable.
            ValueError: the JSON exceeds 64 KiB, or contains NaN/inf.
            ShmError: the segment is closed.
        """
        if not isinstance(payload, dict):
            raise TypeError(f"payload must be a dict, got {type(payload).__name__}")
        data = json.dumps(payload, allow_nan=False, separators=(",", ":")).encode()
        if len(data) > CMD_PAYLOAD_CAPACITY:
            raise ValueError(f"command is {len(data)} bytes, capacity {CMD_PAYLOAD_CAPACITY}")
        shm = self._require_open()
        with self._send_lock:
            fcntl.flock(shm._fd, fcntl.LOCK_EX)
            try:
                seq = self._cmd_seq.value
                if seq & 1:  # a sender died mid-write: restore an even count first
                    seq += 1
                self._cmd_seq.value = seq + 1  # odd: write in progress
                version = self._cmd_version.value + 1
                off = _C["payload"]
                self._buf[off : off + len(data)] = data
                self._cmd_length.value = len(data)
                self._cmd_version.value = version
                self._cmd_seq.value = seq + 2  # even: consistent
            finally:
                fcntl.flock(shm._fd, fcntl.LOCK_UN)
        return int(version)

    def command_pending(self) -> bool:
        """*Loop side*: a command newer than the last one read is waiting (one compare)."""
        return self._cmd_version.value != self._seen_version

    def poll_command(self, *, retries: int = 8) -> tuple[int, dict[str, Any]] | None:
        """*Loop side*: return ``(version, payload)`` of a command newer than the last seen one.

        Costs one 8-byte compare when nothing is new. A read torn by a concurrent sender is
        retried up to ``retries`` times, then given up until the next call (returns None).

        Raises:
            CommandDecodeError: the payload is not a JSON object (the version is then marked
                seen; ack it with an error status).
        """
        if self._cmd_version.value == self._seen_version:
            return None
        off = _C["payload"]
        for _ in range(retries + 1):
            s1 = self._cmd_seq.value
            if s1 & 1:
                continue
            version = self._cmd_version.value
            length = self._cmd_length.value
            if length > CMD_PAYLOAD_CAPACITY:
                continue
            data = bytes(self._buf[off : off + length])
            if self._cmd_seq.value == s1:
                break
        else:
            return None
        self._seen_version = version
        try:
            payload = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CommandDecodeError(version, f"invalid JSON: {exc}") from None
        if not isinstance(payload, dict):
            raise CommandDecodeError(version, "payload is not a JSON object")
        return int(version), payload

    def ack_command(self, version: int, status: int = ACK_OK, message: str = "") -> None:
        """*Loop side*: publish that command ``version`` was handled with ``status``.

        Args:
            version: version returned by :meth:`poll_command`.
            status: :data:`~server.protocol.layout.ACK_OK` (0) or a positive error code.
            message: human-readable detail, truncated to 512 bytes of UTF-8.
        """
        data = message.encode()[:ACK_MESSAGE_CAPACITY]
        slot = _C["acks"] + (version % ACK_HISTORY) * _ACK_STRIDE
        seq = self._ack_seq.value
        self._ack_seq.value = seq + 1  # odd
        self._header_u64(slot + _ACK["version"]).value = version
        ctypes.c_int32.from_buffer(self._buf, slot + _ACK["status"]).value = status
        ctypes.c_uint32.from_buffer(self._buf, slot + _ACK["length"]).value = len(data)
        m = slot + _ACK["message"]
        self._buf[m : m + len(data)] = data
        ctypes.c_int32.from_buffer(self._buf, _C["applied_status"]).value = status
        ctypes.c_uint32.from_buffer(self._buf, _C["applied_length"]).value = len(data)
        m = _C["applied_message"]
        self._buf[m : m + len(data)] = data
        self._applied_version.value = version
        self._ack_seq.value = seq + 2  # even

    def _header_u64(self, offset: int) -> ctypes.c_uint64:
        return ctypes.c_uint64.from_buffer(self._buf, offset)

    @property
    def applied_version(self) -> int:
        """Version of the newest command the loop acknowledged (0 if none)."""
        return int(self._applied_version.value)

    def _read_ack(self, version: int) -> tuple[int, int, str] | None:
        """Return (applied_version, status, message) for ``version`` if consistent, else None."""
        s1 = self._ack_seq.value
        if s1 & 1:
            return None
        applied = self._applied_version.value
        slot = _C["acks"] + (version % ACK_HISTORY) * _ACK_STRIDE
        slot_version = self._header_u64(slot + _ACK["version"]).value
        status = ctypes.c_int32.from_buffer(self._buf, slot + _ACK["status"]).value
        length = min(
            ctypes.c_uint32.from_buffer(self._buf, slot + _ACK["length"]).value,
            ACK_MESSAGE_CAPACITY,
        )
        m = slot + _ACK["message"]
        raw = bytes(self._buf[m : m + length])
        if self._ack_seq.value != s1:
            return None
        if slot_version != version:
            return applied, ACK_SUPERSEDED, f"superseded: newest applied version is {applied}"
        return applied, status, raw.decode(errors="replace")

    def wait_applied(self, version: int, timeout_s: float = 1.0) -> tuple[int, str]:
        """Wait until the loop has acknowledged command ``version``; return (status, message).

        Polls every ~100 µs, so it returns well within 1 ms of the ack. A command replaced
        by a newer one before the loop read it gives ``(ACK_SUPERSEDED, ...)``.

        Raises:
            TimeoutError: no ack for ``version`` or later within ``timeout_s`` s (the message
                says whether the writer is alive).
        """
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            if self._applied_version.value >= version:
                got = self._read_ack(version)
                if got is not None:
                    return got[1], got[2]
            if time.monotonic_ns() > deadline:
                alive = "alive" if self.is_alive() else "not alive"
                raise TimeoutError(
                    f"command version {version} not applied within {timeout_s} s "
                    f"(writer {alive}, applied version {self.applied_version})"
                )
            time.sleep(100e-6)

    # ------------------------------------------------------------------ lifecycle

    def _require_open(self) -> SharedMemory:
        if self._shm is None:
            raise ShmError(f"segment {self._name!r} is closed")
        return self._shm

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._shm is None

    def close(self, *, unlink: bool | None = None) -> None:
        """Unmap the segment; safe to call twice.

        The writer marks the segment STOPPED first and, by default, unlinks it.

        Args:
            unlink: remove the segment name; default True for the writer, False for readers.
        """
        shm = self._shm
        if shm is None:
            return
        if unlink is None:
            unlink = self._owner
        if self._owner:
            self._state.value = WriterState.STOPPED
            self._heartbeat_ns.value = time.monotonic_ns()
        self._shm = None
        # drop every export of shm.buf before unmapping
        for attr in (
            "_header", "_write_count", "_heartbeat_ns", "_writer_pid", "_state", "_fault",
            "_cmd_seq", "_cmd_version", "_cmd_length", "_ack_seq", "_applied_version",
            "_status_seq", "_status_version", "_status_length",
            "_ring_u8", "_buf",
        ):  # fmt: skip
            setattr(self, attr, None)
        if unlink:
            try:
                _unlink_shm(shm)
            except FileNotFoundError:
                pass
        shm.close()

    def unlink(self) -> None:
        """Remove the segment name now (mapped views stay valid until closed)."""
        _unlink_shm(self._require_open())

    def __del__(self) -> None:
        # release our views before SharedMemory.__del__ tries to unmap (else BufferError)
        if getattr(self, "_shm", None) is not None:
            try:
                self.close()
            except Exception:  # noqa: BLE001 - nothing to report to in a finaliser
                pass

    def __enter__(self) -> StateSegment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        role = "writer" if self._owner else "reader"
        if self._shm is None:
            return f"<StateSegment {self._name!r} {role} closed>"
        return (
            f"<StateSegment {self._name!r} {role} capacity={self._capacity} "
            f"write_count={self.write_count}>"
        )
