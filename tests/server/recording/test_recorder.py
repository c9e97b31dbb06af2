"""Tests of the MCAP recorder (server.recording.recorder, server.recording.mcap_io) with a real writer process,
the real shared-memory ring and the mcap library's reader."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC
from mcap_protobuf.decoder import DecoderFactory

from server.ipc.shm import SegmentNotFound, StateSegment
from server.protocol import proto
from server.protocol.layout import FIELD_UNITS, RECORD_FIELDS, Mode, empty_records
from server.recording.mcap_io import (
    FORMAT,
    FORMAT_2,
    RECORDS_TOPIC,
    TF_LINK_TOPIC,
    TF_MOTOR_TOPIC,
    RecordingError,
    RecordingWriter,
    iter_record_batches,
    load_recording,
    read_recording,
    recording_info,
    recover,
)
from server.recording.recorder import Recorder, RecorderError, RecorderProcess
from server.testing.replay import ReplayWriter
from server.testing.waiting import wait_until


def _name() -> str:
    return f"sealab-test-rec-{uuid.uuid4().hex[:8]}"


def _deterministic_records(n: int) -> np.ndarray:
    """Records whose every field is a distinct, seq-derived, non-round value (NaN included)."""
    rec = empty_records(n)
    k = np.arange(n)
    rec["seq"] = k
    rec["t_ns"] = 5_000_000_000 + k * 500_000 + (k * 7919) % 1000
    for j, f in enumerate(RECORD_FIELDS):
        if f.name in ("seq", "t_ns"):
            continue
        kind = np.dtype(f.dtype).kind
        if kind == "f":
            rec[f.name] = np.sin(0.001 * (j + 1) * k) * (j + 1) + 1e-3 * np.cos(0.37 * k * (j + 3))
        elif kind == "i":
            info = np.iinfo(np.dtype(f.dtype))
            rec[f.name] = (k * (j + 11)) % min(int(info.max), 100_000)
        else:
            rec[f.name] = (k * (j + 5)) % 1000
    rec["t_s"] = k / 2000.0
    rec["mode"] = np.where(k < n // 3, Mode.IDLE, np.where(k < 2 * n // 3, Mode.POSITION, Mode.FORCE))
    rec["fault"] = np.where((k > n // 2) & (k < n // 2 + 100), 4, 0)
    rec["q_true_rad"][::97] = np.nan  # hardware-style NaNs must survive exactly
    rec["tau_s_true_Nm"][5] = -np.inf
    return rec


def _assert_same_records(got: np.ndarray, want: np.ndarray) -> None:
    assert got.dtype == want.dtype
    assert len(got) == len(want)
    for f in RECORD_FIELDS:
        a, b = got[f.name], want[f.name]
        if a.dtype.kind == "f":
            # bit-for-bit: exact floats, NaN where NaN
            assert np.array_equal(a.view(f"u{a.itemsize}"), b.view(f"u{b.itemsize}")), f.name
        else:
            assert np.array_equal(a, b), f.name


def test_record_schema_follows_record_fields(tmp_path: Path) -> None:
    """test that the file's sealab.Record schema (a FileDescriptorSet) declares the fields of
    RECORD_FIELDS in order, numbered in the wire order, and the channel metadata their dtypes
    and units"""
    path = tmp_path / "s.mcap"
    w = RecordingWriter(path, clock_offset_ns=0, tick_rate_hz=2000.0)
    w.start({"name": "schema"})
    w.add_records(_deterministic_records(10))
    w.finish({})
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ch = next(c for c in summary.channels.values() if c.topic == RECORDS_TOPIC)
    schema = summary.schemas[ch.schema_id]
    assert (schema.name, schema.encoding, ch.message_encoding) == ("sealab.Record", "protobuf", "protobuf")
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    msg = fds.file[0].message_type[0]
    assert [f.name for f in msg.field] == [f.name for f in RECORD_FIELDS]
    numbers = {w.name: w.number for w in proto.record_wire()}
    assert [f.number for f in msg.field] == [numbers[f.name] for f in RECORD_FIELDS]
    assert sorted(numbers.values()) == list(range(1, len(RECORD_FIELDS) + 1))
    assert ch.metadata["format"] == FORMAT == "sealab.protobuf/3"
    assert [n for n, _ in json.loads(ch.metadata["fields"])] == [f.name for f in RECORD_FIELDS]
    assert json.loads(ch.metadata["units"]) == FIELD_UNITS
    assert {m.name for m in summary.schemas.values()} >= {"sealab.Record", "foxglove.FrameTransform",
                                                           *proto.EVENT_MESSAGES}


class _Format2Writer(RecordingWriter):
    """Writes format sealab.protobuf/2 as the previous writer did: fields numbered in table
    order, a record message's publish time its t_ns and its sequence its seq."""

    _format_meta = ("format", FORMAT_2)

    def _record_schema_data(self) -> bytes:
        return proto.record_file_descriptor_set(RECORD_FIELDS, proto.table_wire(RECORD_FIELDS))

    def _encode_records(self, records: np.ndarray) -> list[bytes]:
        return proto.encode_records(records, RECORD_FIELDS, proto.table_wire(RECORD_FIELDS))

    def _record_header(self, records: np.ndarray, wall: list[int]) -> tuple[list[int], list[int]]:
        return records["t_ns"].astype(np.int64).tolist(), (records["seq"].astype(np.int64) & 0xFFFFFFFF).tolist()


