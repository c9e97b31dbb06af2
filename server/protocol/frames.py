"""The binary frame of the WebSocket stream ``/ws/stream``: one definition, used by the
server to pack it and held equal to the panel's ``web/js/core/protocol.js`` by
``tests/web/test_web_protocol.py``.

Layout (little-endian), then the frame's arrays (see docs/api.md "Live stream")::

    magic "SLB1" | n_signals u32 | n_buckets u32 | ticks_per_bucket u32 | seq_last u64 | lost u64
"""

from __future__ import annotations

import struct

__all__ = ["STREAM_HEADER", "STREAM_HEADER_FIELDS", "STREAM_MAGIC"]

STREAM_MAGIC = b"SLB1"

STREAM_HEADER_FIELDS: tuple[tuple[str, str], ...] = (
    ("magic", "4s"), ("n_signals", "I"), ("n_buckets", "I"), ("ticks_per_bucket", "I"), ("seq_last", "Q"),
    ("lost", "Q"),
)
"""(name, struct code) of each header field, in order."""

STREAM_HEADER = struct.Struct("<" + "".join(code for _, code in STREAM_HEADER_FIELDS))
