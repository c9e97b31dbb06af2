"""The one definition of the shared-memory layout shared by the control process and the server.

Every reader and writer of the segment imports its dtypes from here; the WebSocket frames,
the MCAP JSON schema and any export are generated from :data:`RECORD_FIELDS`, so a new
signal is added by adding one line to that table (and nothing else).

Segment layout (all offsets multiples of 64 bytes)::

    [0, HEADER_SIZE)                         HEADER_DTYPE, one element
    [CMD_OFFSET, CMD_OFFSET + CMD_SIZE)       COMMAND_DTYPE, one element
    [RING_OFFSET, RING_OFFSET + cap*itemsize) RECORD_DTYPE ring, ``capacity`` records

Record ``seq`` ``n`` lives in ring slot ``n % capacity``. The writer fills the slot of
record ``write_count`` and only then increments ``write_count``; a reader that read
``write_count == w`` after copying knows that every record with ``seq > w - capacity`` was
intact during its copy (the slot of record ``w`` may be half-written, and it holds record
``w - capacity``).

Memory ordering: Python gives no atomics; the protocol relies on aligned 8-byte loads and
stores being single accesses and on stores not being reordered with stores (true on x86-64;
aarch64 is expected to behave for the 500 µs tick but is not formally guaranteed).
"""

from __future__ import annotations

import ctypes
import enum
import zlib
from typing import Any, NamedTuple

import numpy as np

from control_core.params import DEFAULT_TICK_RATE_HZ  # noqa: F401 - re-exported for readers of the layout

LAYOUT_VERSION: int = 2
"""Bump when the meaning of a field changes; adding fields is also caught by LAYOUT_HASH."""

MAGIC: int = 0x5345414C41425348  # b"SEALABSH" as a big-endian integer
DEFAULT_RING_CAPACITY: int = 65536  # records; 32.8 s at 2 kHz
CMD_PAYLOAD_CAPACITY: int = 64 * 1024  # bytes of UTF-8 JSON
ACK_MESSAGE_CAPACITY: int = 512  # bytes of UTF-8 text
ACK_HISTORY: int = 16  # acks kept so wait_applied can find an ack that was followed by another
_ALIGN = 64


class Mode(enum.IntEnum):
    """Control mode stored in the record field ``mode``."""

    IDLE = 0
    POSITION = 1
    FORCE = 2


class WriterState(enum.IntEnum):
    """Writer lifecycle stored in the header field ``state``."""

    STARTING = 0
    RUNNING = 1
    STOPPED = 2


ACK_OK: int = 0
"""``applied_status`` of a command the loop applied."""
ACK_SUPERSEDED: int = -1
"""Status reported by ``wait_applied`` for a command replaced before the loop read it."""


class Field(NamedTuple):
    """One record field: name, numpy dtype string, unit ("" if dimensionless), meaning, and
    where the control loop takes it from: ``"feedback.<attr>"`` (the backend's
    :class:`hardware.base.Feedback`), ``"out.<attr>"`` (the controller's ``TickOutput``), or
    ``""`` for a value the tick computes itself (time, mode, torque, timing)."""

    name: str
    dtype: str
    unit: str
    doc: str
    source: str = ""


