"""The live Foxglove connection of ``sealab serve``: :class:`FoxgloveLive`.

A foxglove-sdk WebSocket server (on a loopback port of its own, behind the
:class:`~server.api.foxglove_live.gate.Gate` that users connect to) with these channels:

=========================  ======================  ==============================================
topic                      schema (encoding)       content
=========================  ======================  ==============================================
``/sealab/records``        ``sealab.Record``       every record of the ring (2 kHz), one message
                           (protobuf)              each, in seq order, none left out
``/sealab/records_100hz``  ``sealab.Record``       the records whose ``seq`` is a multiple of
                                                   tick rate / 100 (every 20th at 2 kHz)
``/tf/link``, ``/tf/motor``  ``foxglove.FrameTransform``  base → link (rotation about z by q) and
                                                   base → motor (z = −0.1 m, rotation by θ), 50 Hz
``/sealab/mode``           ``sealab.ModeChange``   the mode of the first record a subscriber
                                                   gets (previous −1), then every change
``/sealab/fault``          ``sealab.FaultChange``  likewise for the fault bitmask
``/sealab/command``        ``sealab.Event``        every command this server applied (REST, panel,
                                                   Foxglove parameter sets), with its version
``/sealab/param``          ``sealab.Event``        the tunable parameters that changed (from any
                                                   source: panel, REST, preset, Foxglove)
=========================  ======================  ==============================================

Schemas are protobuf ``FileDescriptorSet`` s from :mod:`server.protocol.proto` (the record
layout is the one definition) and the SDK's own ``foxglove.FrameTransform``; the topics and
schemas are those of the recordings (the topic names are imported from
:mod:`server.recording.mcap_io`), so one Foxglove layout serves both.  A message's log
time is the sample's time on the wall clock (``t_ns`` + the segment's wall − monotonic
offset); the server also broadcasts that time (Foxglove's ``time`` capability).

Rates: Foxglove's protocol has no per-subscription rate, so a client picks one by the
channel it subscribes to (full rate or 100 Hz; add a rate to :data:`DECIMATED_RATES_HZ`).

The publisher is one thread: every :data:`POLL_S` it takes the records after the last seq it
sent (:meth:`StateSegment.since`, as the recorder and the stream read the ring), encodes them
with one numpy copy (:func:`server.protocol.proto.encode_records`) and hands them to the SDK,
which queues up to :data:`BACKLOG_MESSAGES` messages per client (the oldest are dropped past
that: a client that stalls longer loses samples, the loop never waits).  With no subscriber
it only follows the ring's head, every :data:`IDLE_POLL_S` (a first subscriber's first batch
may then reach up to that far back).  Parameters: :mod:`server.api.foxglove_live.parameters`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Iterable
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import FrameTransformChannel
from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

from server.api.foxglove_live.gate import THREAD_PREFIX, Gate, name_thread
from server.api.foxglove_live.parameters import ParameterBridge, to_parameter
from server.api.hub import Hub
from server.api.security import ControlLease, TokenCheck, url_host
from server.protocol import proto
from server.recording.mcap_io import FAULT_TOPIC, MODE_TOPIC, RECORDS_TOPIC, TF_LINK_TOPIC, TF_MOTOR_TOPIC, topic_for

__all__ = ["BACKLOG_MESSAGES", "COMMAND_TOPIC", "DECIMATED_RATES_HZ", "FAULT_TOPIC", "FoxgloveLive", "IDLE_POLL_S",
           "MODE_TOPIC", "PARAM_TOPIC", "POLL_S", "RECORD_TOPIC", "TF_LINK_TOPIC", "TF_MOTOR_TOPIC", "TF_RATE_HZ",
           "decimated_topic"]

log = logging.getLogger("sealab.foxglove")

RECORD_TOPIC = RECORDS_TOPIC
DECIMATED_RATES_HZ: tuple[float, ...] = (100.0,)
"""The rates (Hz) offered besides the full one, each on :func:`decimated_topic`."""
TF_RATE_HZ = 50.0
"""Rate of the transforms, Hz (the 3D panel draws at the display's rate)."""
MOTOR_Z_M = -0.1
"""Height of the motor frame below the link's, m (as in the recordings)."""
COMMAND_TOPIC = topic_for("command")
PARAM_TOPIC = topic_for("param")

POLL_S = 0.004
"""Period of the publisher while a client subscribes to a record-like topic, s (8 records at
2 kHz per batch)."""
IDLE_POLL_S = 0.05
"""Period of the publisher while no client subscribes to one, s: it only follows the ring's
head and the parameters (at 250 wake-ups/s it cost an idle server 1 % of a core)."""
BACKLOG_MESSAGES = 16384
"""Messages the SDK queues per client before it drops the oldest (8 s at full rate)."""
STATUS_POLL_S = 0.05
"""How often the loop's published configuration is checked for parameter changes, s."""
MAX_BATCH = 16384
"""Records taken from the ring in one pass at most (a catch-up after a stall)."""


def decimated_topic(rate_hz: float) -> str:
    """The topic of the records at ``rate_hz`` (``/sealab/records_100hz``)."""
    return f"{RECORD_TOPIC}_{rate_hz:g}hz"


def _protobuf_channel(ctx: foxglove.Context, topic: str, message: str, descriptor_set: bytes,
                      metadata: dict[str, str] | None = None) -> foxglove.Channel:
    schema = foxglove.Schema(name=message, encoding="protobuf", data=descriptor_set)
    return foxglove.Channel(topic, schema=schema, message_encoding="protobuf", context=ctx, metadata=metadata)


class _Listener(foxglove.ServerListener):
    """The SDK's callbacks: parameters only (subscriptions are read with ``has_sinks``)."""

    def __init__(self, params: ParameterBridge) -> None:
        self.params = params

    def on_get_parameters(self, client: Any, param_names: list[str], request_id: str | None = None) -> list[Any]:
        try:
            return self.params.get(param_names)
        except Exception:  # noqa: BLE001 - an exception must not reach the SDK's thread
            log.exception("foxglove: get parameters failed")
            return []

    def on_set_parameters(self, client: Any, parameters: list[Any], request_id: str | None = None) -> list[Any]:
        try:
            return self.params.set(parameters)
        except Exception:  # noqa: BLE001 - as above; nothing was applied unless the loop said so
            log.exception("foxglove: set parameters failed")
            return []


class FoxgloveLive:
    """The Foxglove WebSocket server of a loop, reached at ``host``:``port``.

    ``token``: required from every client when set (``?token=`` or ``Authorization: Bearer``);
    ``cors_origins``: browser origins allowed besides Foxglove's app.  The constructor only
    binds the port (raises :class:`~server.api.foxglove_live.gate.PortBusy`), so a busy port
    is known before anything else starts; :meth:`start` serves a hub's loop under the web
    server's control lease, and :meth:`stop` ends everything (safe to call twice, and
    before :meth:`start`).
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8001, token: str | None = None,
                 cors_origins: tuple[str, ...] = ()) -> None:
        self.gate = Gate(host, port, token_ok=TokenCheck(token), allowed_origins=tuple(cors_origins))
        self.hub: Hub | None = None
        self.params: ParameterBridge | None = None
        self.server: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last: dict[str, int | None] = {"mode": None, "fault": None}
        #: records the publisher could not take from the ring in time (0 unless it stalled > 30 s)
        self.lost = 0
        #: full-rate records handed to the SDK
        self.sent = 0

    @property
    def port(self) -> int:
        """The port users connect to."""
        return self.gate.port

    @property
    def url(self) -> str:
        return f"ws://{url_host(self.gate.host)}:{self.port}/"

    # -- life cycle ------------------------------------------------------------------------
    def start(self, hub: Hub, lease: ControlLease) -> None:
        """Serve ``hub``'s loop: start the SDK server, the gate and the publisher; parameter
        sets respect ``lease`` (the web server's)."""
        self.hub = hub
        self.params = ParameterBridge(hub, lease, report=self._report)
        self._ctx = ctx = foxglove.Context()  # kept: the channels live as long as their context
        rate = hub.seg.tick_rate_hz
        rec_fds = proto.record_file_descriptor_set()
        ev_fds = proto.events_file_descriptor_set()
        self._record = _protobuf_channel(ctx, RECORD_TOPIC, proto.RECORD_MESSAGE, rec_fds, {"rate_hz": f"{rate:g}"})
        self._decimated = [(max(1, round(rate / r)), _protobuf_channel(ctx, decimated_topic(r), proto.RECORD_MESSAGE,
                                                                        rec_fds, {"rate_hz": f"{r:g}"}))
                           for r in DECIMATED_RATES_HZ]
        self._tf_every = max(1, round(rate / TF_RATE_HZ))
        self._tf = [(FrameTransformChannel(TF_LINK_TOPIC, context=ctx), "link", 0.0),
                    (FrameTransformChannel(TF_MOTOR_TOPIC, context=ctx), "motor", MOTOR_Z_M)]
        self._mode = _protobuf_channel(ctx, MODE_TOPIC, proto.MODE_CHANGE_MESSAGE, ev_fds)
        self._fault = _protobuf_channel(ctx, FAULT_TOPIC, proto.FAULT_CHANGE_MESSAGE, ev_fds)
        self._command = _protobuf_channel(ctx, COMMAND_TOPIC, proto.EVENT_MESSAGE, ev_fds)
        self._param = _protobuf_channel(ctx, PARAM_TOPIC, proto.EVENT_MESSAGE, ev_fds)
        h = hub.seg.header()
        self.clock_offset_ns = int(h["start_time_ns"]) - int(h["start_monotonic_ns"])
        self.server = foxglove.start_server(
            name="SEA Lab", host="127.0.0.1", port=0, context=ctx, server_listener=_Listener(self.params),
            capabilities=[foxglove.Capability.Parameters, foxglove.Capability.Time],
            message_backlog_size=BACKLOG_MESSAGES)
        self.gate.start(self.server.port)
        hub.listeners.append(self._on_command)
        self._thread = threading.Thread(target=self._run, name="foxglove-publisher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Close the gate (clients disconnected), stop the publisher and the SDK server."""
        self._stop.set()
        if self.hub is not None:
            with contextlib.suppress(ValueError):
                self.hub.listeners.remove(self._on_command)
        self.gate.close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self.server is not None:
            self.server.stop()
            self.server = None

    # -- events ----------------------------------------------------------------------------
    def _wall_ns(self, t_ns: int) -> int:
        return max(0, int(t_ns) + self.clock_offset_ns)

    def _report(self, text: str) -> None:
        server = self.server
        if server is not None:
            server.publish_status(text, foxglove.StatusLevel.Error, id=f"sealab-refused-{time.monotonic_ns()}")

    def _on_command(self, cmd: dict[str, Any]) -> None:
        """A command the server applied (the hub's listener): on ``/sealab/command``."""
        if not self._command.has_sinks():
            return
        now = time.monotonic_ns()
        try:
            self._command.log(proto.encode_event("command", cmd, now), log_time=self._wall_ns(now))
        except (ValueError, TypeError):  # not JSON-able: never fail a command because of a viewer
            log.warning("foxglove: command not published: %r", cmd)

    def _param_changes(self, last: dict[str, Any]) -> dict[str, Any]:
        """The tunable values now; publishes those that differ from ``last``."""
        try:
            now_values = self.params.values()
        except Exception:  # noqa: BLE001 - no status yet (503), or the loop went away
            return last
        changed = {k: v for k, v in now_values.items() if last.get(k) != v}
        if changed and last:
            self.server.publish_parameter_values([to_parameter(k, v) for k, v in changed.items()])
            if self._param.has_sinks():
                t = time.monotonic_ns()
                self._param.log(proto.encode_event("param", changed, t), log_time=self._wall_ns(t))
        return now_values

    def _changes(self, key: str, channel: foxglove.Channel, recs: np.ndarray) -> None:
        """Mode or fault changes in ``recs`` on ``channel`` (the first record's value when the
        channel has just been subscribed)."""
        if not channel.has_sinks():
            self._last[key] = None
            return
        vals = recs[key].astype(np.int64)
        prev = self._last[key]
        idx = np.nonzero(np.diff(vals))[0] + 1
        if prev is None or prev != vals[0]:
            idx = np.concatenate(([0], idx))
        encode = proto.encode_mode_change if key == "mode" else proto.encode_fault_change
        for i in idx.tolist():
            before = prev if i == 0 else int(vals[i - 1])
            channel.log(encode(int(recs["seq"][i]), int(recs["t_ns"][i]), int(vals[i]), before),
                        log_time=self._wall_ns(recs["t_ns"][i]))
        self._last[key] = int(vals[-1])

    def _transforms(self, recs: np.ndarray) -> None:
        sel = recs[recs["seq"] % self._tf_every == 0]
        if not len(sel):
            return
        for channel, child, z_m in self._tf:
            if not channel.has_sinks():
                continue
            truth, meas = ("q_true_rad", "q_rad") if child == "link" else ("theta_true_rad", "theta_rad")
            ang = np.nan_to_num(np.where(np.isfinite(sel[truth]), sel[truth], sel[meas]))
            for t, a in zip((sel["t_ns"] + self.clock_offset_ns).tolist(), ang.tolist()):
                sec, nsec = divmod(max(0, t), 1_000_000_000)
                channel.log(FrameTransform(timestamp=Timestamp(sec=sec, nsec=nsec), parent_frame_id="base",
                                           child_frame_id=child, translation=Vector3(x=0.0, y=0.0, z=z_m),
                                           rotation=Quaternion(x=0.0, y=0.0, z=math.sin(a / 2), w=math.cos(a / 2))),
                            log_time=t)

    @staticmethod
    def _log_all(channel: foxglove.Channel, recs: np.ndarray, log_times: Iterable[int]) -> int:
        base = channel.base  # the SDK's own channel: skips the wrapper's type checks per message
        n = 0
        for msg, t in zip(proto.encode_records(recs), log_times):
            base.log(msg, t)
            n += 1
        return n

    # -- the publisher -----------------------------------------------------------------------
    def _run(self) -> None:
        name_thread(THREAD_PREFIX + "publisher")
        seg = self.hub.seg
        seq = seg.write_count - 1
        params_last: dict[str, Any] = self._param_changes({})
        status_version = seg.status_version
        next_status = 0.0
        record_like = [self._record, *(c for _, c in self._decimated), *(c for c, _, _ in self._tf),
                       self._mode, self._fault]
        period_s = POLL_S
        while not self._stop.wait(period_s):
            try:
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + STATUS_POLL_S
                    if seg.status_version != status_version:
                        status_version = seg.status_version
                        params_last = self._param_changes(params_last)
                if not any(c.has_sinks() for c in record_like):
                    seq = seg.write_count - 1  # nobody listens: follow the head
                    self._last = {"mode": None, "fault": None}
                    period_s = IDLE_POLL_S
                    continue
                period_s = POLL_S
                res = seg.since(seq, max_records=MAX_BATCH)
                self.lost += res.lost
                recs = res.records
                seq = res.last_seq
                if not recs.size:
                    continue
                wall = recs["t_ns"] + self.clock_offset_ns
                if self._record.has_sinks():
                    self.sent += self._log_all(self._record, recs, wall.tolist())
                for every, channel in self._decimated:
                    if channel.has_sinks():
                        keep = recs["seq"] % every == 0
                        self._log_all(channel, recs[keep], wall[keep].tolist())
                self._transforms(recs)
                self._changes("mode", self._mode, recs)
                self._changes("fault", self._fault, recs)
                self.server.broadcast_time(int(wall[-1]))
            except Exception:  # noqa: BLE001 - a viewer's publisher must never take the server down
                log.exception("foxglove: publisher error (continuing)")
                time.sleep(0.5)
