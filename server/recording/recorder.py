"""The recorder: drains the shared-memory ring into an MCAP file, every 2 kHz sample.

Two run forms, same code:

(a) in-process, a background thread::

        rec = Recorder("sealab", "recordings/run.mcap", name="step test",
                       metadata={"plant": {...}, "controller": {...}}, config=scenario_dict)
        rec.start()
        rec.log_event("param", {"controller.position.rho_Nm": 0.05})
        ...
        summary = rec.stop()          # drains what the writer wrote until now, then closes

(b) a subprocess, so recording never competes with the web server for the GIL
    (:func:`run_recorder_process`, started as a hidden subcommand of the command line)::

        python -m server.cli _recorder --shm sealab --out recordings/run.mcap [--name N]
               [--notes TEXT] [--metadata JSON|@file] [--config JSON|@file] [--backlog]

    stdin takes JSON lines: ``{"channel": "command", "payload": {...}, "t_ns": 123}`` logs an
    event (``t_ns`` optional, CLOCK_MONOTONIC ns); ``{"op": "status"}`` asks for a status
    line; ``{"op": "stop"}`` stops. stdout answers with JSON lines ``{"event": "started" |
    "status" | "stopped" | "error", ...}``. SIGTERM, SIGINT and stdin EOF stop cleanly;
    SIGKILL is the crash case (see :func:`server.recording.mcap_io.recover`). :class:`RecorderProcess`
    drives this form from Python.

Durability: the chunk in progress is closed, written and fsync'ed at least every
``flush_interval_s`` (:data:`FLUSH_INTERVAL_S`, 0.3 s), so a crash loses at most that plus one
poll period.  (0.3 s rather than 0.25 s: a longer chunk compresses better, 0.5 B per sample
against 0.25 s, measured, and the kill -9 loss stays well under the 0.5 s bound.)
Drops are counted from :meth:`StateSegment.since`'s ``lost`` and from seq continuity; they
are logged on ``/sealab/recorder`` and in the final ``sealab.summary`` metadata record.
The file format is described in :mod:`server.recording.mcap_io`.

Exceptions: :class:`RecorderError`; :class:`~server.ipc.shm.SegmentNotFound` from ``start``.
"""

from __future__ import annotations

import collections
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Any

import numpy as np

from server.ipc.shm import SegmentNotFound, ShmError, StateSegment
from server.protocol.layout import LAYOUT_HASH, LAYOUT_VERSION
from server.recording.mcap_io import FORMAT, RecordingError, RecordingWriter, topic_for
from server.settings import PACKAGE_ROOT

__all__ = ["FLUSH_INTERVAL_S", "RECORDER_COMMAND", "Recorder", "RecorderError", "RecorderProcess",
           "run_recorder_process"]

FLUSH_INTERVAL_S: float = 0.3
"""Default chunk length of a recording, s: the chunk in progress is closed, written and
fsync'ed at least this often."""

RECORDER_COMMAND = ("-m", "server.cli", "_recorder")
"""How the subprocess form is started (after the Python executable): the command line's
hidden ``_recorder`` subcommand, which calls :func:`run_recorder_process`."""

REPO = PACKAGE_ROOT  # git describes the checkout; PYTHONPATH and cwd of the subprocess


class RecorderError(RuntimeError):
    """The recorder is in the wrong state for the call, or its process misbehaved."""


def _software_version() -> str:
    try:
        return importlib_metadata.version("sealab")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, timeout=2.0, check=False,
        )
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=2.0, check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    commit = out.stdout.strip()
    return commit + ("-dirty" if commit and dirty.stdout.strip() else "")