# One line per signal. Order is the on-wire and on-file order.
RECORD_FIELDS: tuple[Field, ...] = (
    Field("seq", "u8", "", "tick number, 0 for the first record"),
    Field("t_ns", "i8", "ns", "CLOCK_MONOTONIC at tick wake-up"),
    Field("t_s", "f8", "s", "loop time since start"),
    Field("mode", "i1", "", "control mode: 0 idle, 1 position, 2 force"),
    Field("fault", "u4", "", "fault bitmask"),
    Field("cmd_version", "u4", "", "version of the last applied command"),
    Field("q_rad", "f8", "rad", "link angle, measured/filtered", "feedback.q_rad"),
    Field("q_dot_rad_s", "f8", "rad/s", "link velocity, filtered", "out.q_dot_rad_s"),
    Field("theta_rad", "f8", "rad", "motor angle referred to the link side, measured/filtered", "feedback.theta_rad"),
    Field("theta_dot_rad_s", "f8", "rad/s", "motor velocity referred to the link side", "out.theta_dot_rad_s"),
    Field("q_true_rad", "f8", "rad", "link angle, simulator truth (NaN on hardware)", "feedback.q_true_rad"),
    Field("theta_true_rad", "f8", "rad", "motor angle, simulator truth (NaN on hardware)", "feedback.theta_true_rad"),
    Field("q_des_rad", "f8", "rad", "link angle reference", "out.q_des_rad"),
    Field("q_des_dot_rad_s", "f8", "rad/s", "link velocity reference", "out.q_des_dot_rad_s"),
    Field("tau_s_Nm", "f8", "N·m", "spring torque, measured"),
    Field("tau_s_des_Nm", "f8", "N·m", "spring torque reference", "out.tau_s_des_Nm"),
    Field("tau_m_Nm", "f8", "N·m", "commanded motor torque, link side"),
    Field("tau_m_applied_Nm", "f8", "N·m", "motor torque after saturation, link side"),
    Field("tau_dis_Nm", "f8", "N·m", "injected external disturbance (simulator)", "feedback.tau_dis_Nm"),
    Field("tau_s_true_Nm", "f8", "N·m", "spring torque, simulator truth (NaN on hardware)", "feedback.tau_s_true_Nm"),
    Field("tau_env_Nm", "f8", "N·m", "torque of the environment on the link (simulator)", "feedback.tau_env_Nm"),
    Field("d2_hat_rad_s2", "f8", "rad/s²", "estimated lumped disturbance d2", "out.d2"),
    Field("d2_dot_hat_rad_s3", "f8", "rad/s³", "estimated first derivative of d2", "out.d2_dot"),
    Field("d2_ddot_hat_rad_s4", "f8", "rad/s⁴", "estimated second derivative of d2", "out.d2_ddot"),
    Field("d4_hat_rad_s2", "f8", "rad/s²", "estimated motor-side disturbance d4", "out.d4"),
    Field("d_force_hat_rad_s2", "f8", "rad/s²", "estimated disturbance of the force loop", "out.d_force"),
    Field("sigma", "f8", "", "sliding variable", "out.sigma"),
    Field("phase", "u1", "", "start phase: 0 idle, 1 move, 2 settle, 3 contact, 4 force, 5 run, 6 failed "
                             "(control_core.approach.PHASES)"),
    Field("phase_progress", "f4", "", "progress of the start phase, 0 to 1"),
    Field("lateness_ns", "i4", "ns", "wake-up lateness against the tick deadline"),
    Field("compute_ns", "i4", "ns", "time from wake-up to record commit"),
    Field("overruns", "u4", "", "cumulative missed deadlines"),
)

RECORD_DTYPE: np.dtype = np.dtype([(f.name, f.dtype) for f in RECORD_FIELDS], align=True)
"""One state record per control tick (C-aligned, padding invisible to field access)."""

FIELD_UNITS: dict[str, str] = {f.name: f.unit for f in RECORD_FIELDS}
"""Field name -> unit string ("" for counters, flags and dimensionless values)."""

FIELD_DOCS: dict[str, str] = {f.name: f.doc for f in RECORD_FIELDS}
"""Field name -> one-line meaning."""

_CTYPES = {
    "u8": ctypes.c_uint64,
    "i8": ctypes.c_int64,
    "f8": ctypes.c_double,
    "u4": ctypes.c_uint32,
    "i4": ctypes.c_int32,
    "i1": ctypes.c_int8,
    "u1": ctypes.c_uint8,
    "f4": ctypes.c_float,
}


class RecordStruct(ctypes.Structure):
    """ctypes twin of :data:`RECORD_DTYPE` (same offsets), for ~60 ns attribute writes per field.

    Generated from :data:`RECORD_FIELDS`; the writer fills one of these per tick.
    """

    _fields_ = [(f.name, _CTYPES[f.dtype]) for f in RECORD_FIELDS]


if ctypes.sizeof(RecordStruct) != RECORD_DTYPE.itemsize or any(
    getattr(RecordStruct, f.name).offset != RECORD_DTYPE.fields[f.name][1] for f in RECORD_FIELDS
):  # pragma: no cover - guards a new field type whose C alignment differs from numpy's
    raise ImportError("RecordStruct does not match RECORD_DTYPE; check the field types")

def record_filler(source: str) -> Any:
    """A function ``fill(rec, obj)`` that copies every field whose :attr:`Field.source` is
    ``"<source>.<attr>"`` from ``obj.<attr>`` into ``rec`` (a :class:`RecordStruct`).

    Generated from :data:`RECORD_FIELDS` as straight-line attribute assignments (as fast as
    hand-written ones, and never out of step with the table): the control loop's record
    fill, with no per-tick loop over the fields.
    """
    prefix = source + "."
    body = [f"    rec.{f.name} = obj.{f.source[len(prefix):]}" for f in RECORD_FIELDS if f.source.startswith(prefix)]
    if not body:
        raise ValueError(f"no record field comes from {source!r}")
    code = f"def fill_from_{source}(rec, obj):\n" + "\n".join(body) + "\n"
    namespace: dict[str, Any] = {}
    exec(compile(code, f"<record_filler {source}>", "exec"), namespace)  # code from the table above
    return namespace[f"fill_from_{source}"]


