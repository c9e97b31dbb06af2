"""Open recordings on the real system: a live recording of the real control process, made by
the real recorder process through the API, read back by other implementations than ours
(mcap-protobuf-support's decoder in Python; @mcap/core + protobufjs in node) and exported
as CSV and Parquet through the API, each compared sample for sample with the shared-memory
ring the records came from.

The live recording lasts 60 s (120 000 samples), longer than the ring's 32.8 s: the records
are collected from the segment as the loop commits them (tests/ring_helpers.py).  It is the
session's live run (tests/live_run.py), made in a process of its own while other tests run;
one worker checks it for the module (xdist group), through an app on its recordings folder.
"""

from __future__ import annotations

import io
import json
import math
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from server.protocol import proto
from server.protocol.layout import FIELD_UNITS, RECORD_FIELDS
from server.recording.mcap_io import RECORDS_TOPIC, load_recording

from ...live_run import LIVE_SAMPLES, live_result
from ...state_helpers import ApiRig, api_rig

NODE_DIR = Path(__file__).resolve().parents[2] / "node"

#: (one worker runs them all: the app on the recording is made once)
pytestmark = [pytest.mark.slow, pytest.mark.live_run, pytest.mark.xdist_group("open-recordings")]


@dataclass
class Live:
    rig: ApiRig
    name: str
    path: Path
    ring: dict[int, Any]  #: seq -> the loop's record (a numpy void), collected as it was committed
    snapshot: np.ndarray  #: the same records, in seq order
    stop: dict[str, Any]


@pytest.fixture(scope="module")
def live() -> Live:
    """fig4b on the real control process, recorded for 60 s by the recorder process through
    the API (a parameter change and an annotation in the middle), every record the loop
    committed meanwhile (collected from the segment as it went), and an app (on a control
    process of its own) serving the recordings folder."""
    run = live_result()
    assert run.lost == 0
    with api_rig(run.recordings_dir) as rig:
        yield Live(rig, run.name, run.path, run.ring, run.records, run.stop)


def _same(value: Any, want: Any) -> bool:
    """Exactly equal, NaN equal to NaN (float32 fields compared as the float32 value)."""
    if isinstance(want, (float, np.floating)) and math.isnan(float(want)):
        return isinstance(value, (float, np.floating)) and math.isnan(float(value)) or value == "NaN"
    if isinstance(value, str):  # node: 64-bit integers and non-finite floats as text
        value = float(value) if value in ("Infinity", "-Infinity") else int(value)
    if isinstance(want, np.float32):  # text (CSV) gives the shortest form of the float32
        return np.float32(value) == want
    return float(value) == float(want) if isinstance(want, (float, np.floating)) else int(value) == int(want)


def _column(values: tuple[Any, ...], want: np.ndarray) -> np.ndarray:
    """A reader's values of one field as the ring's type: floats (text "NaN"/"Infinity" from
    node included) to float64, then to float32 for a float32 field (text such as CSV's gives
    the shortest form of the float32); integers (text from node for 64-bit ones) to int64."""
    if want.dtype.kind == "f":
        return np.array([float(v) for v in values], dtype=np.float64).astype(want.dtype)
    return np.array([int(v) for v in values], dtype=np.int64)


def _check_against_ring(live: Live, seqs: list[int], rows: Any, fields: list[str], who: str) -> None:
    """Every row (values of ``fields``) equals the collected record of its seq, exactly (NaN
    where NaN), no seq missing, every recorded sample there."""
    assert seqs, who
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{who}: a seq is missing or out of order"
    assert seqs[0] in live.ring and seqs[-1] in live.ring, (who, seqs[0], seqs[-1], min(live.ring), max(live.ring))
    assert len(seqs) == live.stop["samples"], who
    i0 = int(np.searchsorted(live.snapshot["seq"], seqs[0]))
    want = live.snapshot[i0:i0 + len(seqs)]
    assert want["seq"].tolist() == seqs, who
    columns = list(zip(*rows))
    assert len(columns) == len(fields) and all(len(c) == len(seqs) for c in columns), who
    for name, values in zip(fields, columns):
        w = want[name]
        got = _column(values, w)
        if w.dtype.kind == "f":
            bad = ~((got == w) | (np.isnan(got) & np.isnan(w)))
        else:
            bad = got != w.astype(np.int64)
        if bad.any():
            j = int(np.argmax(bad))
            assert _same(values[j], w[j]), f"{who}: seq {seqs[j]} field {name}: {values[j]!r} != ring {w[j]!r}"
            raise AssertionError(f"{who}: seq {seqs[j]} field {name}: {got[j]!r} != ring {w[j]!r}")


