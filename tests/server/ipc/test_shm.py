"""Tests of the shared-memory layout and segment (server.protocol.layout, server.ipc.shm), with real processes."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path

import numpy as np
import pytest

from server.ipc.shm import (
    CommandDecodeError,
    LayoutMismatch,
    RingOverrun,
    SegmentBusy,
    SegmentNotFound,
    ShmError,
    StateSegment,
)
from server.protocol.layout import (
    ACK_OK,
    ACK_SUPERSEDED,
    CMD_PAYLOAD_CAPACITY,
    FIELD_UNITS,
    HEADER_DTYPE,
    RECORD_DTYPE,
    RECORD_FIELDS,
    RecordStruct,
    WriterState,
    record_json_schema,
)
from server.testing.waiting import wait_until
from tests.leakcheck_plugin import test_segment_name

REPO = Path(__file__).resolve().parents[3]

WRITER_SCRIPT = """
import sys, time
from server.protocol.layout import WriterState
from server.ipc.shm import StateSegment
seg = StateSegment.create(sys.argv[1], capacity=int(sys.argv[2]))
seg.set_state(WriterState.RUNNING)
rec = seg.next_record()
print("ready", flush=True)
period = float(sys.argv[3])
n = 0
while True:
    # every field derived from the seq, so a torn record is detectable
    rec.t_ns = n
    rec.q_rad = float(n)
    rec.sigma = -float(n)
    seg.commit()
    n += 1
    if period > 0:
        time.sleep(period)
"""


def _python(code: str, *args: str, **popen_kwargs: object) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **popen_kwargs,  # type: ignore[arg-type]
    )


def _start_writer(
    name: str, capacity: int = 1024, period_s: float = 0.0005
) -> subprocess.Popen[str]:
    proc = _python(WRITER_SCRIPT, name, str(capacity), str(period_s))
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        err = proc.stderr.read() if proc.stderr else ""
        raise AssertionError(f"writer did not start: {line!r} {err}")
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
    proc.wait(timeout=10)
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def _remove(name: str) -> None:
    try:
        shm = SharedMemory(name)  # registers with the tracker; unlink() unregisters again
    except FileNotFoundError:
        return
    shm.close()
    shm.unlink()


@pytest.fixture
def name() -> Iterator[str]:
    seg_name = test_segment_name("shm")
    yield seg_name
    _remove(seg_name)


def _fill(rec: RecordStruct, n: int) -> None:
    rec.t_ns = n
    rec.q_rad = float(n)
    rec.sigma = -float(n)


def _consistent(records: np.ndarray) -> bool:
    seq = records["seq"].astype(np.int64)
    return bool(
        np.all(records["t_ns"] == seq)
        and np.all(records["q_rad"] == seq)
        and np.all(records["sigma"] == -seq)
        and np.all(np.diff(seq) == 1)
    )


# ---------------------------------------------------------------------- layout


def test_layout_units_cover_every_field() -> None:
    """test that every record field has a unit entry and a JSON-schema property."""
    assert list(FIELD_UNITS) == list(RECORD_DTYPE.names)
    schema = record_json_schema()
    assert list(schema["properties"]) == list(RECORD_DTYPE.names)
    assert schema["properties"]["q_rad"]["unit"] == "rad"
    assert schema["properties"]["seq"]["type"] == "integer"
    json.dumps(schema)


def test_layout_dtypes_are_aligned() -> None:
    """test that record and header fields sit at naturally aligned offsets."""
    for dtype in (RECORD_DTYPE, HEADER_DTYPE):
        for field, (sub, offset, *_) in dtype.fields.items():
            assert offset % sub.alignment == 0, field
    assert RECORD_DTYPE.itemsize % 8 == 0
    assert {f.name for f in RECORD_FIELDS} >= {"seq", "t_ns", "lateness_ns", "overruns"}


# ---------------------------------------------------------------------- records


def test_record_round_trip(name: str) -> None:
    """test that a committed record reads back field by field from an attached reader."""
    with StateSegment.create(name, 2000.0, capacity=64) as writer:
        rec = writer.next_record()
        assert math.isnan(rec.q_true_rad)  # float fields start NaN
        rec.t_ns = 123_456_789
        rec.t_s = 0.25
        rec.mode = 2
        rec.fault = 0x5
        rec.cmd_version = 7
        rec.q_rad = 0.125
        rec.tau_s_Nm = -3.5
        rec.lateness_ns = -12
        rec.overruns = 4
        assert writer.commit() == 0
        reader = StateSegment.attach(name)
        try:
            got = reader.latest()
            assert got is not None
            assert got["seq"] == 0 and got["t_ns"] == 123_456_789 and got["t_s"] == 0.25
            assert got["mode"] == 2 and got["fault"] == 5 and got["cmd_version"] == 7
            assert got["q_rad"] == 0.125 and got["tau_s_Nm"] == -3.5
            assert got["lateness_ns"] == -12 and got["overruns"] == 4
            assert math.isnan(got["q_true_rad"])
            assert reader.write_count == 1 and reader.capacity == 64
            assert reader.tick_rate_hz == 2000.0 and reader.writer_pid == os.getpid()
            assert not reader.is_writer and writer.is_writer
        finally:
            reader.close()


def test_latest_is_none_before_first_commit(name: str) -> None:
    """test that latest() returns None and window() is empty before any record."""
    with StateSegment.create(name, capacity=16) as seg:
        assert seg.latest() is None
        assert len(seg.window(10)) == 0
        assert len(seg.since(-1).records) == 0


def test_window_wraps_around(name: str) -> None:
    """test that window(n) returns the newest n records in order across the ring's wrap."""
    with StateSegment.create(name, capacity=16) as seg:
        rec = seg.next_record()
        for n in range(40):
            _fill(rec, n)
            seg.commit()
        w = seg.window(10)
        assert list(w["seq"]) == list(range(30, 40))
        assert _consistent(w)
        full = seg.window(1000)  # clipped to capacity - 1
        assert list(full["seq"]) == list(range(25, 40))
        assert _consistent(full)
        with pytest.raises(ValueError):
            seg.window(-1)


