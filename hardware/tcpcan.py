"""A loopback-only CAN transport between processes, as a python-can interface.

python-can's ``virtual`` bus joins buses inside one process only.  To run the emulated SEA
device in a process of its own (so that killing the control process leaves the device — and
its watchdog — running, as with real hardware), this interface carries CAN frames over one
TCP connection on the loopback address:

    device:  can.Bus(interface="sealab-tcp", channel="127.0.0.1:29536", listen=True)
    host:    can.Bus(interface="sealab-tcp", channel="127.0.0.1:29536")

It is registered as a python-can plugin (entry point ``can.interface`` → ``sealab-tcp`` in
``pyproject.toml``), so ``sealab serve --backend can --can-interface sealab-tcp --can-channel
127.0.0.1:29536`` uses it like any other interface (``sealab emulated-device --channel
127.0.0.1:29536 --listen`` is the device at its other end).  Point to point: the listening side
accepts one peer at a time (a new peer replaces a dropped one); frames sent while no peer is
connected are lost, as on a bus with no other node.  A peer that went is dropped only once
everything it sent has been read: the last frames of a closing peer (a backend's stop) are
never lost to a send that found it gone.  Only loopback addresses are accepted.
A listening end may bind port 0: the system picks a free port (:attr:`TcpCanBus.port`).

CAN-FD frames (``is_fd``, up to 64 bytes, ``bitrate_switch``, ``error_state_indicator``) are
carried as they are (the emulated moteus runs on it).  ``preserve_timestamps=True`` sends each
frame's own ``Message.timestamp`` (when set) instead of the time of sending, as python-can's
``virtual`` interface does: an emulated driver stamps its replies so that the host can look up
the simulator's state behind each.

Wire format per frame, little-endian: timestamp f64 (s), arbitration id u32, DLC u8 (the
data length in bytes for FD frames), flags u8 (bit 0 extended id, bit 1 remote, bit 2 error
frame, bit 3 FD, bit 4 bit-rate switch, bit 5 error state indicator), 2 bytes padding, then 8
data bytes (classic frames: 24 bytes in all) or, for an FD frame, its DLC data bytes.
"""

from __future__ import annotations

import ipaddress
import select
import socket
import struct
import time
from typing import Any

import can

__all__ = ["TcpCanBus", "parse_channel"]

_FRAME = struct.Struct("<dIBB2x8s")
_HEAD = struct.Struct("<dIBB2x")
_FD, _BRS, _ESI = 8, 16, 32


def parse_channel(channel: Any, *, allow_any_port: bool = False) -> tuple[str, int]:
    """``"127.0.0.1:29536"`` → ``("127.0.0.1", 29536)``; refuses non-loopback hosts (port 0,
    "any free port", only with ``allow_any_port``)."""
    if not isinstance(channel, str) or ":" not in channel:
        raise ValueError(f"channel must be 'host:port' on the loopback address, got {channel!r}")
    host, _, port_s = channel.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_s)
        loop = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        raise ValueError(f"channel must be 'host:port' on the loopback address, got {channel!r}") from None
    if not loop:
        raise ValueError(f"sealab-tcp carries CAN frames on the loopback address only, not {host!r}")
    if not (0 if allow_any_port else 1) <= port < 65536:
        raise ValueError(f"port must be in 1..65535, got {port}")
    return host, port


