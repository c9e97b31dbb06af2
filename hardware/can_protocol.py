"""The SEA actuator CAN protocol as pure functions: frames <-> bytes, counts <-> angles.

No bus I/O here: :mod:`hardware.can_backend` (host side) and :mod:`hardware.emulated_device`
(device side) only move the bytes these functions make.  The frame layouts live in one
place, ``hardware/sea_protocol.dbc``, encoded and decoded with cantools; the prose
specification for firmware authors is ``docs/can-protocol.md``.

Frames (CAN 2.0A, 11-bit IDs, little-endian signals; IDs for node ``n`` = base + n)::

    SEA_CMD        0x100+n  host -> device  4 B  torque (0.5 mN·m/bit), seq, enable, clear-fault
    SEA_FB         0x180+n  device -> host  8 B  motor/link encoder counts, seq echo, status bits
    SEA_CONFIG     0x600+n  host -> device  8 B  protocol version, token, watchdog, torque limit
    SEA_HEARTBEAT  0x700+n  device -> host  8 B  version, token echo, state, fault code, config

Raises :class:`ProtocolError` (a ``ValueError``) for a frame that cannot be decoded or a
value that cannot be encoded.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cantools
import cantools.database

from control_core.params import SensorParams
from hardware.base import Status

__all__ = [
    "CMD_BASE_ID",
    "CONFIG_BASE_ID",
    "DBC_PATH",
    "DEVICE_ENABLED",
    "DeviceState",
    "EncoderScale",
    "FB_BASE_ID",
    "FaultCode",
    "FeedbackFrame",
    "ConfigFrame",
    "CountUnwrapper",
    "FrameKind",
    "HEARTBEAT_BASE_ID",
    "HeartbeatFrame",
    "PROTOCOL_VERSION",
    "ProtocolError",
    "TORQUE_LSB_NM",
    "TORQUE_MAX_NM",
    "TorqueCommand",
    "WATCHDOG_LSB_S",
    "classify",
    "decode_command",
    "decode_config",
    "decode_feedback",
    "decode_heartbeat",
    "encode_command",
    "encode_config",
    "encode_feedback",
    "encode_heartbeat",
    "feedback_status",
    "frame_bits",
    "frame_id",
    "frame_time_s",
    "load_database",
    "wrap_counts",
]

DBC_PATH = Path(__file__).with_name("sea_protocol.dbc")
"""The DBC file that defines every frame (IDs there are for node 1)."""

PROTOCOL_VERSION = 1
"""Version carried in SEA_CONFIG and SEA_HEARTBEAT; both ends must agree."""

CMD_BASE_ID = 0x100
FB_BASE_ID = 0x180
CONFIG_BASE_ID = 0x600
HEARTBEAT_BASE_ID = 0x700
NODE_ID_MAX = 15
"""Node IDs are 1..15 (the low 4 bits of the arbitration ID)."""

TORQUE_LSB_NM = 0.0005
"""Torque scale of SEA_CMD.TorqueCmd and the torque limits: 0.5 mN·m per bit (link side)."""
TORQUE_MAX_NM = 32767 * TORQUE_LSB_NM
"""Largest encodable torque, N·m (16.3835 N·m: twice the 8 N·m actuator limit)."""
WATCHDOG_LSB_S = 1e-4
"""Watchdog timeout scale: 0.1 ms per bit (max 6.5535 s)."""

DEVICE_ENABLED = 1 << 16
"""Backend-specific :class:`~hardware.base.Status` bit: the device applies torque."""

MOTOR_COUNT_BITS = 32
LINK_COUNT_BITS = 16


class ProtocolError(ValueError):
    """A frame has the wrong length, an invalid field, or a value cannot be encoded."""


class FrameKind(enum.IntEnum):
    """Frame type; the value is the base arbitration ID (node 0)."""

    CMD = CMD_BASE_ID
    FB = FB_BASE_ID
    CONFIG = CONFIG_BASE_ID
    HEARTBEAT = HEARTBEAT_BASE_ID


_MESSAGE_NAMES = {
    FrameKind.CMD: "SEA_CMD",
    FrameKind.FB: "SEA_FB",
    FrameKind.CONFIG: "SEA_CONFIG",
    FrameKind.HEARTBEAT: "SEA_HEARTBEAT",
}


class DeviceState(enum.IntEnum):
    """SEA_HEARTBEAT.DeviceState."""

    UNCONFIGURED = 0
    DISABLED = 1
    ENABLED = 2
    FAULT = 3


class FaultCode(enum.IntEnum):
    """SEA_HEARTBEAT.FaultCode: why the device is in FAULT."""

    NONE = 0
    WATCHDOG = 1
    ENCODER = 2
    OVERCURRENT = 3
    OVERTEMPERATURE = 4
    UNDERVOLTAGE = 5
    ESTOP = 6
    CONFIG_REJECTED = 7
    INTERNAL = 8


# -- frames ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """SEA_CMD: the torque of one control tick."""

    torque_Nm: float
    """Motor torque, link side, N·m (sent with 0.5 mN·m resolution, clamped to ±16.38 N·m)."""
    seq: int
    """Sequence counter 0..255, echoed in the answering SEA_FB."""
    enable: bool = True
    """Apply the torque (False: zero torque, device DISABLED)."""
    clear_fault: bool = False
    """Clear a latched fault (only honoured with ``enable`` False)."""


@dataclass(frozen=True, slots=True)
class FeedbackFrame:
    """SEA_FB: encoder counts latched for one command, and the device status bits."""

    motor_counts: int
    """Motor-shaft quadrature counts (before the reducer), any integer; sent modulo 2^32."""
    link_counts: int
    """Link quadrature counts, any integer; sent modulo 2^16."""
    seq: int
    """Seq of the answered SEA_CMD (the ConfigToken when ``initial``)."""
    enabled: bool = False
    fault: bool = False
    torque_limited: bool = False
    encoder_error: bool = False
    watchdog: bool = False
    estop: bool = False
    initial: bool = False
    """The start-up sample sent after an accepted SEA_CONFIG."""


@dataclass(frozen=True, slots=True)
class ConfigFrame:
    """SEA_CONFIG: the start-up configuration the host asks for."""

    token: int
    """Nonzero token 1..255, echoed in SEA_HEARTBEAT."""
    watchdog_timeout_s: float = 0.010
    """Command watchdog while ENABLED, s (0.1 ms resolution, 0.1 ms .. 6.5535 s)."""
    torque_limit_Nm: float = 8.0
    """Torque limit the device enforces, N·m (0.5 mN·m resolution)."""
    command_period_s: float = 0.0005
    """Nominal command period, s (sent in µs; informative)."""
    protocol_version: int = PROTOCOL_VERSION


@dataclass(frozen=True, slots=True)
class HeartbeatFrame:
    """SEA_HEARTBEAT: device state and the configuration in force."""

    state: DeviceState
    fault_code: FaultCode = FaultCode.NONE
    token: int = 0
    """Token of the last accepted SEA_CONFIG (0: none)."""
    watchdog_timeout_s: float = 0.0
    torque_limit_Nm: float = 0.0
    protocol_version: int = PROTOCOL_VERSION


# -- database --------------------------------------------------------------------------


@functools.cache
def load_database() -> cantools.database.can.Database:
    """The cantools database of ``sea_protocol.dbc`` (loaded once)."""
    return cantools.database.load_file(str(DBC_PATH))


@functools.cache
def _message(kind: FrameKind) -> cantools.database.can.Message:
    return load_database().get_message_by_name(_MESSAGE_NAMES[kind])


def _check_node(node_id: int) -> None:
    if not (isinstance(node_id, int) and 1 <= node_id <= NODE_ID_MAX):
        raise ProtocolError(f"node_id must be an integer in 1..{NODE_ID_MAX}, got {node_id!r}")


def frame_id(kind: FrameKind, node_id: int) -> int:
    """Arbitration ID of frame ``kind`` for node ``node_id`` (1..15)."""
    _check_node(node_id)
    return int(kind) + node_id


def classify(arbitration_id: int) -> tuple[FrameKind, int] | None:
    """``(kind, node_id)`` of an arbitration ID, or None if it is not a protocol frame."""
    node = arbitration_id & 0x7F
    base = arbitration_id - node
    if not 1 <= node <= NODE_ID_MAX:
        return None
    try:
        return FrameKind(base), node
    except ValueError:
        return None


def _decode(kind: FrameKind, data: bytes | bytearray) -> dict[str, float | int]:
    msg = _message(kind)
    if len(data) != msg.length:
        raise ProtocolError(f"{msg.name} must be {msg.length} bytes, got {len(data)}")
    try:
        return msg.decode(bytes(data), decode_choices=False)  # type: ignore[return-value]
    except Exception as exc:  # cantools raises several types
        raise ProtocolError(f"cannot decode {msg.name}: {exc}") from exc


def _encode(kind: FrameKind, values: dict[str, float | int]) -> bytes:
    try:
        return bytes(_message(kind).encode(values, strict=False))
    except Exception as exc:  # cantools raises several types
        raise ProtocolError(f"cannot encode {_MESSAGE_NAMES[kind]}: {exc}") from exc


def _check_byte(name: str, value: int) -> int:
    if not (isinstance(value, int) and 0 <= value <= 255):
        raise ProtocolError(f"{name} must be an integer in 0..255, got {value!r}")
    return value


def _torque_field(name: str, torque_Nm: float, *, signed: bool) -> float:
    if not math.isfinite(torque_Nm):
        raise ProtocolError(f"{name} must be finite, got {torque_Nm!r}")
    lo = -TORQUE_MAX_NM if signed else 0.0
    return min(max(float(torque_Nm), lo), TORQUE_MAX_NM)


def encode_command(cmd: TorqueCommand) -> bytes:
    """SEA_CMD payload (4 bytes); the torque is clamped to ±:data:`TORQUE_MAX_NM`.

    Raises:
        ProtocolError: non-finite torque or ``seq`` outside 0..255.
    """
    return _encode(FrameKind.CMD, {
        "TorqueCmd": _torque_field("torque_Nm", cmd.torque_Nm, signed=True),
        "Seq": _check_byte("seq", cmd.seq),
        "Enable": 1 if cmd.enable else 0,
        "ClearFault": 1 if cmd.clear_fault else 0,
        "Reserved": 0,
    })


def decode_command(data: bytes | bytearray) -> TorqueCommand:
    """Parse a SEA_CMD payload.

    Raises:
        ProtocolError: wrong length or a reserved bit set (the command is invalid).
    """
    v = _decode(FrameKind.CMD, data)
    if v["Reserved"]:
        raise ProtocolError("SEA_CMD has reserved bits set")
    return TorqueCommand(torque_Nm=float(v["TorqueCmd"]), seq=int(v["Seq"]), enable=bool(v["Enable"]),
                         clear_fault=bool(v["ClearFault"]))


def wrap_counts(counts: int, bits: int) -> int:
    """``counts`` wrapped to a signed ``bits``-bit integer (what goes on the wire)."""
    half = 1 << (bits - 1)
    return ((int(counts) + half) % (1 << bits)) - half


def encode_feedback(fb: FeedbackFrame) -> bytes:
    """SEA_FB payload (8 bytes); the counts are wrapped to int32 / int16.

    Raises:
        ProtocolError: ``seq`` outside 0..255.
    """
    return _encode(FrameKind.FB, {
        "MotorCounts": wrap_counts(fb.motor_counts, MOTOR_COUNT_BITS),
        "LinkCounts": wrap_counts(fb.link_counts, LINK_COUNT_BITS),
        "Seq": _check_byte("seq", fb.seq),
        "Enabled": int(fb.enabled), "Fault": int(fb.fault), "TorqueLimited": int(fb.torque_limited),
        "EncoderError": int(fb.encoder_error), "Watchdog": int(fb.watchdog), "Estop": int(fb.estop),
        "Initial": int(fb.initial), "Reserved": 0,
    })


def decode_feedback(data: bytes | bytearray) -> FeedbackFrame:
    """Parse a SEA_FB payload (counts as sent: wrapped; see :class:`CountUnwrapper`).

    Raises:
        ProtocolError: wrong length.
    """
    v = _decode(FrameKind.FB, data)
    return FeedbackFrame(
        motor_counts=int(v["MotorCounts"]), link_counts=int(v["LinkCounts"]), seq=int(v["Seq"]),
        enabled=bool(v["Enabled"]), fault=bool(v["Fault"]), torque_limited=bool(v["TorqueLimited"]),
        encoder_error=bool(v["EncoderError"]), watchdog=bool(v["Watchdog"]), estop=bool(v["Estop"]),
        initial=bool(v["Initial"]),
    )


def encode_config(cfg: ConfigFrame) -> bytes:
    """SEA_CONFIG payload (8 bytes).

    Raises:
        ProtocolError: token outside 1..255, watchdog outside 0.1 ms .. 6.5535 s, torque
            limit outside 0 .. 16.38 N·m, period outside 0 .. 65.535 ms.
    """
    if not 1 <= _check_byte("token", cfg.token):
        raise ProtocolError("token must be nonzero")
    wd = cfg.watchdog_timeout_s
    if not (math.isfinite(wd) and WATCHDOG_LSB_S <= wd <= 65535 * WATCHDOG_LSB_S):
        raise ProtocolError(f"watchdog_timeout_s must be in [1e-4, 6.5535] s, got {wd!r}")
    lim = cfg.torque_limit_Nm
    if not (math.isfinite(lim) and 0.0 <= lim <= TORQUE_MAX_NM):
        raise ProtocolError(f"torque_limit_Nm must be in [0, {TORQUE_MAX_NM}] N·m, got {lim!r}")
    period_us = cfg.command_period_s * 1e6
    if not (math.isfinite(period_us) and 0 <= period_us <= 65535):
        raise ProtocolError(f"command_period_s must be in [0, 0.065535] s, got {cfg.command_period_s!r}")
    return _encode(FrameKind.CONFIG, {
        "ProtocolVersion": _check_byte("protocol_version", cfg.protocol_version),
        "ConfigToken": cfg.token,
        "WatchdogTimeout": wd * 1e3,
        "TorqueLimit": lim,
        "CommandPeriod": round(period_us),
    })


def decode_config(data: bytes | bytearray) -> ConfigFrame:
    """Parse a SEA_CONFIG payload (no range checks: the device decides what it accepts)."""
    v = _decode(FrameKind.CONFIG, data)
    return ConfigFrame(token=int(v["ConfigToken"]), watchdog_timeout_s=float(v["WatchdogTimeout"]) * 1e-3,
                       torque_limit_Nm=float(v["TorqueLimit"]), command_period_s=float(v["CommandPeriod"]) * 1e-6,
                       protocol_version=int(v["ProtocolVersion"]))


def encode_heartbeat(hb: HeartbeatFrame) -> bytes:
    """SEA_HEARTBEAT payload (8 bytes)."""
    return _encode(FrameKind.HEARTBEAT, {
        "ProtocolVersion": _check_byte("protocol_version", hb.protocol_version),
        "ConfigToken": _check_byte("token", hb.token),
        "DeviceState": int(hb.state),
        "FaultCode": int(hb.fault_code),
        "WatchdogTimeout": min(max(hb.watchdog_timeout_s, 0.0), 65535 * WATCHDOG_LSB_S) * 1e3,
        "TorqueLimit": _torque_field("torque_limit_Nm", hb.torque_limit_Nm, signed=False),
    })


def decode_heartbeat(data: bytes | bytearray) -> HeartbeatFrame:
    """Parse a SEA_HEARTBEAT payload.

    Raises:
        ProtocolError: wrong length or an unknown state (unknown fault codes map to INTERNAL).
    """
    v = _decode(FrameKind.HEARTBEAT, data)
    try:
        state = DeviceState(int(v["DeviceState"]))
    except ValueError:
        raise ProtocolError(f"unknown DeviceState {v['DeviceState']}") from None
    try:
        code = FaultCode(int(v["FaultCode"]))
    except ValueError:
        code = FaultCode.INTERNAL
    return HeartbeatFrame(state=state, fault_code=code, token=int(v["ConfigToken"]),
                          watchdog_timeout_s=float(v["WatchdogTimeout"]) * 1e-3,
                          torque_limit_Nm=float(v["TorqueLimit"]), protocol_version=int(v["ProtocolVersion"]))


def feedback_status(fb: FeedbackFrame) -> int:
    """The :class:`~hardware.base.Status` bits of a feedback frame (plus :data:`DEVICE_ENABLED`)."""
    s = 0
    if fb.fault:
        s |= Status.FAULT
    if fb.torque_limited:
        s |= Status.TORQUE_LIMITED
    if fb.encoder_error:
        s |= Status.ENCODER_ERROR
    if fb.watchdog:
        s |= Status.WATCHDOG
    if fb.estop:
        s |= Status.ESTOP
    if fb.enabled:
        s |= DEVICE_ENABLED
    return int(s)


# -- encoders --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EncoderScale:
    """Count <-> angle scales of the two encoders, link side.

    Motor encoder: ``4·motor_ppr`` counts per motor revolution, on the motor shaft before the
    reducer of ratio ``reduction``, so one count is 2π/(4·2048·20) rad of the motor angle θ
    referred to the link.  Link encoder: 2π/(4·1024) rad per count.
    """

    motor_rad_per_count: float
    link_rad_per_count: float

    @classmethod
    def from_sensors(cls, sensors: SensorParams | None = None) -> EncoderScale:
        """Scales of ``sensors`` (quantisation is always on: the wire carries counts)."""
        s = sensors or SensorParams()
        return cls(motor_rad_per_count=2 * math.pi / (4 * s.motor_ppr * s.reduction),
                   link_rad_per_count=2 * math.pi / (4 * s.link_ppr))

    def motor_counts(self, theta_rad: float) -> int:
        """Motor counts for the link-side motor angle ``theta_rad`` (nearest count)."""
        return round(theta_rad / self.motor_rad_per_count)

    def link_counts(self, q_rad: float) -> int:
        """Link counts for the link angle ``q_rad`` (nearest count)."""
        return round(q_rad / self.link_rad_per_count)

    def theta_rad(self, motor_counts: int) -> float:
        """Link-side motor angle of ``motor_counts``, rad."""
        return motor_counts * self.motor_rad_per_count

    def q_rad(self, link_counts: int) -> float:
        """Link angle of ``link_counts``, rad."""
        return link_counts * self.link_rad_per_count


class CountUnwrapper:
    """Turns wrapped wire counts (signed ``bits``-bit) back into a continuous count.

    The first value is taken as is; later ones add the shortest signed difference, so the
    count may move at most 2^(bits−1)−1 between two received frames.
    """

    __slots__ = ("_bits", "_half", "_mod", "_last", "value")

    def __init__(self, bits: int) -> None:
        self._bits = bits
        self._mod = 1 << bits
        self._half = 1 << (bits - 1)
        self._last: int | None = None
        self.value = 0
        """The unwrapped count."""

    def reset(self) -> None:
        """Forget the history; the next value is taken as is."""
        self._last = None

    def update(self, raw: int) -> int:
        """Feed a wire value; return the unwrapped count."""
        if self._last is None:
            self.value = raw
        else:
            self.value += ((raw - self._last + self._half) % self._mod) - self._half
        self._last = raw
        return self.value


# -- bus timing ------------------------------------------------------------------------


def frame_bits(dlc: int, *, extended: bool = False, stuffing: bool = True) -> int:
    """Bits a classic CAN data frame of ``dlc`` bytes occupies on the bus, including the
    3-bit interframe space and (``stuffing``) the worst-case stuff bits.

    Standard frame: 47 + 8·dlc bits, of which the 34 + 8·dlc from SOF to the CRC are
    stuffed, worst case ⌊(34 + 8·dlc − 1)/4⌋ stuff bits (Davis et al., 2007).  Extended:
    67 + 8·dlc, 54 + 8·dlc stuffed.  E.g. 8 bytes: 111 bits, 135 with stuffing.

    Raises:
        ValueError: ``dlc`` outside 0..8.
    """
    if not (isinstance(dlc, int) and 0 <= dlc <= 8):
        raise ValueError(f"dlc must be 0..8 for a classic CAN frame, got {dlc!r}")
    stuffed = (54 if extended else 34) + 8 * dlc
    bits = stuffed + 13  # CRC delimiter 1, ACK 2, EOF 7, interframe space 3
    if stuffing:
        bits += (stuffed - 1) // 4
    return bits


def frame_time_s(dlc: int, bitrate_bit_s: float, *, extended: bool = False, stuffing: bool = True) -> float:
    """Time a frame of ``dlc`` bytes occupies the bus at ``bitrate_bit_s``, s (see :func:`frame_bits`)."""
    if not (math.isfinite(bitrate_bit_s) and bitrate_bit_s > 0):
        raise ValueError(f"bitrate_bit_s must be > 0, got {bitrate_bit_s!r}")
    return frame_bits(dlc, extended=extended, stuffing=stuffing) / bitrate_bit_s