def test_since_counts_lost_records(name: str) -> None:
    """test that since(seq) returns only newer records and counts the overwritten ones as lost."""
    with StateSegment.create(name, capacity=16) as seg:
        rec = seg.next_record()
        for n in range(5):
            _fill(rec, n)
            seg.commit()
        res = seg.since(-1)
        assert list(res.records["seq"]) == [0, 1, 2, 3, 4] and res.lost == 0
        last = res.last_seq
        assert last == 4
        assert len(seg.since(last).records) == 0 and seg.since(last).last_seq == 4
        for n in range(5, 45):
            _fill(rec, n)
            seg.commit()
        res = seg.since(last)  # wants 5..44; ring holds the newest 15
        assert list(res.records["seq"]) == list(range(30, 45))
        assert res.lost == 25 and res.last_seq == 44
        assert _consistent(res.records)
        part = seg.since(39, max_records=3)
        assert list(part.records["seq"]) == [40, 41, 42] and part.lost == 0


def test_writer_only_methods_refused_on_reader(name: str) -> None:
    """test that a reader cannot commit records."""
    with StateSegment.create(name, capacity=16):
        with StateSegment.attach(name) as reader:
            with pytest.raises(ShmError):
                reader.commit()
            with pytest.raises(ShmError):
                reader.set_state(WriterState.RUNNING)


def test_overrun_detected_under_concurrent_writer(name: str) -> None:
    """test that a reader lapped by a fast writer process gets RingOverrun or intact records, never torn ones."""
    proc = _start_writer(name, capacity=2, period_s=0.0)
    try:
        reader = StateSegment.attach(name)
        overruns = reads = 0
        deadline = time.monotonic() + 10.0
        while overruns == 0 and time.monotonic() < deadline:
            try:
                w = reader.window(1, retries=0)
            except RingOverrun:
                overruns += 1
                continue
            reads += 1
            assert _consistent(w)
        assert overruns > 0
        reader.close()
    finally:
        _stop(proc)


