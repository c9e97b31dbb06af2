"""Recorder figures on this machine, and the replay writer the tests and the bench use.

``bench_recorder(args)`` (``args.seconds``: length of each live run, s) measures and prints:

1. bytes per sample on disk of a live 2 kHz recording of realistic data (records of the
   ``fig5a`` preset: quasi-SMC chattering, a random disturbance; ``t_ns`` stamped live),
   recorded by the subprocess form, and the share of the lossless ``/sealab/records``
   channel alone;
2. drain rate: time for an in-process :class:`~server.recorder.Recorder` to drain a full
   65 535-record ring backlog into a file, samples/s;
3. crash loss: ``kill -9`` of the recording process during a live 2 kHz run, then
   :func:`~server.mcap_io.recover`; the records the writer had committed at the kill but the
   recovered file lacks, in seconds of data (worst of three kills).

The replay writer (``python -m server.bench_recorder replay --shm NAME --records F.npy
...``) is a real control-process stand-in: it creates the segment and commits the records of
an ``.npy`` file (RECORD_DTYPE) at a given rate; see :func:`replay_main`.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from server.layout import RECORD_DTYPE, WriterState
from server.shm import StateSegment

__all__ = ["ReplayWriter", "bench_recorder", "realistic_records", "replay_main"]

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------- replay writer


def replay_main(argv: Sequence[str] | None = None) -> int:
    """``replay``: create segment ``--shm`` and commit the records of ``--records``.

    Prints ``{"event": "ready"}`` once the segment exists; with ``--go`` waits for a line on
    stdin before writing. Commits at ``--rate`` records/s (paced on CLOCK_MONOTONIC, in
    catch-up bursts), ``seq`` set by the segment; ``--stamp-now`` overwrites ``t_ns`` with
    the commit time; ``--loop`` cycles the records forever. When the records run out it
    prints ``{"event": "done", "count": n}`` and keeps the segment until stdin closes or
    SIGTERM.
    """
    p = argparse.ArgumentParser(prog="python -m server.bench_recorder replay")
    p.add_argument("--shm", required=True)
    p.add_argument("--records", required=True, help=".npy file of RECORD_DTYPE records")
    p.add_argument("--rate", type=float, default=2000.0, help="records per second")
    p.add_argument("--tick-rate", type=float, default=2000.0, help="declared in the header, Hz")
    p.add_argument("--capacity", type=int, default=65536)
    p.add_argument("--go", action="store_true")
    p.add_argument("--loop", action="store_true")
    p.add_argument("--stamp-now", action="store_true")
    args = p.parse_args(argv)
    data = np.load(args.records)
    if data.dtype != RECORD_DTYPE:
        raise SystemExit(f"{args.records}: dtype does not match RECORD_DTYPE")
    data = np.ascontiguousarray(data)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    seg = StateSegment.create(args.shm, args.tick_rate, capacity=args.capacity)
    try:
        seg.set_state(WriterState.RUNNING)
        print(json.dumps({"event": "ready", "pid": os.getpid()}), flush=True)
        if args.go:
            sys.stdin.readline()
        rec = seg.next_record()
        dst = ctypes.addressof(rec)
        src = data.ctypes.data
        size = RECORD_DTYPE.itemsize
        n_data = len(data)
        t0 = time.monotonic_ns()
        i = 0
        while not stop.is_set():
            due = int((time.monotonic_ns() - t0) * args.rate / 1e9) + 1
            if not args.loop:
                due = min(due, n_data)
            while i < due:
                ctypes.memmove(dst, src + (i % n_data) * size, size)
                if args.stamp_now:
                    rec.t_ns = time.monotonic_ns()
                seg.commit()
                i += 1
            if not args.loop and i >= n_data:
                break
            time.sleep(0.0005)
        print(json.dumps({"event": "done", "count": i}), flush=True)

        def wait_stdin() -> None:
            sys.stdin.read()
            stop.set()

        threading.Thread(target=wait_stdin, daemon=True).start()
        while not stop.wait(0.05):
            seg.touch()
    finally:
        seg.close()
    return 0


class ReplayWriter:
    """A replay writer process (see :func:`replay_main`) driven from Python.

    ``with ReplayWriter(name, records, rate=2000.0) as w: w.go(); ...; w.wait_done()``.
    """

    def __init__(self, shm: str, records: np.ndarray, *, rate: float = 2000.0,
                 capacity: int = 65536, loop: bool = False, stamp_now: bool = False,
                 tick_rate: float = 2000.0, go: bool = True) -> None:
        self._tmp = tempfile.NamedTemporaryFile(suffix=".npy", delete=False)
        self._tmp.close()
        np.save(self._tmp.name, np.ascontiguousarray(records, dtype=RECORD_DTYPE))
        argv = [sys.executable, "-m", "server.bench_recorder", "replay", "--shm", shm,
                "--records", self._tmp.name, "--rate", str(rate), "--capacity", str(capacity),
                "--tick-rate", str(tick_rate)]
        argv += ["--go"] * go + ["--loop"] * loop + ["--stamp-now"] * stamp_now
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env, cwd=str(REPO), bufsize=1)
        line = self.proc.stdout.readline()  # type: ignore[union-attr]
        if not line:
            self.close()
            raise RuntimeError("replay writer exited before creating the segment")
        self.name = shm

    def go(self) -> None:
        """Start writing (the writer was started with ``go=True``)."""
        self.proc.stdin.write("go\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]

    def wait_done(self, timeout_s: float = 60.0) -> int:
        """Wait until every record is committed; return the count."""
        result: list[str] = []
        stdout = self.proc.stdout
        assert stdout is not None
        t = threading.Thread(target=lambda: result.append(stdout.readline()), daemon=True)
        t.start()
        t.join(timeout_s)
        if not result or not result[0]:
            raise TimeoutError(f"replay writer not done within {timeout_s} s")
        return int(json.loads(result[0])["count"])

    def close(self) -> None:
        """Stop the writer (its segment is unlinked) and remove the records file."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()
        Path(self._tmp.name).unlink(missing_ok=True)

    def __enter__(self) -> ReplayWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def realistic_records(preset: str = "fig5a", duration_s: float = 14.0) -> np.ndarray:
    """Records of a simulated preset (noisy floats: chattering, a random disturbance)."""
    from control_core.scenario import PRESETS, simulate
    from server.report import records_from_sim

    return records_from_sim(simulate(PRESETS[preset], duration_s=duration_s), seed=1)