def _write(writer: type[RecordingWriter], path: Path, records: np.ndarray, *, chunk: int) -> Path:
    """Write ``records`` with ``writer`` into ``path``, a chunk per ``chunk`` records."""
    w = writer(path, clock_offset_ns=10**18, tick_rate_hz=2000.0)
    w.start({"name": path.stem})
    for i in range(0, len(records), chunk):
        w.add_records(records[i : i + chunk])
        w.flush(fsync=False)
    w.finish({})
    return path


def test_format_2_recordings_still_open(tmp_path: Path) -> None:
    """test that a recording of the previous protobuf format (fields numbered in table order)
    opens with every sample exact, by load_recording, iter_record_batches, recover and
    mcap-protobuf-support's decoder, and says its format"""
    want = _deterministic_records(1200)
    path = _write(_Format2Writer, tmp_path / "v2.mcap", want, chunk=500)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        ch = next(c for c in summary.channels.values() if c.topic == RECORDS_TOPIC)
        msg = descriptor_pb2.FileDescriptorSet.FromString(summary.schemas[ch.schema_id].data).file[0].message_type[0]
    assert [(f.name, f.number) for f in msg.field] == [(f.name, i + 1) for i, f in enumerate(RECORD_FIELDS)]
    got = load_recording(path)
    assert got.format == FORMAT_2 and recording_info(path)["format"] == FORMAT_2
    _assert_same_records(got.records, want)
    _assert_same_records(np.concatenate(list(iter_record_batches(path, batch=700))), want)
    res = recover(path, tmp_path / "v2.recovered.mcap")
    assert res["samples"] == len(want)
    _assert_same_records(load_recording(res["path"]).records, want)
    with open(path, "rb") as f:
        rows = [(m.publish_time, m.sequence, d.seq, d.t_ns, d.q_rad) for _, c, m, d in
                make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[RECORDS_TOPIC])]
    assert [(p, s) for p, s, *_ in rows] == [(int(t), int(q)) for q, t in zip(want["seq"], want["t_ns"])]
    assert [r[4] for r in rows[:50]] == want["q_rad"][:50].tolist()


def test_current_format_decodes_alike_by_protobuf_and_fast_path(tmp_path: Path) -> None:
    """test that a recording of today's format gives the same samples, bit for bit, by the
    numpy fast path (load_recording) and by mcap-protobuf-support's decoder"""
    want = _deterministic_records(800)
    path = _write(RecordingWriter, tmp_path / "v3.mcap", want, chunk=300)
    got = load_recording(path)
    assert got.format == FORMAT
    _assert_same_records(got.records, want)
    out = empty_records(len(want))
    with open(path, "rb") as f:
        for i, (_, _c, _m, d) in enumerate(make_reader(f, decoder_factories=[DecoderFactory()])
                                            .iter_decoded_messages(topics=[RECORDS_TOPIC])):
            out[i] = tuple(getattr(d, n) for n in out.dtype.names)
    _assert_same_records(out, want)