def test_since_never_returns_torn_records(name: str) -> None:
    """test that since() against a fast writer process returns intact, contiguous records and counts gaps as lost."""
    proc = _start_writer(name, capacity=64, period_s=0.0)
    try:
        with StateSegment.attach(name) as reader:
            last = -1
            received = lost = 0
            first_wanted = reader.write_count
            last = first_wanted - 1
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                res = reader.since(last)
                if len(res.records):
                    assert _consistent(res.records)
                    assert int(res.records["seq"][0]) == last + 1 + res.lost
                    assert int(res.records["seq"][-1]) == res.last_seq
                assert res.last_seq == last + res.lost + len(res.records)
                last = res.last_seq
                received += len(res.records)
                lost += res.lost
            assert received > 0
            assert received + lost == last - first_wanted + 1
    finally:
        _stop(proc)


def test_records_since_version_of_a_full_ring_under_a_running_writer(name: str) -> None:
    """test that LoopClient.records_since_version reads a ring the writer has filled and keeps
    writing to (it once copied the whole ring, which a running writer always laps: RingOverrun),
    giving intact, contiguous records up to the newest"""
    from server.ipc.client import LoopClient

    proc = _start_writer(name, capacity=1024, period_s=0.0)
    try:
        with StateSegment.attach(name) as reader:
            wait_until(lambda: reader.write_count > 3 * 1024, timeout_s=10, what="the ring written round")
            client = LoopClient(reader)
            for _ in range(20):
                before = reader.write_count
                recs = client.records_since_version(0)
                assert 0 < len(recs) < 1024 and _consistent(recs), len(recs)
                assert int(recs["seq"][-1]) >= before - 1
            assert len(client.records_since_version(1)) == 0  # no record carries command 1
    finally:
        _stop(proc)


def test_records_since_version_copies_again_a_ring_the_loop_lapped_whole_during_the_copy(name: str) -> None:
    """test that records_since_version makes its copy again when the writer wrote the ring round while
    the reader copied it (a reader held off the CPU that long got nothing back once, and failed a CI run)"""
    from server.ipc.client import LoopClient

    with StateSegment.create(name, capacity=16) as seg:
        rec = seg.next_record()
        n = 0

        def write(k: int) -> None:
            nonlocal n
            for _ in range(k):
                _fill(rec, n)
                seg.commit()
                n += 1

        write(40)
        with StateSegment.attach(name) as reader:
            copy = reader._copy
            copies: list[tuple[int, int]] = []

            def held_off_during_the_first_copy(first: int, end: int) -> np.ndarray:
                out = copy(first, end)
                copies.append((first, end))
                if len(copies) == 1:
                    write(16)  # the writer laps the ring before the reader looks at write_count again
                return out

            reader._copy = held_off_during_the_first_copy  # type: ignore[method-assign]
            recs = LoopClient(reader).records_since_version(0)
            assert len(copies) == 2, copies
            assert list(recs["seq"]) == list(range(41, 56)) and _consistent(recs)


# ---------------------------------------------------------------------- lifecycle


def test_reader_process_exit_keeps_segment(name: str) -> None:
    """test that a separate reader process that attaches and exits does not unlink the segment."""
    with StateSegment.create(name, capacity=16) as seg:
        seg.commit()
        reader = _python(
            """
            import sys
            from server.ipc.shm import StateSegment
            seg = StateSegment.attach(sys.argv[1])
            print(int(seg.latest()["seq"]), flush=True)
            """,
            name,
        )
        out, err = reader.communicate(timeout=30)
        assert reader.returncode == 0, err
        assert out.strip() == "0"
        assert "leaked shared_memory" not in err
        time.sleep(0.3)  # a resource tracker would unlink right after the child exits
        with StateSegment.attach(name) as again:
            assert again.write_count == 1


def test_writer_close_unlinks(name: str) -> None:
    """test that the writer's close() removes the segment and is safe to call twice."""
    seg = StateSegment.create(name, capacity=16)
    seg.close()
    seg.close()
    assert seg.closed
    with pytest.raises(SegmentNotFound):
        StateSegment.attach(name)