class Recorder:
    """Records the state ring of segment ``segment_name`` into the MCAP file ``path``.

    Args:
        segment_name: shared-memory segment of the control process.
        path: output ``.mcap`` file (parent directories are created).
        name: human name of the recording.
        notes: free text.
        metadata: plant and controller parameters etc. (nested dicts allowed), written as
            the ``sealab.parameters`` metadata record.
        config: experiment configuration (``Scenario.to_dict()`` plus ``t0_s``), written
            as the ``config.json`` attachment; :mod:`server.analysis.report` reads it.
        backlog: also record the records already in the ring at start (the oldest still
            readable); default: start with the next record written.
        flush_interval_s: close the chunk and fsync at least this often, s (≤ 0.5).
        poll_interval_s: sleep between ring polls when idle, s.
        plot_rate_hz: accepted for compatibility and ignored (every record is on the
            full-rate ``/sealab/records`` channel; the decimated plot channel is gone).
        tf_rate_hz: rate of the FrameTransform channels, Hz.

    Not safe to share between processes; :meth:`log_event` and :meth:`status` may be called
    from any thread.
    """

    def __init__(
        self,
        segment_name: str,
        path: str | os.PathLike[str],
        *,
        name: str = "",
        notes: str = "",
        metadata: Mapping[str, Any] | None = None,
        config: Mapping[str, Any] | None = None,
        backlog: bool = False,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        poll_interval_s: float = 0.005,
        plot_rate_hz: float = 100.0,
        tf_rate_hz: float = 50.0,
        max_batch: int = 8192,
    ) -> None:
        if not 0 < flush_interval_s <= 0.5:
            raise ValueError(f"flush_interval_s must be in (0, 0.5], got {flush_interval_s}")
        self.segment_name = segment_name
        self.path = Path(path)
        self.name = name
        self.notes = notes
        self.metadata = dict(metadata or {})
        self.config = dict(config) if config is not None else None
        self.backlog = backlog
        self.flush_interval_s = float(flush_interval_s)
        self.poll_interval_s = float(poll_interval_s)
        self.plot_rate_hz = plot_rate_hz
        self.tf_rate_hz = tf_rate_hz
        self.max_batch = int(max_batch)
        self._seg: StateSegment | None = None
        self._writer: RecordingWriter | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._signalled = False  # set by stop_on_signal, seen by run()
        self._events: collections.deque[tuple[str, bytes, int]] = collections.deque()
        self._state = "new"  # new → running → stopped
        self._error: BaseException | None = None
        self._last_seq = -1
        self._stop_target = -1
        self.samples = 0
        self.drops = 0
        self.events_logged = 0
        self.first_seq = -1
        self.first_t_ns = 0
        self.last_t_ns = 0
        self._drop_log: list[tuple[int, int]] = []
        self._bytes = 0
        self._summary: dict[str, Any] | None = None

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Attach to the segment and write the file's start (header, channels, metadata).

        Called by :meth:`start`; call it directly only with :meth:`run`.

        Raises:
            SegmentNotFound: the control process's segment does not exist.
            LayoutMismatch: the segment was written by code with another record layout.
            RecorderError: already opened.
        """
        if self._state != "new":
            raise RecorderError(f"recorder is {self._state}; make a new one")
        seg = StateSegment.attach(self.segment_name)
        try:
            h = seg.header()
            offset = int(h["start_time_ns"]) - int(h["start_monotonic_ns"])
            self.path.parent.mkdir(parents=True, exist_ok=True)
            writer = RecordingWriter(
                self.path, clock_offset_ns=offset, tick_rate_hz=seg.tick_rate_hz,
                plot_rate_hz=self.plot_rate_hz, tf_rate_hz=self.tf_rate_hz,
            )
            wc = seg.write_count
            self._last_seq = max(-1, wc - seg.capacity) if self.backlog else wc - 1
            info = {
                "name": self.name, "notes": self.notes,
                "software": f"sealab {_software_version()}", "git_commit": _git_commit(),
                "host": socket.gethostname(), "platform": platform.platform(),
                "python": platform.python_version(),
                "start_time_ns": time.time_ns(), "start_monotonic_ns": time.monotonic_ns(),
                "clock_offset_ns": offset,
                "time_base": "log_time = publish_time = record t_ns + clock_offset_ns (wall clock ns), "
                             "t_ns (CLOCK_MONOTONIC ns) in the record; an event's publish_time = its t_ns",
                "segment": self.segment_name, "segment_start_time_ns": int(h["start_time_ns"]),
                "segment_start_monotonic_ns": int(h["start_monotonic_ns"]),
                "writer_pid": int(h["writer_pid"]), "tick_rate_hz": seg.tick_rate_hz,
                "ring_capacity": seg.capacity, "layout_version": LAYOUT_VERSION,
                "layout_hash": LAYOUT_HASH, "format": FORMAT, "first_seq_requested":
                self._last_seq + 1, "flush_interval_s": self.flush_interval_s,
            }
            writer.start(info, self.metadata, self.config)
            writer.flush()
        except BaseException:
            seg.close()
            raise
        self._seg, self._writer = seg, writer
        self._bytes = writer.bytes_written
        self._state = "running"

    def start(self) -> None:
        """Open (see :meth:`open`) and record in a background thread until :meth:`stop`."""
        self.open()
        self._thread = threading.Thread(target=self._run_guarded, name="sealab-recorder",
                                        daemon=True)
        self._thread.start()

    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # noqa: BLE001 - reported by status() and stop()
            self._error = exc

    def request_stop(self) -> None:
        """Ask the loop to stop after draining what the writer wrote until now (no wait)."""
        if self._seg is not None and not self._stop.is_set():
            self._stop_target = self._seg.write_count - 1
        self._stop.set()

    def stop_on_signal(self) -> None:
        """:meth:`request_stop` for a signal handler: only sets a flag, which :meth:`run` sees
        within ``poll_interval_s``.  A handler runs in the main thread between two bytecodes,
        possibly inside ``threading.Event.wait`` while it holds the event's lock; the
        ``Event.set`` of :meth:`request_stop` would then wait for that lock forever (a
        recorder that ignored SIGTERM, seen in the test suite).  Takes no lock."""
        self._signalled = True

    def stop(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Stop: drain what the writer wrote until now, write the summary, close the file.

        Returns the final :meth:`status`. Safe to call twice.

        Raises:
            RecorderError: the recording thread failed (the cause is chained), or did not
                finish within ``timeout_s``.
        """
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RecorderError(f"recorder thread did not stop within {timeout_s} s")
        if self._error is not None:
            raise RecorderError(f"recording failed: {self._error!r}") from self._error
        return self.status()

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ API

    def log_event(self, channel: str, payload: Mapping[str, Any], t_ns: int | None = None) -> None:
        """Queue an event for channel ``channel`` (``"command"``, ``"param"``,
        ``"annotation"`` or another ``[a-z][a-z0-9_]*`` name → topic ``/sealab/<channel>``).

        Args:
            payload: JSON object (no NaN/inf), written as given.
            t_ns: CLOCK_MONOTONIC time of the event, ns; default now.

        Raises:
            RecordingError: bad or reserved channel name.
            TypeError, ValueError: payload is not a JSON-serialisable dict without NaN.
            RecorderError: the recorder is stopped.
        """
        topic_for(channel)
        if not isinstance(payload, Mapping):
            raise TypeError(f"payload must be a dict, got {type(payload).__name__}")
        data = json.dumps(dict(payload), separators=(",", ":"), allow_nan=False).encode()
        if self._state == "stopped":
            raise RecorderError("recorder is stopped")
        self._events.append((channel, data, time.monotonic_ns() if t_ns is None else int(t_ns)))

    @property
    def running(self) -> bool:
        """True between :meth:`open` and the end of the recording."""
        return self._state == "running"

    def status(self) -> dict[str, Any]:
        """Return ``{"path", "samples", "drops", "bytes", "duration_s", "running", ...}``.

        ``duration_s`` spans the recorded records' ``t_ns``; ``bytes`` is what reached the
        file; ``lag_records`` is how far the recorder is behind the writer.
        """
        seg = self._seg
        lag = 0
        writer_alive = False
        if seg is not None and not seg.closed:
            try:
                lag = max(0, seg.write_count - 1 - self._last_seq)
                writer_alive = seg.is_alive(0.5)
            except Exception:  # noqa: BLE001 - closed concurrently
                pass
        return {
            "path": str(self.path),
            "samples": self.samples,
            "drops": self.drops,
            "bytes": self._bytes,
            "duration_s": (self.last_t_ns - self.first_t_ns) / 1e9 if self.samples else 0.0,
            "running": self.running,
            "first_seq": self.first_seq,
            "last_seq": self._last_seq if self.samples else -1,
            "events": self.events_logged,
            "lag_records": lag,
            "writer_alive": writer_alive,
            "error": repr(self._error) if self._error is not None else None,
        }

    # ------------------------------------------------------------------ loop

    def run(self, stop: threading.Event | None = None) -> None:
        """Record in the calling thread until :meth:`request_stop` (or ``stop`` is set).

        Opens first if :meth:`open` was not called. Always closes the file (with its summary).
        """
        if self._state == "new":
            self.open()
        seg, writer = self._seg, self._writer
        assert seg is not None and writer is not None
        last_flush = time.monotonic()
        clean = False
        try:
            while True:
                if (self._signalled or (stop is not None and stop.is_set())) and not self._stop.is_set():
                    self.request_stop()
                stopping = self._stop.is_set()
                got = self._drain(seg, writer)
                self._write_events(writer)
                now = time.monotonic()
                if now - last_flush >= self.flush_interval_s:
                    writer.flush()
                    self._bytes = writer.bytes_written
                    last_flush = now
                if stopping and self._last_seq >= self._stop_target:
                    break
                if got == 0:
                    if stopping:
                        time.sleep(self.poll_interval_s)
                    else:
                        self._stop.wait(self.poll_interval_s)
            clean = True
        finally:
            self._finish(writer, seg, clean)

    def _drain(self, seg: StateSegment, writer: RecordingWriter) -> int:
        got = 0
        while True:
            res = seg.since(self._last_seq, max_records=self.max_batch)
            recs = res.records
            if res.lost:
                self._note_drop(writer, self._last_seq, res.lost)
            if len(recs):
                seq = recs["seq"].astype(np.int64)
                expected = self._last_seq + 1 + res.lost
                gap = int(seq[0]) - expected
                bad = np.nonzero(np.diff(seq) != 1)[0]
                if gap or len(bad):  # should never happen: since() is continuous
                    missing = gap + int(np.sum(np.diff(seq)[bad] - 1))
                    self._note_drop(writer, expected - 1, missing, kind="seq_gap")
                if self.samples == 0:
                    self.first_seq = int(seq[0])
                    self.first_t_ns = int(recs["t_ns"][0])
                self.last_t_ns = int(recs["t_ns"][-1])
                self.samples += len(recs)
                writer.add_records(recs)
                got += len(recs)
            self._last_seq = res.last_seq
            if len(recs) < self.max_batch:
                return got

    def _note_drop(self, writer: RecordingWriter, after_seq: int, count: int,
                   kind: str = "ring_overrun") -> None:
        self.drops += count
        self._drop_log.append((after_seq, count))
        writer.add_note({"event": "drop", "kind": kind, "after_seq": after_seq, "count": count},
                        time.monotonic_ns())

    def _write_events(self, writer: RecordingWriter) -> None:
        while self._events:
            channel, data, t_ns = self._events.popleft()
            writer.add_event(channel, data, t_ns)
            self.events_logged += 1

    def _finish(self, writer: RecordingWriter, seg: StateSegment, clean: bool) -> None:
        try:
            self._write_events(writer)
            summary = {
                "samples": self.samples, "drops": self.drops,
                "duration_s": (self.last_t_ns - self.first_t_ns) / 1e9 if self.samples else 0.0,
                "first_seq": self.first_seq, "last_seq": self._last_seq if self.samples else -1,
                "events": self.events_logged, "clean_stop": "true" if clean else "false",
                "drop_log": json.dumps(self._drop_log[:100]),
                "stop_time_ns": time.time_ns(),
            }
            self._summary = summary
            writer.finish(summary)
            self._bytes = self.path.stat().st_size
        finally:
            self._state = "stopped"
            seg.close()