@pytest.mark.slow
def test_recording_round_trips_every_sample(tmp_path: Path) -> None:
    """test that a 3 s recording of a 2 kHz writer process holds every record, in order, exact."""
    want = _deterministic_records(6000)
    path = tmp_path / "rt.mcap"
    config = {"name": "roundtrip", "mode": "position", "t0_s": 1.0}
    with ReplayWriter(_name(), want, rate=2000.0) as w:
        rec = Recorder(w.name, path, name="rt", notes="round trip",
                       metadata={"plant": {"k": 200.0, "J_l": 0.01}, "controller": {"rho": 0.5}},
                       config=config)
        rec.start()
        w.go()
        rec.log_event("param", {"controller.position.rho_Nm": 0.05}, t_ns=123)
        rec.log_event("annotation", {"text": "weight added"})
        rec.log_event("custom_marker", {"k": 1})
        assert w.wait_done() == 6000
        final = rec.stop()
    assert final["samples"] == 6000 and final["drops"] == 0 and not final["running"]
    assert final["bytes"] == path.stat().st_size
    # read with the mcap library directly: indexed file, every block on its channel
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        topics = {c.topic: c for c in summary.channels.values()}
        assert {c.message_encoding for c in topics.values()} == {"protobuf"}
        assert "/sealab/state" not in topics  # the 100 Hz JSON duplicate is gone
        assert summary.statistics.channel_message_counts[topics[RECORDS_TOPIC].id] == 6000
    records, events, metadata = read_recording(path)
    _assert_same_records(records, want)
    by_channel: dict[str, list] = {}
    for e in events:
        by_channel.setdefault(e["channel"], []).append(e)
    assert by_channel["param"][0]["payload"] == {"controller.position.rho_Nm": 0.05}
    assert by_channel["param"][0]["t_ns"] == 123
    assert by_channel["annotation"][0]["payload"] == {"text": "weight added"}
    assert by_channel["custom_marker"][0]["payload"] == {"k": 1}
    assert [e["payload"]["mode_name"] for e in by_channel["mode"]] == ["idle", "position", "force"]
    assert [e["payload"]["seq"] for e in by_channel["mode"]] == [0, 2000, 4000]
    assert [e["payload"]["fault"] for e in by_channel["fault"]] == [0, 4, 0]
    assert "recorder" not in by_channel  # no drops, no notes
    s = metadata["sealab.summary"]
    assert (s["samples"], s["drops"], s["first_seq"], s["last_seq"]) == ("6000", "0", "0", "5999")
    assert s["clean_stop"] == "true"
    info = metadata["sealab.recording"]
    assert info["name"] == "rt" and info["notes"] == "round trip" and info["host"]
    assert info["software"].startswith("sealab ")
    assert int(info["clock_offset_ns"]) == int(info["segment_start_time_ns"]) - int(
        info["segment_start_monotonic_ns"])
    assert json.loads(metadata["sealab.parameters"]["plant.k"]) == 200.0
    assert load_recording(path).config == config


def test_message_times_are_monotonic_plus_offset(tmp_path: Path) -> None:
    """test that a record message's log time is the record's t_ns plus the header's clock offset,
    its publish time the same instant (the log time) and its sequence 0 (the seq is in the
    message)."""
    want = _deterministic_records(400)
    path = tmp_path / "t.mcap"
    with ReplayWriter(_name(), want, rate=20000.0) as w:
        rec = Recorder(w.name, path)
        rec.start()
        w.go()
        w.wait_done()
        rec.stop()
    offset = int(read_recording(path)[2]["sealab.recording"]["clock_offset_ns"])
    t_by_seq = dict(zip(want["seq"].tolist(), want["t_ns"].tolist()))
    seen = 0
    with open(path, "rb") as f:
        for _, _channel, m, rec in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[RECORDS_TOPIC]):
            assert m.log_time == t_by_seq[rec.seq] + offset == rec.t_ns + offset
            assert m.publish_time == m.log_time
            assert m.sequence == 0
            seen += 1
    assert seen == 400