def test_attach_missing_segment_raises(name: str) -> None:
    """test that attaching to a name that does not exist raises SegmentNotFound."""
    with pytest.raises(SegmentNotFound):
        StateSegment.attach(name)


def test_attach_while_the_writer_creates_it_raises_segment_not_found(name: str) -> None:
    """test that attaching to a segment its writer has opened but not sized yet (an empty file
    in /dev/shm, between shm_open and ftruncate) raises SegmentNotFound, as a name not there
    yet does (a reader waiting for the segment goes on waiting), and leaves the file alone"""
    path = Path("/dev/shm") / name
    path.write_bytes(b"")
    try:
        with pytest.raises(SegmentNotFound, match="still being created"):
            StateSegment.attach(name)
        assert path.exists() and path.stat().st_size == 0
    finally:
        path.unlink()


def test_attach_layout_mismatch_raises(name: str) -> None:
    """test that attaching to a segment written with another layout raises LayoutMismatch."""
    with StateSegment.create(name, capacity=16) as seg:
        header = np.ndarray((), HEADER_DTYPE, buffer=seg._buf, offset=0)
        header["layout_hash"] = 12345
        del header
        with pytest.raises(LayoutMismatch):
            StateSegment.attach(name)


def test_killed_writer_detected_within_100ms(name: str) -> None:
    """test that is_alive turns False within 100 ms of a SIGKILL to the writer process."""
    proc = _start_writer(name)
    try:
        with StateSegment.attach(name) as reader:
            wait_until(reader.is_alive, timeout_s=10, what="the writer alive")
            proc.kill()
            t_kill = time.monotonic()
            while reader.is_alive(timeout_s=0.1):
                if time.monotonic() - t_kill > 1.0:
                    break
                time.sleep(0.001)
            detected_s = time.monotonic() - t_kill
            assert detected_s <= 0.1, f"death detected after {detected_s * 1e3:.1f} ms"
    finally:
        _stop(proc)


def test_stalled_writer_detected_by_heartbeat(name: str) -> None:
    """test that a stopped (SIGSTOP) writer is not alive after the timeout and alive again after SIGCONT."""
    proc = _start_writer(name)
    try:
        with StateSegment.attach(name) as reader:
            wait_until(reader.is_alive, timeout_s=10, what="the writer alive")
            proc.send_signal(signal.SIGSTOP)
            time.sleep(0.2)
            assert not reader.is_alive(timeout_s=0.1)
            proc.send_signal(signal.SIGCONT)
            deadline = time.monotonic() + 5.0
            while not reader.is_alive(timeout_s=0.1) and time.monotonic() < deadline:
                time.sleep(0.005)
            assert reader.is_alive(timeout_s=0.1)
    finally:
        _stop(proc)


def test_stale_segment_of_dead_writer_replaced(name: str) -> None:
    """test that create() replaces a segment left behind by a SIGKILLed writer."""
    proc = _start_writer(name)
    with StateSegment.attach(name) as old:
        while old.write_count == 0:
            time.sleep(0.001)
    _stop(proc)  # SIGKILL: the segment stays behind
    with StateSegment.attach(name) as old:
        assert old.write_count > 0 and old.writer_pid == proc.pid
    with StateSegment.create(name, capacity=32) as seg:
        assert seg.writer_pid == os.getpid()
        assert seg.write_count == 0 and seg.capacity == 32
        with StateSegment.attach(name) as reader:
            assert reader.writer_pid == os.getpid()


def test_stale_segment_of_stalled_writer_replaced(name: str) -> None:
    """test that create() replaces a segment whose live writer has not beaten for stale_after_s."""
    proc = _start_writer(name)
    try:
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.3)
        with StateSegment.create(name, capacity=32, stale_after_s=0.2) as seg:
            assert seg.writer_pid == os.getpid()
    finally:
        _stop(proc)