# ---------------------------------------------------------------------- subprocess form


def _emit(out: IO[str], lock: threading.Lock, obj: Mapping[str, Any]) -> None:
    """One JSON line to the server; a server that has gone (closed pipe) is not an error:
    the recording is finished all the same."""
    with lock:
        try:
            out.write(json.dumps(obj, default=str) + "\n")
            out.flush()
        except (BrokenPipeError, ValueError):  # ValueError: the stream was closed
            pass


def _stdin_loop(rec: Recorder, out: IO[str], lock: threading.Lock) -> None:
    """Read JSON lines from stdin until EOF, then ask the recorder to stop."""
    try:
        for line in sys.stdin:
            line = line.strip()
            if not line:
                continue
            try:
                msg = json.loads(line)
                if not isinstance(msg, dict):
                    raise ValueError("not a JSON object")
                op = msg.get("op")
                if op == "status":
                    _emit(out, lock, {"event": "status", **rec.status()})
                elif op == "stop":
                    break
                elif op is None:
                    rec.log_event(str(msg["channel"]), msg.get("payload", {}), msg.get("t_ns"))
                else:
                    raise ValueError(f"unknown op {op!r}")
            except (ValueError, TypeError, KeyError, RecordingError, RecorderError) as exc:
                _emit(out, lock, {"event": "error", "message": f"{type(exc).__name__}: {exc}",
                                  "line": line[:200]})
    finally:
        rec.request_stop()