HEADER_DTYPE: np.dtype = np.dtype(
    [
        ("magic", "u8"),
        ("layout_version", "u8"),
        ("layout_hash", "u8"),  # crc32 of the three dtypes, catches forgotten version bumps
        ("record_size", "u8"),  # bytes per record
        ("tick_rate_hz", "f8"),
        ("ring_capacity", "u8"),  # records
        ("ring_offset", "u8"),  # bytes from segment start
        ("cmd_offset", "u8"),  # bytes from segment start
        ("write_count", "u8"),  # records written so far; next record's seq
        ("heartbeat_ns", "i8"),  # CLOCK_MONOTONIC of the last commit() or touch()
        ("writer_pid", "i8"),
        ("start_time_ns", "i8"),  # wall clock (time.time_ns) at create
        ("start_monotonic_ns", "i8"),  # CLOCK_MONOTONIC at create
        ("fault", "u4"),  # writer-level fault bitmask
        ("state", "u4"),  # WriterState
    ],
    align=True,
)

ACK_DTYPE: np.dtype = np.dtype(
    [
        ("version", "u8"),
        ("status", "i4"),
        ("length", "u4"),
        ("message", "u1", (ACK_MESSAGE_CAPACITY,)),
    ],
    align=True,
)

COMMAND_DTYPE: np.dtype = np.dtype(
    [
        # written by clients (server, scripts) under the command seqlock
        ("seq", "u8"),  # seqlock counter, odd while a client writes
        ("version", "u8"),  # incremented once per command
        ("length", "u4"),  # payload bytes used
        ("payload", "u1", (CMD_PAYLOAD_CAPACITY,)),
        # written by the loop under the ack seqlock
        ("ack_seq", "u8"),  # seqlock counter for the fields below, odd while the loop writes
        ("applied_version", "u8"),
        ("applied_status", "i4"),  # ACK_OK or nonzero error
        ("applied_length", "u4"),
        ("applied_message", "u1", (ACK_MESSAGE_CAPACITY,)),
        ("acks", ACK_DTYPE, (ACK_HISTORY,)),  # ack of version v is in acks[v % ACK_HISTORY]
    ],
    align=True,
)


STATUS_CAPACITY: int = 64 * 1024  # bytes of UTF-8 JSON

STATUS_DTYPE: np.dtype = np.dtype(
    [
        # written by the control process under a seqlock: its configuration as JSON
        ("seq", "u8"),  # odd while being written
        ("version", "u8"),  # incremented on every write
        ("length", "u4"),
        ("payload", "u1", (STATUS_CAPACITY,)),
    ],
    align=True,
)
"""The loop's published state (configuration, mode, preset, fault reason) as JSON, so a
(re)started server learns it without having sent it."""


def _round_up(n: int, multiple: int = _ALIGN) -> int:
    return (n + multiple - 1) // multiple * multiple


HEADER_SIZE: int = _round_up(HEADER_DTYPE.itemsize)
CMD_OFFSET: int = HEADER_SIZE
CMD_SIZE: int = _round_up(COMMAND_DTYPE.itemsize)
STATUS_OFFSET: int = CMD_OFFSET + CMD_SIZE
STATUS_SIZE: int = _round_up(STATUS_DTYPE.itemsize)
RING_OFFSET: int = STATUS_OFFSET + STATUS_SIZE

LAYOUT_HASH: int = zlib.crc32(
    repr((RECORD_DTYPE.descr, HEADER_DTYPE.descr, COMMAND_DTYPE.descr, STATUS_DTYPE.descr)).encode()
)


def segment_size(capacity: int) -> int:
    """Return the segment size in bytes for a ring of ``capacity`` records.

    Raises:
        ValueError: if ``capacity`` is smaller than 2.
    """
    if capacity < 2:
        raise ValueError(f"ring capacity must be at least 2 records, got {capacity}")
    return RING_OFFSET + capacity * RECORD_DTYPE.itemsize


def empty_records(n: int) -> np.ndarray:
    """Return ``n`` records with float fields NaN and integer fields 0."""
    out = np.zeros(n, dtype=RECORD_DTYPE)
    for f in RECORD_FIELDS:
        if f.dtype.startswith("f"):
            out[f.name] = np.nan
    return out


_JSON_TYPES = {"u": "integer", "i": "integer", "f": "number"}


def record_json_schema(title: str = "sealab.State") -> dict[str, Any]:
    """Return a JSON Schema (draft 2020-12) object describing one record as a JSON object.

    Each property carries its unit in ``"unit"`` and its meaning in ``"description"``; this is
    the schema the MCAP recorder and the WebSocket stream publish.
    """
    props: dict[str, Any] = {}
    for f in RECORD_FIELDS:
        prop: dict[str, Any] = {"type": _JSON_TYPES[np.dtype(f.dtype).kind], "description": f.doc}
        if f.unit:
            prop["unit"] = f.unit
        props[f.name] = prop
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": [f.name for f in RECORD_FIELDS],
    }