def test_busy_segment_refused(name: str) -> None:
    """test that create() raises SegmentBusy while a live writer process owns the name."""
    proc = _start_writer(name)
    try:
        with pytest.raises(SegmentBusy, match="live writer"):
            StateSegment.create(name)
        with StateSegment.attach(name) as reader:
            assert reader.writer_pid == proc.pid
            wait_until(reader.is_alive, timeout_s=10, what="the writer alive")
    finally:
        _stop(proc)


def test_foreign_segment_not_replaced(name: str) -> None:
    """test that create() refuses, and leaves alone, a same-named segment that is not ours."""
    foreign = SharedMemory(name, create=True, size=4096)
    try:
        foreign.buf[:8] = b"notours!"
        with pytest.raises(SegmentBusy, match="not a SEA Lab segment"):
            StateSegment.create(name)
        again = SharedMemory(name)
        try:
            assert bytes(again.buf[:8]) == b"notours!"
        finally:
            again.close()
    finally:
        foreign.close()


# ---------------------------------------------------------------------- commands


def test_command_round_trip_with_ack(name: str) -> None:
    """test that a command is read once by the loop, acked, and reported by wait_applied."""
    with StateSegment.create(name, capacity=16) as loop, StateSegment.attach(name) as client:
        assert loop.poll_command() is None
        v = client.send_command({"mode": "position", "gains": [1.5, 2.0], "name": "λ"})
        assert v == 1
        got = loop.poll_command()
        assert got == (1, {"mode": "position", "gains": [1.5, 2.0], "name": "λ"})
        assert loop.poll_command() is None
        with pytest.raises(TimeoutError):
            client.wait_applied(v, timeout_s=0.01)
        loop.ack_command(v, ACK_OK, "applied")
        assert client.wait_applied(v, timeout_s=1.0) == (ACK_OK, "applied")
        assert client.applied_version == 1

        v2 = client.send_command({"kp": -1})
        got2 = loop.poll_command()
        assert got2 is not None and got2[0] == v2 == 2
        loop.ack_command(v2, 3, "kp must be positive " + "x" * 1000)
        status, message = client.wait_applied(v2)
        assert status == 3 and message.startswith("kp must be positive")
        assert len(message.encode()) == 512
        assert client.wait_applied(v, timeout_s=0.01) == (ACK_OK, "applied")  # kept in history


def test_superseded_command_reported(name: str) -> None:
    """test that a command overwritten before the loop read it is reported as superseded."""
    with StateSegment.create(name, capacity=16) as loop, StateSegment.attach(name) as client:
        v1 = client.send_command({"a": 1})
        v2 = client.send_command({"a": 2})
        got = loop.poll_command()
        assert got == (v2, {"a": 2})
        loop.ack_command(v2, ACK_OK, "")
        status, _ = client.wait_applied(v1, timeout_s=0.1)
        assert status == ACK_SUPERSEDED
        assert client.wait_applied(v2, timeout_s=0.1)[0] == ACK_OK


def test_send_command_validates_payload(name: str) -> None:
    """test that send_command refuses non-dicts, NaN, unserialisable and oversize payloads."""
    with StateSegment.create(name, capacity=16) as seg:
        with pytest.raises(TypeError):
            seg.send_command([1, 2])  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            seg.send_command({"kp": float("nan")})
        with pytest.raises(TypeError):
            seg.send_command({"obj": object()})
        with pytest.raises(ValueError, match="capacity"):
            seg.send_command({"pad": "x" * CMD_PAYLOAD_CAPACITY})
        assert seg.poll_command() is None


def test_invalid_command_payload_raises_decode_error(name: str) -> None:
    """test that a payload that is valid JSON but not an object raises CommandDecodeError once."""
    with StateSegment.create(name, capacity=16) as seg:
        # a foreign client writing the block by hand, following the seqlock protocol
        from server.ipc.shm import _C  # the test plays a foreign client

        data = b"[1, 2]"
        seg._buf[_C["payload"] : _C["payload"] + len(data)] = data
        seg._cmd_length.value = len(data)
        seg._cmd_version.value = 1
        with pytest.raises(CommandDecodeError) as info:
            seg.poll_command()
        assert info.value.version == 1
        assert seg.poll_command() is None