def run_recorder_process(*, shm: str, path: str | os.PathLike[str], name: str = "", notes: str = "",
                         metadata: Mapping[str, Any] | None = None, config: Mapping[str, Any] | None = None,
                         backlog: bool = False, flush_interval_s: float = FLUSH_INTERVAL_S,
                         wait_s: float = 0.0) -> int:
    """The subprocess form (see the module docstring): record segment ``shm`` into ``path``
    until stdin closes, ``{"op": "stop"}``, SIGTERM or SIGINT, talking JSON lines on
    stdin/stdout.  ``wait_s``: wait up to this long for the segment, s.  Returns the exit
    status: 0, 2 when it cannot start (reported on stdout), 1 after an error while recording."""
    out, lock = sys.stdout, threading.Lock()
    try:
        rec = Recorder(
            shm, path, name=name, notes=notes, metadata=metadata, config=config,
            backlog=backlog, flush_interval_s=flush_interval_s,
        )
    except (RecorderError, ValueError) as exc:
        _emit(out, lock, {"event": "error", "message": f"{type(exc).__name__}: {exc}"})
        return 2
    deadline = time.monotonic() + wait_s
    while True:
        try:
            rec.open()
            break
        except SegmentNotFound as exc:
            if time.monotonic() >= deadline:
                _emit(out, lock, {"event": "error", "message": str(exc)})
                return 2
            time.sleep(0.05)
        except (ShmError, OSError) as exc:  # layout mismatch, unwritable path, ...
            _emit(out, lock, {"event": "error", "message": f"{type(exc).__name__}: {exc}"})
            return 2

    def on_signal(signum: int, _frame: object) -> None:
        rec.stop_on_signal()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    threading.Thread(target=_stdin_loop, args=(rec, out, lock), daemon=True,
                     name="sealab-recorder-stdin").start()
    _emit(out, lock, {"event": "started", "pid": os.getpid(), **rec.status()})
    try:
        rec.run()
    except Exception as exc:  # noqa: BLE001 - reported on stdout, exit status 1
        _emit(out, lock, {"event": "error", "message": repr(exc), **rec.status()})
        return 1
    _emit(out, lock, {"event": "stopped", **rec.status()})
    return 0