class TcpCanBus(can.BusABC):
    """One end of a loopback TCP "CAN bus" (see the module docstring).

    ``listen=True`` binds ``channel`` (port 0: a free one, then :attr:`port`) and accepts the
    peer; otherwise connects to it, retrying for ``connect_timeout_s`` seconds.
    ``preserve_timestamps``: send the frames' own timestamps (see the module docstring).
    Raises ``can.CanInitializationError`` when that fails, ``can.CanOperationError`` when the
    peer is lost while sending.
    """

    def __init__(self, channel: Any, *, listen: bool = False, connect_timeout_s: float = 5.0,
                 preserve_timestamps: bool = False, **kwargs: Any) -> None:
        self.host, self.port = parse_channel(channel, allow_any_port=listen)
        self.preserve_timestamps = preserve_timestamps
        self.channel_info = f"sealab-tcp {'listening on' if listen else 'to'} {self.host}:{self.port}"
        self.listen = listen
        self._server: socket.socket | None = None
        self._sock: socket.socket | None = None
        self._buf = b""
        self._peer_gone = False  #: (listening end) a send found the peer gone; its frames are still read
        try:
            if listen:
                srv = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET)
                srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                srv.bind((self.host, self.port))
                srv.listen(1)
                srv.setblocking(False)
                self._server = srv
                self.port = srv.getsockname()[1]
                self.channel_info = f"sealab-tcp listening on {self.host}:{self.port}"
            else:
                deadline = time.monotonic() + connect_timeout_s
                while True:
                    try:
                        self._sock = socket.create_connection((self.host, self.port), timeout=1.0)
                        break
                    except OSError:
                        if time.monotonic() > deadline:
                            raise
                        time.sleep(0.05)
                self._tune(self._sock)
        except OSError as exc:
            raise can.CanInitializationError(f"sealab-tcp {self.host}:{self.port}: {exc}") from exc
        super().__init__(channel=channel, **{k: v for k, v in kwargs.items() if k in ("can_filters",)})

    @staticmethod
    def _tune(sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(True)
        sock.settimeout(None)

    def _accept(self) -> None:
        if self._server is None:
            return
        try:
            conn, _ = self._server.accept()
        except (BlockingIOError, OSError):
            return
        if self._sock is not None:
            self._sock.close()
        self._tune(conn)
        self._sock, self._buf = conn, b""

    def _drop_peer(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock, self._buf, self._peer_gone = None, b"", False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._peer_gone:
            return  # a peer that went: the frame is lost, as on a real bus alone
        if self._sock is None:
            self._accept()
            if self._sock is None:
                return  # nobody on the bus: the frame is lost, as on a real bus alone
        flags = (1 if msg.is_extended_id else 0) | (2 if msg.is_remote_frame else 0) | (4 if msg.is_error_frame else 0)
        stamp = msg.timestamp if self.preserve_timestamps and msg.timestamp else time.time()
        if msg.is_fd:
            flags |= _FD | (_BRS if msg.bitrate_switch else 0) | (_ESI if msg.error_state_indicator else 0)
            data = bytes(msg.data)[:64]
            frame = _HEAD.pack(stamp, msg.arbitration_id, len(data), flags) + data
        else:
            frame = _FRAME.pack(stamp, msg.arbitration_id, msg.dlc, flags, bytes(msg.data)[:8].ljust(8, b"\0"))
        try:
            self._sock.sendall(frame)
        except OSError as exc:
            if not self.listen:
                self._drop_peer()
                raise can.CanOperationError(f"sealab-tcp peer lost: {exc}") from exc
            # the peer is gone, but what it sent before it went is still to be read (a
            # backend's closing stop among it): the link is dropped once the reads reach its end
            self._peer_gone = True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._sock is None:
                self._accept()
            msg = self._take_frame() if self._sock is not None else None
            if msg is not None:
                return msg, False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            waiting = [s for s in (self._sock, self._server if self._sock is None else None) if s is not None]
            if not waiting:
                return None, False
            ready, _, _ = select.select(waiting, [], [], remaining)
            if not ready:
                return None, False
            if self._sock is not None and self._sock in ready:
                try:
                    chunk = self._sock.recv(65536)
                except OSError:
                    chunk = b""
                if not chunk:
                    self._drop_peer()
                    if not self.listen:
                        raise can.CanOperationError("sealab-tcp peer closed the connection")
                    continue
                self._buf += chunk
            if deadline is not None and time.monotonic() >= deadline and not self._frame_ready():
                return None, False

    def _frame_ready(self) -> bool:
        buf = self._buf
        if len(buf) < _HEAD.size:
            return False
        return len(buf) >= _HEAD.size + (buf[12] if buf[13] & _FD else 8)

    def _take_frame(self) -> can.Message | None:
        """The first complete frame in the receive buffer, if any."""
        if not self._frame_ready():
            return None
        ts, arb, dlc, flags = _HEAD.unpack_from(self._buf)
        n = dlc if flags & _FD else 8
        data = self._buf[_HEAD.size:_HEAD.size + n]
        self._buf = self._buf[_HEAD.size + n:]
        if flags & _FD:
            return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & 1), is_fd=True,
                               bitrate_switch=bool(flags & _BRS), error_state_indicator=bool(flags & _ESI),
                               data=data, channel=self.channel_info)
        return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & 1),
                           is_remote_frame=bool(flags & 2), is_error_frame=bool(flags & 4), dlc=dlc,
                           data=data[:dlc], channel=self.channel_info)

    def shutdown(self) -> None:
        super().shutdown()
        self._drop_peer()
        if self._server is not None:
            self._server.close()
            self._server = None