def test_torn_command_is_not_read_and_dead_sender_is_repaired(name: str) -> None:
    """test that poll_command skips a block whose seqlock is odd and the next send repairs it."""
    with StateSegment.create(name, capacity=16) as loop, StateSegment.attach(name) as client:
        v1 = client.send_command({"a": 1})
        assert loop.poll_command() == (v1, {"a": 1})
        client._cmd_seq.value += 1  # a sender that died mid-write
        client._cmd_version.value += 1
        assert loop.poll_command() is None  # odd counter: never a half-written payload
        v3 = client.send_command({"a": 3})
        assert client._cmd_seq.value % 2 == 0
        assert loop.poll_command() == (v3, {"a": 3})


def test_wait_applied_with_loop_in_other_process(name: str) -> None:
    """test that wait_applied returns the ack of a loop running in another process."""
    loop = _python(
        """
        import sys, time, json
        from server.ipc.shm import StateSegment
        seg = StateSegment.create(sys.argv[1], capacity=16)
        print("ready", flush=True)
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:
            cmd = seg.poll_command()
            if cmd is not None:
                version, payload = cmd
                seg.ack_command(version, 0, json.dumps(payload))
                if payload.get("quit"):
                    break
            seg.commit()
            time.sleep(0.0005)
        seg.close()
        """,
        name,
    )
    try:
        assert loop.stdout is not None and loop.stdout.readline().strip() == "ready"
        with StateSegment.attach(name) as client:
            for i in range(20):
                v = client.send_command({"i": i})
                assert client.wait_applied(v, timeout_s=5.0) == (ACK_OK, json.dumps({"i": i}))
            v = client.send_command({"quit": True})
            assert client.wait_applied(v, timeout_s=5.0)[0] == ACK_OK
        assert loop.wait(timeout=10) == 0
    finally:
        _stop(loop)


def test_concurrent_command_writers_never_tear(name: str) -> None:
    """test that two sender processes racing on the command block never produce a torn payload or a lost version."""
    per_sender = 1500
    sender_code = """
        import sys
        from server.ipc.shm import StateSegment
        seg = StateSegment.attach(sys.argv[1])
        k = int(sys.argv[2])
        print("ready", flush=True)
        sys.stdin.readline()
        for i in range(int(sys.argv[3])):
            pad = chr(ord("a") + k) * (1 + (i * 7919) % 3000)
            seg.send_command({"sender": k, "i": i, "pad": pad, "n": len(pad)})
        seg.close()
    """
    with StateSegment.create(name, capacity=16) as loop:
        senders = [
            _python(sender_code, name, str(k), str(per_sender), stdin=subprocess.PIPE)
            for k in range(2)
        ]
        try:
            for s in senders:
                assert s.stdout is not None and s.stdout.readline().strip() == "ready"
            for s in senders:
                assert s.stdin is not None
                s.stdin.write("go\n")
                s.stdin.flush()
            seen = 0
            last_version = 0
            last_i = {0: -1, 1: -1}

            def check(cmd: tuple[int, dict] | None) -> None:
                nonlocal seen, last_version
                if cmd is None:
                    return
                version, p = cmd
                assert version > last_version
                last_version = version
                assert set(p) == {"sender", "i", "pad", "n"}
                assert p["n"] == len(p["pad"]) and set(p["pad"]) == {chr(ord("a") + p["sender"])}
                assert p["i"] > last_i[p["sender"]]
                last_i[p["sender"]] = p["i"]
                seen += 1

            while any(s.poll() is None for s in senders):
                check(loop.poll_command())
            check(loop.poll_command())
            for s in senders:
                assert s.returncode == 0, s.stderr.read() if s.stderr else ""
        finally:
            for s in senders:
                _stop(s)
        assert last_version == 2 * per_sender  # every send got its own version
        assert per_sender - 1 in last_i.values()  # the final command is never lost
        assert seen > 0