def test_foxglove_frame_transforms_follow_the_angles(tmp_path: Path) -> None:
    """test that /tf/link and /tf/motor are foxglove.FrameTransform (protobuf) at 50 Hz with q and θ."""
    want = _deterministic_records(1000)
    path = tmp_path / "tf.mcap"
    with ReplayWriter(_name(), want, rate=20000.0) as w:
        rec = Recorder(w.name, path)
        rec.start()
        w.go()
        w.wait_done()
        rec.stop()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = list(reader.iter_decoded_messages(topics=[TF_LINK_TOPIC, TF_MOTOR_TOPIC]))
    assert {s.name for s, _, _, _ in msgs} == {"foxglove.FrameTransform"}
    assert {c.message_encoding for _, c, _, _ in msgs} == {"protobuf"}
    link = [(m, tf) for _, c, m, tf in msgs if c.topic == TF_LINK_TOPIC]
    motor = [tf for _, c, _, tf in msgs if c.topic == TF_MOTOR_TOPIC]
    assert len(link) == len(motor) == 1000 // 40
    for i, (m, tf) in enumerate(link):
        r = want[40 * i]
        q = r["q_true_rad"] if math.isfinite(r["q_true_rad"]) else r["q_rad"]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("base", "link")
        assert tf.rotation.z == math.sin(q / 2) and tf.rotation.w == math.cos(q / 2)
        assert tf.timestamp.seconds * 1_000_000_000 + tf.timestamp.nanos == m.log_time
    assert motor[3].child_frame_id == "motor" and motor[3].translation.z == -0.1
    th = want[120]["theta_true_rad"]
    assert motor[3].rotation.z == math.sin(th / 2)


def test_drops_are_counted_and_reported(tmp_path: Path) -> None:
    """test that records the writer overwrote before the drain count as drops in status and file."""
    name = _name()
    path = tmp_path / "drops.mcap"
    seg = StateSegment.create(name, capacity=256)
    try:
        rec = Recorder(name, path)
        rec.open()  # positioned at the next record, not draining yet
        r = seg.next_record()
        for i in range(1000):
            r.t_ns = 1_000_000 + i
            r.q_rad = float(i)
            seg.commit()
        rec.request_stop()
        rec.run()  # drains what is left (the newest 255), notes the 745 lost, closes
    finally:
        seg.close()
    status = rec.status()
    assert status["drops"] == 745 and status["samples"] == 255
    records, events, metadata = read_recording(path)
    assert records["seq"].tolist() == list(range(745, 1000))
    assert metadata["sealab.summary"]["drops"] == "745"
    notes = [e["payload"] for e in events if e["channel"] == "recorder"]
    assert notes == [{"event": "drop", "kind": "ring_overrun", "after_seq": -1, "count": 745}]


def test_log_event_rejects_bad_input(tmp_path: Path) -> None:
    """test that log_event refuses reserved or malformed channels and non-JSON payloads."""
    rec = Recorder("unused", tmp_path / "x.mcap")
    for bad in ("mode", "records", "Bad-Name", ""):
        with pytest.raises(RecordingError):
            rec.log_event(bad, {})
    with pytest.raises(TypeError):
        rec.log_event("param", [1, 2])  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        rec.log_event("param", {"x": math.nan})
    with pytest.raises(SegmentNotFound):
        rec.start()
    with pytest.raises(ValueError):
        Recorder("unused", tmp_path / "y.mcap", flush_interval_s=1.0)


@pytest.mark.slow
def test_subprocess_recorder_stops_cleanly(tmp_path: Path) -> None:
    """test that the subprocess form logs stdin events and closes a valid file on SIGTERM and EOF."""
    want = _deterministic_records(3000)
    with ReplayWriter(_name(), want, rate=4000.0) as w:
        paths = []
        for how in ("sigterm", "eof"):
            path = tmp_path / f"{how}.mcap"
            rp = RecorderProcess(w.name, path, name=how, config={"mode": "force"}, backlog=True)
            started = rp.start()
            assert started["running"]
            if how == "sigterm":
                w.go()
            rp.log_event("command", {"mode": "force"}, t_ns=42)
            rp._send({"op": "nonsense"})  # an error line, not a crash
            st = rp.status()
            assert st["path"] == str(path)
            if how == "sigterm":
                w.wait_done()
                os.kill(rp.pid, signal.SIGTERM)
                final = rp._wait_for(("stopped",), 10.0)
                rp.proc.wait(10)
            else:
                final = rp.stop()
            assert rp.proc.returncode == 0
            assert final["samples"] == 3000 and final["drops"] == 0
            paths.append(path)
    for path in paths:
        rec = load_recording(path)
        _assert_same_records(rec.records, want)
        assert rec.metadata["sealab.summary"]["clean_stop"] == "true"
        assert [e["payload"] for e in rec.events if e["channel"] == "command"] == [{"mode": "force"}]
        assert rec.config == {"mode": "force"}