class RecorderProcess:
    """Run and talk to the subprocess form (:func:`run_recorder_process`) from Python.

    Same keyword arguments as :class:`Recorder` for what the command line takes. The child
    is started by :meth:`start`, which waits for its ``started`` line.

    Raises (from :meth:`start`): :class:`RecorderError` with the child's message when it
    exits or reports an error before starting (e.g. no such segment).
    """

    def __init__(
        self,
        segment_name: str,
        path: str | os.PathLike[str],
        *,
        name: str = "",
        notes: str = "",
        metadata: Mapping[str, Any] | None = None,
        config: Mapping[str, Any] | None = None,
        backlog: bool = False,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        wait_s: float = 0.0,
        python: str = sys.executable,
    ) -> None:
        self.path = Path(path)
        self.argv = [python, *RECORDER_COMMAND, "--shm", segment_name, "--out",
                     str(self.path), "--name", name, "--notes", notes,
                     "--flush-interval", str(flush_interval_s), "--wait", str(wait_s)]
        if metadata is not None:
            self.argv += ["--metadata", json.dumps(metadata, default=str)]
        if config is not None:
            self.argv += ["--config", json.dumps(config, default=str)]
        if backlog:
            self.argv.append("--backlog")
        self.proc: subprocess.Popen[str] | None = None
        self._lines: collections.deque[dict[str, Any]] = collections.deque()
        self._cond = threading.Condition()
        self._last: dict[str, Any] = {}
        self._write_lock = threading.Lock()

    def start(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Start the child and return its ``started`` status line."""
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env, cwd=str(REPO), bufsize=1)
        threading.Thread(target=self._read_stdout, daemon=True).start()
        got = self._wait_for(("started", "error"), timeout_s)
        if got.get("event") != "started":
            self.proc.wait(timeout_s)
            raise RecorderError(f"recorder process failed to start: {got.get('message', got)}")
        return got

    def _read_stdout(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self._cond:
                self._lines.append(msg)
                self._last = msg
                self._cond.notify_all()
        with self._cond:
            self._lines.append({"event": "eof"})
            self._cond.notify_all()

    def _wait_for(self, events: tuple[str, ...], timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                while self._lines:
                    msg = self._lines.popleft()
                    if msg.get("event") in events or msg.get("event") == "eof":
                        return msg
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RecorderError(f"no {'/'.join(events)} line within {timeout_s} s")
                self._cond.wait(left)

    def _send(self, obj: Mapping[str, Any]) -> None:
        if self.proc is None or self.proc.stdin is None or self.proc.poll() is not None:
            raise RecorderError("recorder process is not running")
        with self._write_lock:
            self.proc.stdin.write(json.dumps(obj, allow_nan=False) + "\n")
            self.proc.stdin.flush()

    @property
    def pid(self) -> int:
        """Process id of the child."""
        if self.proc is None:
            raise RecorderError("not started")
        return self.proc.pid

    def log_event(self, channel: str, payload: Mapping[str, Any], t_ns: int | None = None) -> None:
        """Send an event line (see :meth:`Recorder.log_event`); ``t_ns`` default: now."""
        topic_for(channel)
        t = time.monotonic_ns() if t_ns is None else int(t_ns)
        self._send({"channel": channel, "payload": dict(payload), "t_ns": t})

    def status(self, timeout_s: float = 2.0) -> dict[str, Any]:
        """Ask the child for its :meth:`Recorder.status`."""
        self._send({"op": "status"})
        return self._wait_for(("status",), timeout_s)

    def stop(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Close the child's stdin (clean stop) and return its final ``stopped`` line, waiting up
        to ``timeout_s`` for it (s): the child first writes what it has not written yet, which
        on a loaded machine (a test suite under coverage beside it) took more than 10 s."""
        if self.proc is None:
            raise RecorderError("not started")
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        got = self._wait_for(("stopped", "error"), timeout_s)
        self.proc.wait(timeout_s)
        return got

    def terminate(self) -> None:
        """Send SIGTERM (a clean stop, like :meth:`stop`)."""
        if self.proc is not None:
            self.proc.terminate()

    def kill(self) -> None:
        """Send SIGKILL: the crash case; the file then needs :func:`~server.recording.mcap_io.recover`."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()