# ---------------------------------------------------------------------- benchmark


def _fill(seg: StateSegment, data: np.ndarray, n: int) -> None:
    rec = seg.next_record()
    dst = ctypes.addressof(rec)
    data = np.ascontiguousarray(data)
    size = RECORD_DTYPE.itemsize
    for i in range(n):
        ctypes.memmove(dst, data.ctypes.data + (i % len(data)) * size, size)
        seg.commit()


def say(line: str) -> None:
    """A progress line, on stderr (stdout carries the figures, one JSON object with --json)."""
    print(line, file=sys.stderr, flush=True)


def bench_recorder(args: Any) -> dict[str, float]:
    """Measure the recorder's figures (see the module docstring), saying each on stderr;
    return them. Its files live in a temporary folder, removed however the bench ends."""
    seconds = float(getattr(args, "seconds", 5.0))
    tmpdir = Path(tempfile.mkdtemp(prefix="sealab-bench-rec-"))
    try:
        return _bench_recorder(seconds, tmpdir)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def _bench_recorder(seconds: float, tmpdir: Path) -> dict[str, float]:
    from server.mcap_io import RecordingWriter, load_recording, recover
    from server.recorder import Recorder, RecorderProcess

    out: dict[str, float] = {}
    data = realistic_records()
    tag = f"{os.getpid()}"

    # 1. bytes per sample, live 2 kHz, subprocess recorder
    path = tmpdir / "live.mcap"
    with ReplayWriter(f"sealab-brec-a-{tag}", data, rate=2000.0, loop=True, stamp_now=True) as w:
        w.go()
        rp = RecorderProcess(w.name, path, name="bench", metadata={"bench": True})
        rp.start()
        lag_max = 0
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            time.sleep(0.2)
            lag_max = max(lag_max, int(rp.status()["lag_records"]))
        final = rp.stop()
    size = path.stat().st_size
    out["live_samples"] = float(final["samples"])
    out["live_drops"] = float(final["drops"])
    out["bytes_per_sample"] = size / max(1, final["samples"])
    out["live_max_lag_records"] = float(lag_max)
    # the lossless channel alone: same records, plot/tf channels off
    recs = load_recording(path).records
    only = tmpdir / "records-only.mcap"
    wr = RecordingWriter(only, clock_offset_ns=0, tick_rate_hz=2000.0, plot_rate_hz=0, tf_rate_hz=0)
    wr.start({"bench": "records only"})
    for i in range(0, len(recs), 500):  # 0.25 s chunks, as the live recorder writes them
        wr.add_records(recs[i : i + 500])
        wr.flush(fsync=False)
    wr.finish({})
    out["records_channel_bytes_per_sample"] = only.stat().st_size / max(1, len(recs))
    say(f"live 2 kHz recording       {out['bytes_per_sample']:7.1f} B/sample  "
        f"({int(out['live_samples'])} samples, {int(out['live_drops'])} drops, "
        f"max lag {lag_max} records)")
    say(f"  lossless channel alone   {out['records_channel_bytes_per_sample']:7.1f} B/sample")

    # 2. drain of a full ring backlog, in-process recorder
    name = f"sealab-brec-b-{tag}"
    seg = StateSegment.create(name, 2000.0, capacity=65536)
    try:
        n = seg.capacity - 1
        _fill(seg, data, n)
        path = tmpdir / "backlog.mcap"
        rec = Recorder(name, path, backlog=True)
        t0 = time.perf_counter()
        rec.start()
        while rec.status()["samples"] < n and rec.running:
            time.sleep(0.001)
        t_drain = time.perf_counter() - t0
        final = rec.stop()
    finally:
        seg.close()
    out["drain_samples_per_s"] = n / t_drain
    out["backlog_bytes_per_sample"] = path.stat().st_size / n
    say(f"drain of a {n}-record backlog: {t_drain:.3f} s = "
        f"{out['drain_samples_per_s']:,.0f} samples/s ({final['drops']} drops)")

    # 3. kill -9 of the recording process
    losses = []
    for k in range(3):
        path = tmpdir / f"killed-{k}.mcap"
        with ReplayWriter(f"sealab-brec-c-{tag}-{k}", data, rate=2000.0, loop=True,
                          stamp_now=True) as w:
            w.go()
            rp = RecorderProcess(w.name, path)
            rp.start()
            time.sleep(max(1.0, seconds / 3) + 0.137 * k)
            reader = StateSegment.attach(w.name)
            try:
                rp.kill()
                written = reader.write_count
            finally:
                reader.close()
        res = recover(path, tmpdir / f"killed-{k}.recovered.mcap")
        lost_s = (written - 1 - res["last_seq"]) / 2000.0
        losses.append(lost_s)
    out["kill9_loss_s_max"] = max(losses)
    say("kill -9 loss               " + ", ".join(f"{x * 1e3:.0f} ms" for x in losses)
        + f"  (max {out['kill9_loss_s_max'] * 1e3:.0f} ms)")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m server.bench_recorder [--seconds S] [--json]`` or ``... replay ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "replay":
        return replay_main(argv[1:])
    p = argparse.ArgumentParser(prog="python -m server.bench_recorder")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from server.cli import print_figures

    print_figures(bench_recorder(args), as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
