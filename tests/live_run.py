"""The suite's one long live run: a 60 s recording of the real system with a Foxglove client
streaming 30 s of it, made in a process of its own while the other tests run, and checked
by the tests that need it (``tests/server/recording/test_open_recordings.py``, the stream
test of ``tests/server/api/test_foxglove.py``, marked ``live_run``).

Both checks wait on the wall clock (120 000 samples take 60 s at 2 kHz, whatever the
machine): run inside a test, they held a worker idle for 95 s.  So the session starts this
run as soon as a worker has collected a test marked ``live_run`` (``tests/conftest.py``),
and the consumers, handed out after the long modules, find it finished:

    run = live_result()            # waits for the run (starts it if nobody has)
    run.path, run.ring, run.stop   # the recording, every record the loop committed, its stop answer

What runs is the real system: ``sealab control`` on the simulator (fig4b), the app around it
(FastAPI ``TestClient``) with its recorder process, the Foxglove server on the same hub, the
node Foxglove client from the ecosystem, and a second reader of the segment collecting every
record as the loop commits it (the run is longer than the ring's 32.8 s).

The run's folder is ``$SEALAB_TEST_LIVE_RUN`` (made by the session, in its log folder):
``started`` (made by whoever starts it, exclusively), ``pid``, then ``result.json`` and the
files it names, or ``error.txt``.  ``python -m tests.live_run FOLDER`` makes it.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

LIVE_RUN_ENV = "SEALAB_TEST_LIVE_RUN"
LIVE_S = 60.0
"""Length of the live recording, s (the issue's check: a 60 s live recording, every value of
every sample equal to the shared-memory record it came from)."""
LIVE_SAMPLES = int(LIVE_S * 2000)
STREAM_S = 30.0
"""How long the full-rate Foxglove client listens, s (the issue's check: 30 s, no seq gap)."""
RUN_TIMEOUT_S = 240.0
"""How long a consumer waits for the run (it takes about 70 s), s."""
CONSUMERS = ("tests/server/recording/test_open_recordings.py",
             "tests/server/api/test_foxglove.py::test_every_record_at_full_rate")
"""Node ids (prefixes) of the tests that use the run: collected, they start it."""


@dataclass
class LiveRun:
    """What the run made (see the module docstring)."""

    folder: Path
    name: str  #: the recording's name
    path: Path  #: the recording (MCAP)
    recordings_dir: Path  #: the folder it is in (an app on it serves it)
    records: np.ndarray  #: every record the loop committed during the run, in seq order (RECORD_DTYPE)
    lost: int  #: records the collector missed (0 expected)
    stop: dict[str, Any]  #: POST /api/recordings/stop's answer
    fox: dict[str, Any]
    """The Foxglove part: ``skipped`` (why, without node: None if it ran), ``window``
    (records in 30 s), ``tick_rate_hz``, ``lost``, ``clock_offset_ns``, and the node client's
    summaries ``full`` and ``decimated`` (``{rate: summary}``) of ``full.jsonl`` and
    ``dec<rate>.jsonl`` in :attr:`folder`."""

    @property
    def ring(self) -> dict[int, Any]:
        """seq -> the loop's record (a numpy void)."""
        return {int(q): r for q, r in zip(self.records["seq"].tolist(), self.records)}

    def by_seq(self, seqs: np.ndarray) -> np.ndarray:
        """The collected records of ``seqs`` (each must have been collected)."""
        from tests.ring_helpers import records_by_seq

        return records_by_seq(self.records, seqs, self.lost)


# -- the run (in its own process) ------------------------------------------------------------

def make(folder: Path) -> None:
    """Make the run into ``folder``: result.json last (its presence means done)."""
    from server.api.foxglove_live import FoxgloveLive
    from server.api.foxglove_live.bridge import DECIMATED_RATES_HZ, RECORD_TOPIC, decimated_topic
    from server.testing.waiting import wait_until
    from tests.foxglove_helpers import FoxgloveNode, node_missing
    from tests.ring_helpers import RingCollector
    from tests.state_helpers import api_rig, ok

    no_node = node_missing()  # without node the recording is made, the stream test skips
    with api_rig(folder / "recordings") as rig:
        tc, seg = rig.tc, rig.hub.seg
        fox = FoxgloveLive(port=0)
        fox.start(rig.hub, rig.app.state.lease)
        try:
            ok(tc.post("/api/presets/fig4b", json={}), "preset fig4b (the signals move)")
            topics = [RECORD_TOPIC, *(decimated_topic(r) for r in DECIMATED_RATES_HZ)]
            # 1 s of history: the recorder and the bridge send from where their readers were
            with RingCollector(seg.name, history=2000) as collected, contextlib.ExitStack() as stack:
                fx = None if no_node else stack.enter_context(FoxgloveNode(fox.url))
                if fx is not None:
                    assert fx.first["event"] == "ready", fx.first
                    for t in topics:
                        fx.cmd("subscribe", topic=t)
                w0 = seg.write_count
                name = ok(tc.post("/api/recordings/start", json={"name": "live open", "notes": "open format"}))["name"]

                def samples() -> int:
                    listed = {x["name"]: x for x in tc.get("/api/recordings").json()["recordings"]}
                    return int(listed.get(name, {}).get("samples") or 0)

                window = int(STREAM_S * seg.tick_rate_hz)
                fox_part: dict[str, Any] = {"skipped": no_node, "window": window, "tick_rate_hz": seg.tick_rate_hz}
                if fx is not None:
                    wait_until(lambda: seg.write_count - w0 >= window, timeout_s=STREAM_S + 30,
                               what=f"{STREAM_S:g} s of records", describe=lambda: seg.write_count - w0)
                    fox_part["full"] = fx.cmd("unsubscribe", topic=RECORD_TOPIC, out=str(folder / "full.jsonl"))
                    fox_part["decimated"] = {
                        str(rate): fx.cmd("unsubscribe", topic=decimated_topic(rate),
                                          out=str(folder / f"dec{rate}.jsonl")) for rate in DECIMATED_RATES_HZ}
                wait_until(lambda: samples() >= LIVE_SAMPLES // 2, timeout_s=LIVE_S + 30,
                           what="half the samples recorded", describe=lambda: tc.get("/api/recordings").json())
                ok(tc.patch("/api/params", json={"set": {"position.rho_Nm": 0.023}}))
                ok(tc.post("/api/recordings/annotate", json={"text": "halfway"}))
                wait_until(lambda: samples() >= LIVE_SAMPLES, timeout_s=LIVE_S + 30, what="all the samples recorded",
                           describe=lambda: tc.get("/api/recordings").json())
                stop = ok(tc.post("/api/recordings/stop"))
            fox_part.update(lost=fox.lost, clock_offset_ns=fox.clock_offset_ns)
        finally:
            fox.stop()
    np.save(folder / "records.npy", collected.records)
    result = {"name": name, "lost": collected.lost, "stop": stop, "fox": fox_part}
    (folder / "result.json.part").write_text(json.dumps(result))
    os.replace(folder / "result.json.part", folder / "result.json")


def main(argv: list[str] | None = None) -> int:
    folder = Path((argv if argv is not None else sys.argv[1:])[0])
    import signal

    from tests import leakcheck_plugin

    # SIGTERM (the session ended first) unwinds: the control and recorder processes are stopped
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    leakcheck_plugin.use_log_dir(folder / "logs")  # the output of what it starts, kept with it
    try:
        make(folder)
    except BaseException:  # noqa: BLE001 - written for the consumers, then re-raised
        (folder / "error.txt").write_text(traceback.format_exc())
        raise
    return 0


# -- starting it and waiting for it (in the test session) --------------------------------------

def folder_of_session() -> Path | None:
    """The run's folder for this session (None outside a session that set it up)."""
    value = os.environ.get(LIVE_RUN_ENV)
    return Path(value) if value else None


_started: list[Any] = []  #: the run's process, where this process started it


def started_here() -> bool:
    """This process started the run."""
    return bool(_started)


def start(folder: Path) -> bool:
    """Start the run into ``folder`` unless someone has; True if this call started it."""
    from tests.loop_helpers import popen_logged

    folder.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(folder / "started", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    os.close(fd)
    proc = popen_logged([sys.executable, "-m", "tests.live_run", str(folder)], "live-run",
                        cwd=str(Path(__file__).resolve().parents[1]))
    _started.append(proc)  # reaped by stop_run (or when this process ends)
    (folder / "log").write_text(str(proc.log_path))
    (folder / "pid.part").write_text(str(proc.pid))
    os.replace(folder / "pid.part", folder / "pid")  # whole, for a reader in another process
    return True


def _log_tail(folder: Path, n_lines: int = 40) -> str:
    try:
        log = Path((folder / "log").read_text())
        return f"{log}:\n" + "\n".join(log.read_text(errors="replace").splitlines()[-n_lines:])
    except OSError as exc:
        return f"(no output: {exc})"


def _pid_alive(folder: Path) -> bool:
    """The run's process still runs (not ended, not a zombie waiting for its parent)."""
    try:
        pid = int((folder / "pid").read_text())
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (OSError, ValueError):
        return False
    return stat.rpartition(")")[2].split()[0] not in ("Z", "X")


def live_result(timeout_s: float = RUN_TIMEOUT_S) -> LiveRun:
    """The session's run, waiting for it (starting it first if nobody has: outside a session
    that set up a folder, in a fresh temporary one)."""
    import tempfile

    from server.testing.waiting import wait_until

    folder = folder_of_session()
    if folder is None:
        folder = Path(tempfile.mkdtemp(prefix="sealab-live-run-"))
        os.environ[LIVE_RUN_ENV] = str(folder)
    start(folder)

    def finished() -> bool:
        if (folder / "result.json").exists() or (folder / "error.txt").exists():
            return True
        return (folder / "pid").exists() and not _pid_alive(folder)  # ended without a word

    wait_until(finished, timeout_s=timeout_s, what="the live run (tests/live_run.py) finished",
               describe=lambda: _log_tail(folder))
    if not (folder / "result.json").exists():
        err = (folder / "error.txt").read_text() if (folder / "error.txt").exists() else "(no error written)"
        raise AssertionError(f"the live run failed:\n{err}\n{_log_tail(folder)}")
    result = json.loads((folder / "result.json").read_text())
    rec_dir = folder / "recordings"
    return LiveRun(folder=folder, name=result["name"], path=rec_dir / result["name"], recordings_dir=rec_dir,
                   records=np.load(folder / "records.npy"), lost=int(result["lost"]), stop=result["stop"],
                   fox=result["fox"])


def stop_run(folder: Path, timeout_s: float = 30.0) -> None:
    """End the run if it still runs (the session is over): SIGTERM (it stops what it
    started), then SIGKILL after ``timeout_s`` s."""
    import signal
    import time

    for proc in _started:
        proc.poll()
    if not _pid_alive(folder):
        return
    pid = int((folder / "pid").read_text())
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for proc in _started:
            proc.poll()
        if not _pid_alive(folder):
            return
        time.sleep(0.1)
    os.kill(pid, signal.SIGKILL)
    for proc in _started:
        proc.wait()


def remove_data(folder: Path) -> None:
    """Remove what the run made but its logs and result.json."""
    import shutil

    shutil.rmtree(folder / "recordings", ignore_errors=True)
    for path in [folder / "records.npy", *folder.glob("*.jsonl")]:
        path.unlink(missing_ok=True)


if __name__ == "__main__":
    raise SystemExit(main())
