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
connected are lost, as on a bus with no other node.  Only loopback addresses are accepted.

Wire format per frame, 24 bytes, little-endian: timestamp f64 (s), arbitration id u32, DLC
u8, flags u8 (bit 0 extended id, bit 1 remote, bit 2 error frame), 2 bytes padding, 8 data
bytes.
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


def parse_channel(channel: Any) -> tuple[str, int]:
    """``"127.0.0.1:29536"`` → ``("127.0.0.1", 29536)``; refuses non-loopback hosts."""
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
    if not 0 < port < 65536:
        raise ValueError(f"port must be in 1..65535, got {port}")
    return host, port


class TcpCanBus(can.BusABC):
    """One end of a loopback TCP "CAN bus" (see the module docstring).

    ``listen=True`` binds ``channel`` and accepts the peer; otherwise connects to it,
    retrying for ``connect_timeout_s`` seconds.  Raises ``can.CanInitializationError`` when
    that fails, ``can.CanOperationError`` when the peer is lost while sending.
    """

    def __init__(self, channel: Any, *, listen: bool = False, connect_timeout_s: float = 5.0, **kwargs: Any) -> None:
        self.host, self.port = parse_channel(channel)
        self.channel_info = f"sealab-tcp {'listening on' if listen else 'to'} {self.host}:{self.port}"
        self.listen = listen
        self._server: socket.socket | None = None
        self._sock: socket.socket | None = None
        self._buf = b""
        try:
            if listen:
                srv = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET)
                srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                srv.bind((self.host, self.port))
                srv.listen(1)
                srv.setblocking(False)
                self._server = srv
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
        self._sock, self._buf = None, b""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._sock is None:
            self._accept()
            if self._sock is None:
                return  # nobody on the bus: the frame is lost, as on a real bus alone
        flags = (1 if msg.is_extended_id else 0) | (2 if msg.is_remote_frame else 0) | (4 if msg.is_error_frame else 0)
        data = bytes(msg.data)[:8]
        frame = _FRAME.pack(time.time(), msg.arbitration_id, msg.dlc, flags, data.ljust(8, b"\0"))
        try:
            self._sock.sendall(frame)
        except OSError as exc:
            self._drop_peer()
            if not self.listen:
                raise can.CanOperationError(f"sealab-tcp peer lost: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._sock is None:
                self._accept()
            if self._sock is not None and len(self._buf) >= _FRAME.size:
                ts, arb, dlc, flags, data = _FRAME.unpack_from(self._buf)
                self._buf = self._buf[_FRAME.size:]
                return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & 1),
                                   is_remote_frame=bool(flags & 2), is_error_frame=bool(flags & 4), dlc=dlc,
                                   data=data[:dlc], channel=self.channel_info), False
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
            if deadline is not None and time.monotonic() >= deadline and len(self._buf) < _FRAME.size:
                return None, False

    def shutdown(self) -> None:
        super().shutdown()
        self._drop_peer()
        if self._server is not None:
            self._server.close()
            self._server = None