def test_live_recording_decoded_by_mcap_protobuf_equals_the_ring(live: Live) -> None:
    """test that mcap-protobuf-support's decoder (not ours) reads every sample of a live
    recording, no seq missing, every field equal to the shared-memory record, with the log
    time (and publish time) of each message the sample's time on the wall clock"""
    assert live.stop["drops"] == 0 and live.stop["samples"] >= LIVE_SAMPLES
    names = [f.name for f in RECORD_FIELDS]
    seqs: list[int] = []
    rows: list[list[Any]] = []
    events: dict[str, list[Any]] = {}
    with open(live.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        ch = next(c for c in summary.channels.values() if c.topic == RECORDS_TOPIC)
        assert ch.message_encoding == "protobuf" and summary.schemas[ch.schema_id].encoding == "protobuf"
        assert json.loads(ch.metadata["units"]) == FIELD_UNITS
        offset = int(next(m for m in reader.iter_metadata() if m.name == "sealab.recording")
                     .metadata["clock_offset_ns"])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic == RECORDS_TOPIC:
                assert schema.name == "sealab.Record"
                seqs.append(decoded.seq)
                rows.append([getattr(decoded, n) for n in names])
                assert message.log_time == decoded.t_ns + offset and message.publish_time == message.log_time
                assert message.sequence == 0
            else:
                events.setdefault(channel.topic, []).append(decoded)
    _check_against_ring(live, seqs, rows, names, "mcap_protobuf")
    assert [e.text for e in events["/sealab/annotation"]] == ["halfway"]
    assert any(e.op == "params" and "0.023" in e.json for e in events["/sealab/command"]), events["/sealab/command"]
    assert len(events["/tf/link"]) == len(events["/tf/motor"]) >= LIVE_SAMPLES // 40 - 1
    assert {(t.parent_frame_id, t.child_frame_id) for t in events["/tf/link"]} == {("base", "link")}


@pytest.mark.skipif(shutil.which("node") is None or not (NODE_DIR / "node_modules" / "@mcap" / "core").is_dir(),
                    reason="node and the test peers (scripts/setup.sh --test) are needed")
def test_live_recording_decoded_by_node_mcap_and_protobufjs_equals_the_ring(live: Live) -> None:
    """test that node's @mcap/core indexed reader with protobufjs decodes every sample of the
    live recording from the schema stored in the file, every field equal to the ring"""
    out = subprocess.run(["node", str(NODE_DIR / "read_recording.mjs"), str(live.path)], capture_output=True,
                         text=True, timeout=120, cwd=str(NODE_DIR))
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(out.stdout)
    rec = doc["records"]
    assert rec["fields"] == [w.name for w in proto.record_wire()]  # by field number: the wire order
    assert sorted(rec["fields"]) == sorted(f.name for f in RECORD_FIELDS)
    assert doc["schemas"][RECORDS_TOPIC] == ["sealab.Record", "protobuf"]
    seq_at = rec["fields"].index("seq")
    _check_against_ring(live, [int(r[seq_at]) for r in rec["rows"]], rec["rows"], rec["fields"], "node")
    by_topic: dict[str, list[Any]] = {}
    for m in doc["messages"]:
        by_topic.setdefault(m["topic"], []).append(m)
    assert [m["data"]["text"] for m in by_topic["/sealab/annotation"]] == ["halfway"]
    assert by_topic["/tf/link"][0]["schema"] == "foxglove.FrameTransform"
    mode = by_topic["/sealab/mode"][0]["data"]
    assert mode["mode_name"] in ("idle", "position") and int(mode["seq"]) == int(rec["rows"][0][seq_at])


def _export(live: Live, fmt: str, **query: Any) -> bytes:
    resp = live.rig.tc.get(f"/api/recordings/{live.name}", params={"format": fmt, **query})
    assert resp.status_code == 200, resp.text[:500]
    return resp.content


def test_api_exports_load_in_pyarrow_and_pandas_with_every_sample(live: Live) -> None:
    """test that GET /api/recordings/{name}?format=parquet|csv streams every sample of the live
    recording, which pyarrow and pandas load equal to the ring, with units in the Parquet
    column metadata and the CSV header and the recording's metadata in the Parquet file"""
    import pandas as pd
    import pyarrow.parquet as pq

    names = [f.name for f in RECORD_FIELDS]
    table = pq.read_table(io.BytesIO(_export(live, "parquet")))
    assert table.column_names == ["seq", "t_s"] + [n for n in names if n not in ("seq", "t_s")]
    assert table.schema.field("tau_m_Nm").metadata[b"unit"] == "N·m".encode()
    meta = table.schema.metadata
    assert json.loads(meta[b"sealab.recording"])["notes"] == "open format"
    assert json.loads(meta[b"sealab.summary"])["samples"] == str(live.stop["samples"])
    frame = table.to_pandas()
    _check_against_ring(live, frame["seq"].tolist(), frame[names].itertuples(index=False, name=None), names,
                        "parquet")
    csv = pd.read_csv(io.BytesIO(_export(live, "csv")))
    labels = {n: f"{n} [{FIELD_UNITS[n]}]" if FIELD_UNITS[n] else n for n in names}
    assert list(csv.columns) == [labels[n] for n in table.column_names]
    _check_against_ring(live, csv["seq"].tolist(), csv[[labels[n] for n in names]].itertuples(index=False, name=None),
                        names, "csv")
    # a part: two signals over one second
    part = pq.read_table(io.BytesIO(_export(live, "parquet", signals="q_rad, tau_m_Nm", **{"from": 1, "to": 2})))
    # the rows whose wake-up time is in [1 s, 2 s) from the first record's: 2000 at 2 kHz
    # (fewer where the loop skipped late ticks on a loaded machine: the ring decides)
    first = int(live.stop["first_seq"])
    t0_ns = int(live.ring[first]["t_ns"])
    want = [q for q in range(first, int(live.stop["last_seq"]) + 1)
            if 1_000_000_000 <= int(live.ring[q]["t_ns"]) - t0_ns < 2_000_000_000]
    assert part.column_names == ["seq", "t_s", "q_rad", "tau_m_Nm"], part.column_names
    assert part.column("seq").to_pylist() == want and 1000 <= len(want) <= 2002, (part.num_rows, len(want))
    seq = part.column("seq").to_numpy()
    assert np.array_equal(part.column("q_rad").to_numpy(), [live.ring[int(s)]["q_rad"] for s in seq])


@pytest.mark.parametrize(("query", "loc"), [
    ({"format": "csv", "signals": "q_rad,../../etc/passwd"}, "signals"),
    ({"format": "csv", "signals": "q_rad;DROP"}, "signals"),
    ({"format": "parquet", "signals": "x" * 9000}, "signals"),
    ({"format": "csv", "from": "-1"}, "from"),
    ({"format": "csv", "from": "nan"}, "from"),
    ({"format": "csv", "from": "3", "to": "2"}, "to"),
    ({"format": "csv", "from": "1e6"}, "from"),
    ({"format": "xlsx"}, "format"),
    ({"signals": "q_rad"}, "signals"),
])
def test_crafted_export_queries_are_refused_field_by_field(live: Live, query: dict[str, str], loc: str) -> None:
    """test that a crafted signals=, time range or format is refused with a 422 naming the
    query field, before any byte of an export is sent"""
    resp = live.rig.tc.get(f"/api/recordings/{live.name}", params=query)
    assert resp.status_code == 422, (query, resp.status_code, resp.text[:300])
    detail = resp.json()["detail"]
    assert any(d["loc"][:2] == ["query", loc] for d in detail), detail


@pytest.mark.parametrize("bad", ["..%2F..%2Fetc%2Fpasswd", "%2Fetc%2Fpasswd.mcap", "nope.mcap", ".hidden.mcap"])
def test_crafted_export_paths_are_refused(live: Live, bad: str) -> None:
    """test that an export of a crafted or absent file name is refused with 4xx"""
    resp = live.rig.tc.get(f"/api/recordings/{bad}", params={"format": "csv"})
    assert 400 <= resp.status_code < 500, (bad, resp.status_code)


def test_our_reader_agrees_with_the_ring_too(live: Live) -> None:
    """test that load_recording (the project's reader, used by report and the API) gives the
    same records as the ring, so that the independent readers above check the file, not us"""
    recs = load_recording(live.path).records
    assert len(recs) == live.stop["samples"]
    want = live.snapshot[np.searchsorted(live.snapshot["seq"], recs["seq"])]
    for f in RECORD_FIELDS:  # bit for bit (NaN where NaN)
        a, b = recs[f.name], want[f.name]
        assert a.view(f"u{a.itemsize}").tolist() == b.view(f"u{b.itemsize}").tolist(), f.name
