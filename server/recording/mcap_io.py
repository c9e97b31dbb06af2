"""The SEA Lab recording format on top of MCAP: writing, reading and crash recovery.

A recording is one MCAP file (chunked, zstd) with these channels, every schema generated
from :data:`server.protocol.layout.RECORD_FIELDS` so a new record field appears without edits here:

=====================  ========================  ==========================================
topic                  schema (jsonschema, JSON)  content
=====================  ========================  ==========================================
``/sealab/records``    ``sealab.RecordBlock``     **every** record, lossless: one message per
                                                  block of consecutive records (see codec)
``/sealab/state``      ``sealab.State``           one record per message, decimated to
                                                  ``plot_rate_hz`` (100 Hz): what Foxglove plots
``/tf/link``           ``foxglove.FrameTransform`` base → link, rotation about z by q (50 Hz)
``/tf/motor``          ``foxglove.FrameTransform`` base → motor, rotation about z by θ (50 Hz)
``/sealab/mode``       ``sealab.ModeChange``      derived from the records' ``mode``
``/sealab/fault``      ``sealab.FaultChange``     derived from the records' ``fault``
``/sealab/<name>``     ``sealab.Event``           ``command``, ``param``, ``annotation`` (and any
                                                  other name) given to ``log_event``
``/sealab/recorder``   ``sealab.RecorderNote``    the recorder's own notes (drops, bad input)
=====================  ========================  ==========================================

Why records travel in blocks: per-record JSON of noisy float64 data costs about 240 B per
sample on disk after zstd (17 significant digits per value do not compress), against a
budget of 150 B.  A block message is still a JSON object (``seq``, ``count``, ``t_ns``,
``codec``, ``data``) whose ``data`` is base85 text (RFC 1924 alphabet: JSON-safe, 25 %
overhead) of the block's columns: for each field in order, the values' bit patterns as
little-endian unsigned integers, delta-coded against the previous record (wrapping), then
split into byte planes (all first bytes, all second bytes, ...).  Slowly changing signals
then leave long runs of equal high bytes that the chunk's zstd removes; the result is exact
(NaN payloads included) at about 123 B per sample, and about 137 B per sample with the plot
and transform channels (``sealab bench recorder``). Foxglove plots the decimated
``/sealab/state`` (floats rounded to :data:`PLOT_DIGITS` significant digits, times exact);
the exact data are read back by :func:`read_recording`. The field list the block was
written with is stored in the channel metadata (``fields``: JSON list of ``[name, dtype]``),
so a recording stays readable after the layout changes.

Time base: a message's ``publish_time`` is the record's ``t_ns`` (CLOCK_MONOTONIC, ns) and
its ``log_time`` is the same instant on the wall clock, ``t_ns + clock_offset_ns`` with
``clock_offset_ns = start_time_ns - start_monotonic_ns`` taken once from the segment header
(so intervals between log times are exactly monotonic intervals, and Foxglove shows dates).
Both constants are in the ``sealab.recording`` metadata record.

Metadata records: ``sealab.recording`` (name, notes, software version, host, start time,
clock, layout), ``sealab.parameters`` (plant/controller parameters given at start, dotted
names, JSON values), and at the end ``sealab.summary`` (samples, drops, duration, first/last
seq). The experiment configuration is the attachment ``config.json``.

Exceptions: :class:`RecordingError` and its subclass :class:`RecoverError`.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from server.protocol.layout import RECORD_DTYPE, RECORD_FIELDS, Field, Mode, record_json_schema

__all__ = [
    "CODEC",
    "EVENT_SCHEMA_NAME",
    "FRAME_TRANSFORM_SCHEMA",
    "PLOT_DIGITS",
    "RECORDS_TOPIC",
    "STATE_TOPIC",
    "Recording",
    "RecordingError",
    "RecordingWriter",
    "RecoverError",
    "b85decode",
    "b85encode",
    "block_schema",
    "decode_block",
    "encode_block",
    "flatten_params",
    "load_recording",
    "read_recording",
    "recover",
    "state_schema",
    "summarize",
    "topic_for",
]

CODEC = "sealab.delta-planes/1"
PROFILE = "sealab"
RECORDS_TOPIC = "/sealab/records"
STATE_TOPIC = "/sealab/state"
TF_LINK_TOPIC = "/tf/link"
TF_MOTOR_TOPIC = "/tf/motor"
MODE_TOPIC = "/sealab/mode"
FAULT_TOPIC = "/sealab/fault"
RECORDER_TOPIC = "/sealab/recorder"
EVENT_SCHEMA_NAME = "sealab.Event"
CONFIG_ATTACHMENT = "config.json"
RESERVED_CHANNELS = frozenset({"records", "state", "mode", "fault", "recorder"})
_CHANNEL_RE = re.compile(r"^[a-z][a-z0-9_]{0,63}$")
_CHUNK_SIZE = 64 * 1024 * 1024  # bytes; chunks are closed by flush(), not by size
PLOT_DIGITS = 7
"""Significant digits of the float values on the view channels (/sealab/state, /tf/*)."""
_PLOT_FORMAT = f"%.{PLOT_DIGITS}g"


class RecordingError(Exception):
    """A recording cannot be written or read (bad file, bad channel, bad payload)."""


class RecoverError(RecordingError):
    """Nothing usable could be read from a crashed recording."""


def topic_for(channel: str) -> str:
    """Return the MCAP topic of the event channel ``channel`` (e.g. ``"command"``).

    Raises:
        RecordingError: the name is reserved or not ``[a-z][a-z0-9_]*`` (≤ 64 characters).
    """
    if not isinstance(channel, str) or not _CHANNEL_RE.match(channel):
        raise RecordingError(f"event channel must match [a-z][a-z0-9_]*, got {channel!r}")
    if channel in RESERVED_CHANNELS:
        raise RecordingError(f"event channel {channel!r} is reserved (derived by the recorder)")
    return f"/sealab/{channel}"


# ---------------------------------------------------------------------- block codec


def _fields_of(dtype: np.dtype) -> list[tuple[str, str]]:
    """``[(name, dtype string), ...]`` of a structured dtype, in field order."""
    return [(name, dtype.fields[name][0].str) for name in dtype.names]


def _dtype_of(fields: Iterable[tuple[str, str]]) -> np.dtype:
    fields = list(fields)
    want = [(n, np.dtype(t)) for n, t in fields]
    current = [(n, RECORD_DTYPE.fields[n][0]) for n in RECORD_DTYPE.names]
    if want == current:
        return RECORD_DTYPE
    return np.dtype([(n, t) for n, t in fields], align=True)


def encode_block(records: np.ndarray) -> bytes:
    """Encode consecutive records (any structured dtype) as delta-coded byte planes.

    For each field: bit patterns as little-endian unsigned integers, ``d[0] = u[0]``,
    ``d[i] = u[i] - u[i-1]`` (mod 2^bits), then byte ``j`` of every value, for j = 0.. .
    Lossless for every value, NaN payloads included. See :func:`decode_block`.
    """
    n = len(records)
    parts: list[bytes] = []
    for name in records.dtype.names:
        col = records[name]
        size = col.dtype.itemsize
        u = np.ascontiguousarray(col, dtype=col.dtype.newbyteorder("<")).view(f"<u{size}")
        d = np.empty_like(u)
        if n:
            d[0] = u[0]
            np.subtract(u[1:], u[:-1], out=d[1:])
        parts.append(d.view(np.uint8).reshape(n, size).T.tobytes())
    return b"".join(parts)


_B85_ALPHABET = (
    b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz!#$%&()*+-;<=>?@^_`{|}~"
)
_B85 = np.frombuffer(_B85_ALPHABET, dtype=np.uint8)
_B85_DECODE = np.full(256, 255, dtype=np.uint8)
_B85_DECODE[_B85] = np.arange(85, dtype=np.uint8)


def b85encode(data: bytes) -> str:
    """Base85 (RFC 1924 alphabet, as :func:`base64.b85encode`), vectorised with numpy.

    The alphabet has no ``"`` or ``\\``, so the text goes into JSON unescaped; it costs
    25 % over the bytes (base64: 33 %) and keeps byte planes more compressible.
    """
    pad = (-len(data)) % 4
    words = np.frombuffer(data + b"\0" * pad, dtype=">u4").astype(np.uint64)
    out = np.empty((len(words), 5), dtype=np.uint8)
    for i in range(4, -1, -1):
        out[:, i] = _B85[words % 85]
        words //= 85
    text = out.tobytes()
    return (text[: len(text) - pad] if pad else text).decode("ascii")


def b85decode(text: str | bytes) -> bytes:
    """Inverse of :func:`b85encode` (same result as :func:`base64.b85decode`).

    Raises:
        RecordingError: a character outside the alphabet, or a group above 2^32 − 1.
    """
    raw = text.encode("ascii") if isinstance(text, str) else bytes(text)
    pad = (-len(raw)) % 5
    digits = _B85_DECODE[np.frombuffer(raw + b"~" * pad, dtype=np.uint8)]
    if np.any(digits == 255):
        raise RecordingError("invalid base85 character in a record block")
    d = digits.reshape(-1, 5).astype(np.uint64)
    v = (((d[:, 0] * 85 + d[:, 1]) * 85 + d[:, 2]) * 85 + d[:, 3]) * 85 + d[:, 4]
    if np.any(v > 0xFFFFFFFF):
        raise RecordingError("base85 group out of range in a record block")
    out = v.astype(">u4").tobytes()
    return out[: len(out) - pad] if pad else out


def decode_block(data: bytes, count: int, dtype: np.dtype) -> np.ndarray:
    """Inverse of :func:`encode_block`: ``count`` records of structured ``dtype``.

    Raises:
        RecordingError: ``data`` has the wrong length for ``count`` records of ``dtype``.
    """
    out = np.zeros(count, dtype=dtype)
    raw = np.frombuffer(data, dtype=np.uint8)
    need = sum(dtype.fields[n][0].itemsize for n in dtype.names) * count
    if raw.size != need:
        raise RecordingError(f"block holds {raw.size} bytes, {count} records need {need}")
    off = 0
    for name in dtype.names:
        ftype = dtype.fields[name][0]
        size = ftype.itemsize
        planes = raw[off : off + size * count].reshape(size, count)
        off += size * count
        d = np.ascontiguousarray(planes.T).view(f"<u{size}").reshape(count)
        u = np.cumsum(d, dtype=d.dtype)  # unsigned: wraps mod 2^bits, inverting the delta
        out[name] = u.view(ftype.newbyteorder("<")).astype(ftype)
    return out


# ---------------------------------------------------------------------- schemas


def state_schema() -> dict[str, Any]:
    """JSON Schema of one ``/sealab/state`` message: the record, NaN/inf encoded as null."""
    schema = record_json_schema("sealab.State")
    for f in RECORD_FIELDS:
        if np.dtype(f.dtype).kind == "f":
            prop = schema["properties"][f.name]
            prop["type"] = ["number", "null"]
            prop["description"] += " (null = NaN)"
    return schema


def block_schema(fields: tuple[Field, ...] = RECORD_FIELDS) -> dict[str, Any]:
    """JSON Schema of one ``/sealab/records`` block message (the codec is in the text)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "sealab.RecordBlock",
        "description": (
            f"Consecutive state records, lossless. data = base85 of codec {CODEC}: for each "
            "field of x-sealab-fields in order, the values' little-endian bit patterns as "
            "unsigned integers, delta-coded (mod 2^bits) against the previous record, split "
            "into byte planes (byte 0 of all values, then byte 1, ...)."
        ),
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "description": "seq of the first record"},
            "count": {"type": "integer", "description": "records in the block"},
            "t_ns": {"type": "integer", "unit": "ns", "description": "t_ns of the first record"},
            "codec": {"type": "string", "const": CODEC},
            "data": {"type": "string", "contentEncoding": "base85",
                     "description": "RFC 1924 alphabet (Python base64.b85encode)"},
        },
        "required": ["seq", "count", "t_ns", "codec", "data"],
        "x-sealab-fields": [
            {"name": f.name, "dtype": np.dtype(f.dtype).str, "unit": f.unit, "description": f.doc}
            for f in fields
        ],
    }


def _vec(*names: str) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": {n: {"type": "number"} for n in names},
        "required": list(names),
    }


FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": {"title": "foxglove.Vector3", **_vec("x", "y", "z")},
        "rotation": {"title": "foxglove.Quaternion", **_vec("x", "y", "z", "w")},
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}
"""The foxglove.FrameTransform JSON schema (foxglove/schemas, jsonschema/FrameTransform.json)."""

_MODE_SCHEMA = {
    "title": "sealab.ModeChange",
    "type": "object",
    "properties": {
        "seq": {"type": "integer"},
        "t_ns": {"type": "integer", "unit": "ns"},
        "mode": {"type": "integer", "description": "0 idle, 1 position, 2 force"},
        "mode_name": {"type": "string"},
        "previous": {"type": ["integer", "null"]},
    },
}
_FAULT_SCHEMA = {
    "title": "sealab.FaultChange",
    "type": "object",
    "properties": {
        "seq": {"type": "integer"},
        "t_ns": {"type": "integer", "unit": "ns"},
        "fault": {"type": "integer", "description": "fault bitmask"},
        "previous": {"type": ["integer", "null"]},
        "set_bits": {"type": "integer"},
        "cleared_bits": {"type": "integer"},
    },
}
_EVENT_SCHEMA = {
    "title": EVENT_SCHEMA_NAME,
    "description": "A JSON object given to Recorder.log_event; publish_time is its t_ns",
    "type": "object",
    "additionalProperties": True,
}
_NOTE_SCHEMA = {
    "title": "sealab.RecorderNote",
    "type": "object",
    "properties": {"event": {"type": "string"}},
    "additionalProperties": True,
}


def _json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _mode_name(mode: int) -> str:
    try:
        return Mode(mode).name.lower()
    except ValueError:
        return f"unknown({mode})"


def flatten_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Flatten nested dicts to dotted names with JSON values (MCAP metadata is str → str)."""
    out: dict[str, str] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(flatten_params(value, name + "."))
        else:
            out[name] = json.dumps(value, default=str)
    return out


# ---------------------------------------------------------------------- writer


class RecordingWriter:
    """Writes one recording: records, derived channels, events, metadata, attachments.

    Lifecycle ``RecordingWriter(...) → start(...) → add_records/add_event ... → flush() ...
    → finish(summary)``; ``finish`` in a ``finally``. Not thread-safe: one thread writes.

    Args:
        path: output file (created or truncated).
        clock_offset_ns: wall clock minus CLOCK_MONOTONIC, ns (see module docstring).
        tick_rate_hz: control rate, Hz (sets the decimation of the plot/tf channels).
        plot_rate_hz: rate of the per-record ``/sealab/state`` channel, Hz (0: off).
        tf_rate_hz: rate of the ``/tf/*`` FrameTransform channels, Hz (0: off).
        block_records: at most this many records per block message.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        clock_offset_ns: int,
        tick_rate_hz: float,
        plot_rate_hz: float = 100.0,
        tf_rate_hz: float = 50.0,
        block_records: int = 2000,
    ) -> None:
        self.path = Path(path)
        self._file: IO[bytes] = open(self.path, "wb")  # closed in finish()
        self._mcap = Writer(self._file, chunk_size=_CHUNK_SIZE, compression=CompressionType.ZSTD)
        self.clock_offset_ns = int(clock_offset_ns)
        self._plot_every = max(1, round(tick_rate_hz / plot_rate_hz)) if plot_rate_hz > 0 else 0
        self._tf_every = max(1, round(tick_rate_hz / tf_rate_hz)) if tf_rate_hz > 0 else 0
        self._block_records = int(block_records)
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self._topics: dict[str, int] = {}
        self._event_schema = 0
        self._last_mode: int | None = None
        self._last_fault: int | None = None
        self._names = RECORD_DTYPE.names
        # float fields of the plot channel: (index, rounded to PLOT_DIGITS?); times stay exact
        self._float_idx = [
            (i, f.unit != "s") for i, f in enumerate(RECORD_FIELDS) if np.dtype(f.dtype).kind == "f"
        ]
        self._synced = -1  # file offset at the last fsync
        self.closed = False

    # -- setup ------------------------------------------------------------------------
    def _schema(self, name: str, schema: dict[str, Any]) -> int:
        return self._mcap.register_schema(name, "jsonschema", _json_bytes(schema))

    def _channel(self, topic: str, schema_id: int, metadata: dict[str, str] | None = None) -> int:
        cid = self._mcap.register_channel(topic, "json", schema_id, metadata or {})
        self._topics[topic] = cid
        return cid

    def start(
        self,
        recording: Mapping[str, Any],
        parameters: Mapping[str, Any] | None = None,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        """Write the header, the channels, the start metadata and the config attachment.

        Args:
            recording: ``sealab.recording`` metadata (values converted with ``str``).
            parameters: plant/controller parameters, nested dicts allowed.
            config: experiment configuration, stored as the ``config.json`` attachment.
        """
        m = self._mcap
        m.start(profile=PROFILE, library="sealab.recorder")
        fields_json = json.dumps(_fields_of(RECORD_DTYPE))
        self._channel(
            RECORDS_TOPIC,
            self._schema("sealab.RecordBlock", block_schema()),
            {"codec": CODEC, "fields": fields_json},
        )
        self._channel(STATE_TOPIC, self._schema("sealab.State", state_schema()),
                      {"decimation": str(self._plot_every), "significant_digits": str(PLOT_DIGITS),
                       "note": "plot view; the exact records are on " + RECORDS_TOPIC})
        tf = self._schema("foxglove.FrameTransform", FRAME_TRANSFORM_SCHEMA)
        self._channel(TF_LINK_TOPIC, tf, {"angle": "q_true_rad, else q_rad"})
        self._channel(TF_MOTOR_TOPIC, tf, {"angle": "theta_true_rad, else theta_rad (link side)"})
        self._channel(MODE_TOPIC, self._schema("sealab.ModeChange", _MODE_SCHEMA))
        self._channel(FAULT_TOPIC, self._schema("sealab.FaultChange", _FAULT_SCHEMA))
        self._channel(RECORDER_TOPIC, self._schema("sealab.RecorderNote", _NOTE_SCHEMA))
        self._event_schema = self._schema(EVENT_SCHEMA_NAME, _EVENT_SCHEMA)
        for name in ("command", "param", "annotation"):
            self._channel(topic_for(name), self._event_schema)
        meta = {k: str(v) for k, v in recording.items()}
        meta.setdefault("clock_offset_ns", str(self.clock_offset_ns))
        meta.setdefault("codec", CODEC)
        m.add_metadata("sealab.recording", meta)
        m.add_metadata("sealab.parameters", flatten_params(parameters or {}))
        if config is not None:
            data = json.dumps(config, indent=1, default=str).encode()
            t = self._wall_ns(int(meta.get("start_monotonic_ns", 0)))
            m.add_attachment(t, t, CONFIG_ATTACHMENT, "application/json", data)

    # -- data -------------------------------------------------------------------------
    def _wall_ns(self, t_ns: int) -> int:
        return max(0, int(t_ns) + self.clock_offset_ns)

    def _add(self, topic: str, t_ns: int, data: bytes, sequence: int = 0) -> None:
        self._mcap.add_message(
            self._topics[topic], self._wall_ns(t_ns), data, max(0, int(t_ns)),
            sequence & 0xFFFFFFFF,
        )

    def add_records(self, records: np.ndarray) -> None:
        """Queue consecutive records (RECORD_DTYPE) and write their derived messages.

        The records themselves are written as block messages by :meth:`flush`.
        """
        n = len(records)
        if n == 0:
            return
        self._pending.append(records)
        self._pending_n += n
        self._derived(records)
        while self._pending_n >= self._block_records:
            self._write_blocks(only_full=True)

    def _derived(self, recs: np.ndarray) -> None:
        seq = recs["seq"]
        t_ns = recs["t_ns"]
        for key, topic in (("mode", MODE_TOPIC), ("fault", FAULT_TOPIC)):
            vals = recs[key].astype(np.int64)
            prev = self._last_mode if key == "mode" else self._last_fault
            first_changed = prev is None or int(vals[0]) != prev
            idx = np.nonzero(vals[1:] != vals[:-1])[0] + 1
            if first_changed:
                idx = np.concatenate([[0], idx])
            for i in idx.tolist():
                before = prev if i == 0 else int(vals[i - 1])
                v = int(vals[i])
                if key == "mode":
                    msg = {"seq": int(seq[i]), "t_ns": int(t_ns[i]), "mode": v,
                           "mode_name": _mode_name(v), "previous": before}
                else:
                    b = before or 0
                    msg = {"seq": int(seq[i]), "t_ns": int(t_ns[i]), "fault": v, "previous": before,
                           "set_bits": v & ~b, "cleared_bits": b & ~v}
                self._add(topic, int(t_ns[i]), _json_bytes(msg), int(seq[i]))
            last = int(vals[-1])
            if key == "mode":
                self._last_mode = last
            else:
                self._last_fault = last
        if self._plot_every:
            fidx = self._float_idx
            names = self._names
            for row in recs[seq % self._plot_every == 0].tolist():
                vals = list(row)
                for i, rounded in fidx:
                    v = vals[i]
                    if v != v or v in (math.inf, -math.inf):
                        vals[i] = None
                    elif rounded:
                        vals[i] = float(_PLOT_FORMAT % v)
                self._add(STATE_TOPIC, vals[1], _json_bytes(dict(zip(names, vals))), vals[0])
        if self._tf_every:
            sel = recs[seq % self._tf_every == 0]
            if len(sel):
                q = np.where(np.isfinite(sel["q_true_rad"]), sel["q_true_rad"], sel["q_rad"])
                th = np.where(np.isfinite(sel["theta_true_rad"]), sel["theta_true_rad"],
                              sel["theta_rad"])
                for topic, child, ang, z in ((TF_LINK_TOPIC, "link", q, 0.0),
                                             (TF_MOTOR_TOPIC, "motor", th, -0.1)):
                    ang = np.nan_to_num(ang)
                    qz = [float(_PLOT_FORMAT % v) for v in np.sin(ang / 2).tolist()]
                    qw = [float(_PLOT_FORMAT % v) for v in np.cos(ang / 2).tolist()]
                    for s, t, a, b in zip(sel["seq"].tolist(), sel["t_ns"].tolist(), qz, qw):
                        sec, nsec = divmod(self._wall_ns(t), 1_000_000_000)
                        msg = {
                            "timestamp": {"sec": sec, "nsec": nsec},
                            "parent_frame_id": "base", "child_frame_id": child,
                            "translation": {"x": 0.0, "y": 0.0, "z": z},
                            "rotation": {"x": 0.0, "y": 0.0, "z": a, "w": b},
                        }
                        self._add(topic, t, _json_bytes(msg), s)

    def _write_blocks(self, *, only_full: bool = False) -> None:
        if not self._pending_n:
            return
        recs = self._pending[0] if len(self._pending) == 1 else np.concatenate(self._pending)
        step = self._block_records
        end = (len(recs) // step) * step if only_full else len(recs)
        for i in range(0, end, step):
            blk = recs[i : i + step]
            msg = {
                "seq": int(blk["seq"][0]), "count": len(blk), "t_ns": int(blk["t_ns"][0]),
                "codec": CODEC, "data": b85encode(encode_block(blk)),
            }
            self._add(RECORDS_TOPIC, int(blk["t_ns"][0]), _json_bytes(msg), int(blk["seq"][0]))
        rest = recs[end:]
        self._pending = [rest] if len(rest) else []
        self._pending_n = len(rest)

    def add_event(self, channel: str, payload: Mapping[str, Any] | bytes, t_ns: int) -> None:
        """Write an event (JSON object, or its encoded bytes) on ``/sealab/<channel>``.

        Raises:
            RecordingError: bad channel name (see :func:`topic_for`).
        """
        topic = topic_for(channel)
        if topic not in self._topics:
            self._channel(topic, self._event_schema)
        data = payload if isinstance(payload, bytes) else _json_bytes(dict(payload))
        self._add(topic, t_ns, data)

    def add_note(self, note: Mapping[str, Any], t_ns: int) -> None:
        """Write a recorder note (``{"event": "drop", ...}``) on ``/sealab/recorder``."""
        self._add(RECORDER_TOPIC, t_ns, _json_bytes(dict(note)))

    def flush(self, *, fsync: bool = True) -> None:
        """Write pending records as blocks, close the chunk, flush (and fsync) the file."""
        self._write_blocks()
        self._mcap.flush()
        if fsync and self._file.tell() != self._synced:
            os.fsync(self._file.fileno())
            self._synced = self._file.tell()

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far (flushed chunks, metadata, header)."""
        return self._file.tell()

    def finish(self, summary: Mapping[str, Any] | None = None) -> None:
        """Flush, write ``sealab.summary`` and the MCAP summary/footer, fsync, close.

        Safe to call twice.
        """
        if self.closed:
            return
        self.closed = True
        try:
            self._write_blocks()
            self._mcap.flush()
            if summary is not None:
                self._mcap.add_metadata("sealab.summary", {k: str(v) for k, v in summary.items()})
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def abort(self) -> None:
        """Close the file without a summary (as a crash would leave it); safe to call twice."""
        if not self.closed:
            self.closed = True
            self._file.close()


# ---------------------------------------------------------------------- reader


@dataclass
class Recording:
    """Everything in one recording, decoded.

    ``records``: structured array of every record (RECORD_DTYPE when written with the current
    layout), sorted by seq. ``events``: dicts ``{"channel", "topic", "t_ns", "log_time_ns",
    "payload"}`` of the event, mode, fault and recorder channels, in log-time order.
    ``metadata``: metadata record name → ``{key: value}`` (strings).
    ``attachments``: name → bytes. ``config``: the parsed ``config.json`` or None.
    """

    records: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    config: dict[str, Any] | None = None
    message_counts: dict[str, int] = field(default_factory=dict)


def _decode_blocks(blocks: list[tuple[Channel, dict[str, Any]]]) -> np.ndarray:
    arrays: list[np.ndarray] = []
    dtypes: dict[int, np.dtype] = {}
    for channel, msg in blocks:
        if msg.get("codec") != CODEC:
            raise RecordingError(f"unknown record codec {msg.get('codec')!r}")
        dt = dtypes.get(channel.id)
        if dt is None:
            dt = dtypes[channel.id] = _dtype_of(json.loads(channel.metadata["fields"]))
        arrays.append(decode_block(b85decode(msg["data"]), int(msg["count"]), dt))
    if not arrays:
        return np.zeros(0, RECORD_DTYPE)
    if len({a.dtype for a in arrays}) > 1:
        raise RecordingError("record blocks with different layouts in one recording")
    recs = np.concatenate(arrays)
    return recs[np.argsort(recs["seq"], kind="stable")]


def _event_of(channel: Channel, message: Message) -> dict[str, Any] | None:
    topic = channel.topic
    if topic in (RECORDS_TOPIC, STATE_TOPIC) or not topic.startswith("/sealab/"):
        return None
    return {
        "channel": topic.removeprefix("/sealab/"),
        "topic": topic,
        "t_ns": int(message.publish_time),
        "log_time_ns": int(message.log_time),
        "payload": json.loads(message.data),
    }


def load_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a (finished or recovered) recording with the mcap library's indexed reader.

    Raises:
        RecordingError: the file is not a readable, indexed MCAP recording (a crashed one
            needs :func:`recover` first).
        FileNotFoundError: no such file.
    """
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except (McapError, struct.error, ValueError) as exc:
            raise RecordingError(
                f"{path}: not a finished MCAP file ({exc}); try recover()") from exc
        if summary is None:
            raise RecordingError(f"{path}: MCAP file has no summary; try recover()")
        blocks: list[tuple[Channel, dict[str, Any]]] = []
        events: list[dict[str, Any]] = []
        counts: dict[str, int] = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == RECORDS_TOPIC:
                blocks.append((channel, json.loads(message.data)))
            else:
                ev = _event_of(channel, message)
                if ev is not None:
                    events.append(ev)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
    raw_config = attachments.get(CONFIG_ATTACHMENT)
    config = json.loads(raw_config) if raw_config is not None else None
    return Recording(_decode_blocks(blocks), events, metadata, attachments, config, counts)


def read_recording(
    path: str | os.PathLike[str],
) -> tuple[np.ndarray, list[dict[str, Any]], dict[str, dict[str, str]]]:
    """Return ``(records, events, metadata)`` of a recording; see :class:`Recording`.

    Raises:
        RecordingError: see :func:`load_recording`.
    """
    rec = load_recording(path)
    return rec.records, rec.events, rec.metadata


# ---------------------------------------------------------------------- summary + recover


def summarize(records: np.ndarray, *, lost: int = 0) -> dict[str, Any]:
    """The ``sealab.summary`` fields for ``records`` (sorted by seq) and ``lost`` known drops.

    ``drops`` = ``lost`` (reported by the ring) plus records missing between the first and
    last seq (gaps), whichever is larger: a ring loss always leaves a gap, so they overlap.
    """
    n = len(records)
    if n == 0:
        return {"samples": 0, "drops": lost, "duration_s": 0.0, "first_seq": -1, "last_seq": -1}
    seq = records["seq"].astype(np.int64)
    gaps = int(seq[-1] - seq[0] + 1 - n)
    t = records["t_ns"]
    return {
        "samples": n,
        "drops": max(int(lost), gaps),
        "duration_s": float(int(t[-1]) - int(t[0])) / 1e9,
        "first_seq": int(seq[0]),
        "last_seq": int(seq[-1]),
    }


def recover(
    path_in: str | os.PathLike[str], path_out: str | os.PathLike[str] | None = None
) -> dict[str, Any]:
    """Rewrite a crashed (truncated, no summary) recording as a valid, indexed MCAP file.

    Reads record by record with the mcap :class:`~mcap.stream_reader.StreamReader` (chunks
    CRC-checked) and stops at the first truncated or corrupt record; everything before it is
    kept: schemas, channels, messages in file order, metadata, attachments. A new
    ``sealab.summary`` (``recovered = true``) is written from the recovered records.

    Args:
        path_in: the crashed file (a finished file also works; it is copied).
        path_out: output file; default ``<stem>.recovered.mcap`` next to ``path_in``. May be
            ``path_in`` itself (replaced atomically).

    Returns:
        ``{"path", "samples", "drops", "first_seq", "last_seq", "duration_s", "messages",
        "chunks", "bytes_in", "bytes_read", "complete", "stop_reason"}``; ``complete`` is True
        when the input already had its footer.

    Raises:
        RecoverError: the file does not start with an MCAP header.
    """
    path_in = Path(path_in)
    if path_out is None:
        path_out = path_in.with_name(path_in.stem + ".recovered.mcap")
    path_out = Path(path_out)
    header: Header | None = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    items: list[Any] = []  # Message | Metadata | Attachment in file order
    chunks = 0
    complete = False
    stop_reason = "end of file"
    bytes_in = path_in.stat().st_size
    with open(path_in, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=False)
        it = reader.records
        good_offset = 0
        while True:
            try:
                record = next(it)
            except StopIteration:
                complete = True
                break
            except Exception as exc:  # noqa: BLE001 - any parse error marks the truncation point
                stop_reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                break
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # noqa: BLE001 - torn chunk: stop here
                    stop_reason = f"corrupt chunk: {type(exc).__name__}: {exc}"
                    break
                chunks += 1
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        items.append(r)
            elif isinstance(record, Header):
                header = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, (Message, Metadata, Attachment)):
                items.append(record)
            good_offset = f.tell()
    if header is None:
        raise RecoverError(f"{path_in}: no MCAP header could be read ({stop_reason})")
    # decode the record blocks for the new summary; count the recorder's drop notes
    blocks = []
    lost = 0
    for m in items:
        if isinstance(m, Message) and m.channel_id in channels:
            topic = channels[m.channel_id].topic
            if topic == RECORDS_TOPIC:
                blocks.append((channels[m.channel_id], json.loads(m.data)))
            elif topic == RECORDER_TOPIC:
                note = json.loads(m.data)
                if note.get("event") == "drop":
                    lost += int(note.get("count", 0))
    records = _decode_blocks(blocks)
    summary = summarize(records, lost=lost)
    old_summary = next(
        (dict(m.metadata) for m in items if isinstance(m, Metadata) and m.name == "sealab.summary"),
        None,
    )
    summary.update({"recovered": "true", "clean_stop": "false" if old_summary is None else
                    old_summary.get("clean_stop", "true"), "stop_reason": stop_reason})
    tmp = tempfile.NamedTemporaryFile(dir=path_out.parent, prefix=path_out.name, suffix=".tmp",
                                      delete=False)
    messages = 0
    try:
        with tmp:
            w = Writer(tmp, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
            w.start(profile=header.profile, library=header.library)
            schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data)
                          for sid, s in sorted(schemas.items())}
            channel_ids = {cid: w.register_channel(c.topic, c.message_encoding,
                                                   schema_ids.get(c.schema_id, 0), dict(c.metadata))
                           for cid, c in sorted(channels.items())}
            for m in items:
                if isinstance(m, Message):
                    if m.channel_id in channel_ids:
                        w.add_message(channel_ids[m.channel_id], m.log_time, m.data,
                                      m.publish_time, m.sequence)
                        messages += 1
                elif isinstance(m, Attachment):
                    w.add_attachment(m.create_time, m.log_time, m.name, m.media_type, m.data)
                elif m.name != "sealab.summary":
                    w.add_metadata(m.name, dict(m.metadata))
            w.add_metadata("sealab.summary", {k: str(v) for k, v in summary.items()})
            w.finish()
            tmp.flush()
            os.fsync(tmp.fileno())
        os.replace(tmp.name, path_out)
    except BaseException:
        Path(tmp.name).unlink(missing_ok=True)
        raise
    return {
        "path": str(path_out), **{k: summary[k] for k in
                                  ("samples", "drops", "first_seq", "last_seq", "duration_s")},
        "messages": messages, "chunks": chunks, "bytes_in": bytes_in, "bytes_read": good_offset,
        "complete": complete, "stop_reason": stop_reason,
    }