def test_a_stop_by_signal_takes_no_lock_and_still_drains_everything(tmp_path: Path) -> None:
    """test that the recorder's signal-handler stop returns while the main thread it would
    interrupt holds the stop event's lock (inside ``Event.wait``), and that the recording then
    stops with every record the writer wrote: SIGTERM once left a recorder waiting for that
    lock forever"""
    want = _deterministic_records(2000)
    path = tmp_path / "sig.mcap"
    with ReplayWriter(_name(), want, rate=8000.0) as w:
        rec = Recorder(w.name, path)
        rec.start()
        w.go()
        assert w.wait_done() == 2000
        handled = threading.Event()

        def interrupted_inside_wait() -> None:
            # what a signal handler sees: the lock Event.wait holds, taken by this thread
            with rec._stop._cond:  # noqa: SLF001 - the lock the handler must not need
                rec.stop_on_signal()
                handled.set()

        t = threading.Thread(target=interrupted_inside_wait, daemon=True)
        t.start()
        assert handled.wait(5.0), "the signal-handler stop waited for the lock the interrupted thread holds"
        t.join(5.0)
        wait_until(lambda: not rec.status()["running"], timeout_s=10.0, what="the recorder stopped after the flag",
                   describe=rec.status)
        final = rec.stop()
    assert (final["samples"], final["drops"]) == (2000, 0), final
    records, _events, metadata = read_recording(path)
    _assert_same_records(records, want)
    assert metadata["sealab.summary"]["clean_stop"] == "true"


def test_subprocess_recorder_reports_missing_segment(tmp_path: Path) -> None:
    """test that the subprocess form fails with a clear error when the segment does not exist."""
    rp = RecorderProcess(_name(), tmp_path / "none.mcap")
    with pytest.raises(RecorderError, match="no shared memory segment"):
        rp.start()


@pytest.mark.slow
def test_recover_after_kill_keeps_everything_flushed(tmp_path: Path) -> None:
    """test that recover() of a SIGKILLed recorder is a valid indexed file holding, exactly,
    every record (and event) the recorder had flushed before the kill.

    How much a kill loses (≤ 0.5 s: the flush interval plus a poll) depends on the machine's
    speed; ``sealab bench recorder`` measures it (kill9_loss_s_max).  What holds however slow
    the machine: a flush that ends after a status reported ``samples``/``last_seq`` wrote
    those records (one thread adds records, then flushes, then updates ``bytes``)."""
    base = _deterministic_records(4000)
    path = tmp_path / "crash.mcap"
    with ReplayWriter(_name(), base, rate=2000.0, loop=True) as w:
        rp = RecorderProcess(w.name, path, name="crash")
        rp.start()
        w.go()
        rp.log_event("annotation", {"text": "before the crash"})
        # record ≥ 1.5 s (several flushes) before the crash, however slow the machine
        seen = wait_until(lambda: (st := rp.status())["samples"] >= 3000 and st, timeout_s=60,
                          what="3000 samples recorded", describe=rp.status)
        wait_until(lambda: rp.status()["bytes"] > seen["bytes"], timeout_s=30, what="the next flush",
                   describe=rp.status)
        reader = StateSegment.attach(w.name)
        try:
            rp.kill()
            written = reader.write_count  # records committed when the recorder died
        finally:
            reader.close()
    assert path.read_bytes()[-8:] != MCAP0_MAGIC  # the crash case: no footer, no summary
    res = recover(path)
    out = Path(res["path"])
    assert out == tmp_path / "crash.recovered.mcap" and not res["complete"]
    with open(out, "rb") as f:
        reader2 = make_reader(f)
        summary = reader2.get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics.message_count
    records, events, metadata = read_recording(out)
    first, last = int(records["seq"][0]), int(records["seq"][-1])
    assert records["seq"].tolist() == list(range(first, last + 1))  # contiguous
    assert seen["last_seq"] <= last < written  # all that was flushed, nothing never written
    assert first == seen["first_seq"] and len(records) >= 3000
    want = base[records["seq"] % len(base)]
    want["seq"] = records["seq"]
    _assert_same_records(records, want)
    assert metadata["sealab.summary"]["recovered"] == "true"
    assert metadata["sealab.summary"]["samples"] == str(len(records))
    assert metadata["sealab.recording"]["name"] == "crash"
    assert [e["payload"] for e in events if e["channel"] == "annotation"] == [
        {"text": "before the crash"}]
    # recovering a finished file copies it
    again = recover(out, tmp_path / "again.mcap")
    assert again["complete"] and again["samples"] == len(records)
