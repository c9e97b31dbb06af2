"""Tests of the SEA CAN protocol functions (hardware.can_protocol): golden bytes of every
frame, scaling, count wrapping and the bus-timing arithmetic."""

from __future__ import annotations

import math

import pytest

from control_core.params import SensorParams
from hardware.base import Status
from hardware.can_protocol import (
    DEVICE_ENABLED,
    PROTOCOL_VERSION,
    TORQUE_LSB_NM,
    TORQUE_MAX_NM,
    ConfigFrame,
    CountUnwrapper,
    DeviceState,
    EncoderScale,
    FaultCode,
    FeedbackFrame,
    FrameKind,
    HeartbeatFrame,
    ProtocolError,
    TorqueCommand,
    classify,
    decode_command,
    decode_config,
    decode_feedback,
    decode_heartbeat,
    encode_command,
    encode_config,
    encode_feedback,
    encode_heartbeat,
    feedback_status,
    frame_bits,
    frame_id,
    frame_time_s,
    load_database,
    wrap_counts,
)

# Golden payloads, worked out by hand from docs/can-protocol.md (little-endian fields).
GOLDEN_COMMANDS = [
    # 1.5 N·m = 3000 LSB = 0x0BB8; seq 42; Enable
    (TorqueCommand(torque_Nm=1.5, seq=42, enable=True), "b80b2a01"),
    # -2 N·m = -4000 LSB = 0xF060; seq 255; ClearFault without Enable
    (TorqueCommand(torque_Nm=-2.0, seq=255, enable=False, clear_fault=True), "60f0ff02"),
    # zero torque, disabled, seq 0
    (TorqueCommand(torque_Nm=0.0, seq=0, enable=False), "00000000"),
]
GOLDEN_FEEDBACK = [
    # motor 123456 = 0x0001E240, link -100 = 0xFF9C, seq 7, Enabled + TorqueLimited
    (FeedbackFrame(motor_counts=123456, link_counts=-100, seq=7, enabled=True, torque_limited=True),
     "40e201009cff0705"),
    # motor -1, link 4096 = 0x1000, seq 200, Fault + Watchdog
    (FeedbackFrame(motor_counts=-1, link_counts=4096, seq=200, fault=True, watchdog=True), "ffffffff0010c812"),
    # Initial sample, EncoderError + Estop
    (FeedbackFrame(motor_counts=0, link_counts=1, seq=0x5A, encoder_error=True, estop=True, initial=True),
     "0000000001005a68"),
]
GOLDEN_CONFIG = [
    # version 1, token 0x5A, watchdog 10 ms = 100 × 0.1 ms, limit 8 N·m = 16000 LSB, period 500 µs
    (ConfigFrame(token=0x5A, watchdog_timeout_s=0.010, torque_limit_Nm=8.0, command_period_s=0.0005),
     "015a6400803ef401"),
    # token 1, watchdog 2.5 ms = 25, limit 0.5 N·m = 1000 = 0x03E8, period 1 ms
    (ConfigFrame(token=1, watchdog_timeout_s=0.0025, torque_limit_Nm=0.5, command_period_s=0.001),
     "01011900e803e803"),
]
GOLDEN_HEARTBEAT = [
    (HeartbeatFrame(state=DeviceState.ENABLED, token=0x5A, watchdog_timeout_s=0.010, torque_limit_Nm=8.0),
     "015a02006400803e"),
    (HeartbeatFrame(state=DeviceState.FAULT, fault_code=FaultCode.WATCHDOG, token=0x5A,
                    watchdog_timeout_s=0.010, torque_limit_Nm=8.0), "015a03016400803e"),
    (HeartbeatFrame(state=DeviceState.UNCONFIGURED), "0100000000000000"),
]


@pytest.mark.parametrize(("cmd", "golden"), GOLDEN_COMMANDS)
def test_command_golden_bytes(cmd: TorqueCommand, golden: str) -> None:
    """test that SEA_CMD encodes to the documented bytes and decodes back to the command."""
    assert encode_command(cmd).hex() == golden
    assert decode_command(bytes.fromhex(golden)) == cmd


@pytest.mark.parametrize(("fb", "golden"), GOLDEN_FEEDBACK)
def test_feedback_golden_bytes(fb: FeedbackFrame, golden: str) -> None:
    """test that SEA_FB encodes to the documented bytes and decodes back to the frame."""
    assert encode_feedback(fb).hex() == golden
    assert decode_feedback(bytes.fromhex(golden)) == fb


@pytest.mark.parametrize(("cfg", "golden"), GOLDEN_CONFIG)
def test_config_golden_bytes(cfg: ConfigFrame, golden: str) -> None:
    """test that SEA_CONFIG encodes to the documented bytes and decodes back to the same values."""
    assert encode_config(cfg).hex() == golden
    back = decode_config(bytes.fromhex(golden))
    assert back.token == cfg.token and back.protocol_version == PROTOCOL_VERSION
    assert back.watchdog_timeout_s == pytest.approx(cfg.watchdog_timeout_s)
    assert back.torque_limit_Nm == pytest.approx(cfg.torque_limit_Nm)
    assert back.command_period_s == pytest.approx(cfg.command_period_s)


@pytest.mark.parametrize(("hb", "golden"), GOLDEN_HEARTBEAT)
def test_heartbeat_golden_bytes(hb: HeartbeatFrame, golden: str) -> None:
    """test that SEA_HEARTBEAT encodes to the documented bytes and decodes back to the frame."""
    assert encode_heartbeat(hb).hex() == golden
    back = decode_heartbeat(bytes.fromhex(golden))
    assert (back.state, back.fault_code, back.token) == (hb.state, hb.fault_code, hb.token)
    assert back.watchdog_timeout_s == pytest.approx(hb.watchdog_timeout_s)
    assert back.torque_limit_Nm == pytest.approx(hb.torque_limit_Nm)


def test_dbc_ids_and_lengths_match_the_constants() -> None:
    """test that the DBC file defines the four frames with the IDs (node 1) and lengths used in code."""
    db = load_database()
    expect = {"SEA_CMD": (frame_id(FrameKind.CMD, 1), 4), "SEA_FB": (frame_id(FrameKind.FB, 1), 8),
              "SEA_CONFIG": (frame_id(FrameKind.CONFIG, 1), 8),
              "SEA_HEARTBEAT": (frame_id(FrameKind.HEARTBEAT, 1), 8)}
    assert {m.name: (m.frame_id, m.length) for m in db.messages} == expect
    assert all(not m.is_extended_frame for m in db.messages)


def test_node_ids_map_to_arbitration_ids_and_back() -> None:
    """test that frame IDs are base + node for nodes 1..15 and classify() inverts that."""
    assert frame_id(FrameKind.CMD, 3) == 0x103
    assert frame_id(FrameKind.HEARTBEAT, 15) == 0x70F
    for kind in FrameKind:
        for node in (1, 7, 15):
            assert classify(frame_id(kind, node)) == (kind, node)
    assert classify(0x100) is None and classify(0x110) is None and classify(0x123) is None
    with pytest.raises(ProtocolError):
        frame_id(FrameKind.FB, 0)
    with pytest.raises(ProtocolError):
        frame_id(FrameKind.FB, 16)


def test_torque_scale_rounds_to_half_millinewton_metres_and_clamps() -> None:
    """test that torques round to 0.5 mN·m and saturate at ±16.3835 N·m instead of overflowing."""
    assert TORQUE_LSB_NM == 0.0005 and TORQUE_MAX_NM == pytest.approx(16.3835)
    back = decode_command(encode_command(TorqueCommand(torque_Nm=1.23456, seq=1)))
    assert back.torque_Nm == pytest.approx(1.2345)
    assert abs(back.torque_Nm - 1.23456) <= TORQUE_LSB_NM / 2
    assert decode_command(encode_command(TorqueCommand(torque_Nm=100.0, seq=1))).torque_Nm == pytest.approx(16.3835)
    assert decode_command(encode_command(TorqueCommand(torque_Nm=-100.0, seq=1))).torque_Nm == pytest.approx(-16.3835)
    with pytest.raises(ProtocolError):
        encode_command(TorqueCommand(torque_Nm=math.nan, seq=1))
    with pytest.raises(ProtocolError):
        encode_command(TorqueCommand(torque_Nm=0.0, seq=256))


def test_invalid_frames_are_rejected() -> None:
    """test that wrong lengths, reserved bits and unknown states raise ProtocolError."""
    with pytest.raises(ProtocolError):
        decode_command(bytes.fromhex("b80b2a"))
    with pytest.raises(ProtocolError):
        decode_command(bytes.fromhex("b80b2a05"))  # reserved bit 26 set
    with pytest.raises(ProtocolError):
        decode_feedback(bytes(7))
    with pytest.raises(ProtocolError):
        decode_heartbeat(bytes.fromhex("015a09006400803e"))  # DeviceState 9
    assert decode_heartbeat(bytes.fromhex("015a0363" "6400803e")).fault_code is FaultCode.INTERNAL
    with pytest.raises(ProtocolError):
        encode_config(ConfigFrame(token=0))
    with pytest.raises(ProtocolError):
        encode_config(ConfigFrame(token=1, watchdog_timeout_s=0.0))
    with pytest.raises(ProtocolError):
        encode_config(ConfigFrame(token=1, torque_limit_Nm=20.0))


def test_counts_wrap_on_the_wire_and_unwrap_on_the_host() -> None:
    """test that counts beyond int32/int16 wrap on the wire and CountUnwrapper restores them."""
    assert wrap_counts(2**31, 32) == -(2**31)
    assert wrap_counts(40000, 16) == 40000 - 65536
    un = CountUnwrapper(16)
    values = list(range(30000, 70000, 1500)) + list(range(70000, -70000, -2500))
    for v in values:
        wire = decode_feedback(encode_feedback(FeedbackFrame(motor_counts=0, link_counts=v, seq=0))).link_counts
        assert un.update(wire) == v


def test_encoder_scale_follows_sensor_params() -> None:
    """test that one motor count is 2π/(4·2048·20) rad and one link count 2π/(4·1024) rad."""
    sc = EncoderScale.from_sensors(SensorParams())
    assert sc.motor_rad_per_count == pytest.approx(2 * math.pi / (4 * 2048 * 20))
    assert sc.link_rad_per_count == pytest.approx(2 * math.pi / (4 * 1024))
    sc2 = EncoderScale.from_sensors(SensorParams(motor_ppr=500, link_ppr=2000, reduction=50.0))
    assert sc2.motor_rad_per_count == pytest.approx(2 * math.pi / (4 * 500 * 50))
    assert sc2.link_rad_per_count == pytest.approx(2 * math.pi / 8000)
    assert sc.theta_rad(sc.motor_counts(0.3)) == pytest.approx(0.3, abs=sc.motor_rad_per_count / 2)
    assert sc.q_rad(sc.link_counts(-1.0)) == pytest.approx(-1.0, abs=sc.link_rad_per_count / 2)


def test_feedback_status_maps_to_backend_status_bits() -> None:
    """test that SEA_FB status bits map onto hardware.base.Status (plus DEVICE_ENABLED)."""
    fb = FeedbackFrame(motor_counts=0, link_counts=0, seq=0, enabled=True, fault=True, torque_limited=True,
                       encoder_error=True, watchdog=True, estop=True)
    s = feedback_status(fb)
    assert s == (Status.FAULT | Status.TORQUE_LIMITED | Status.ENCODER_ERROR | Status.WATCHDOG | Status.ESTOP
                 | DEVICE_ENABLED)
    assert feedback_status(FeedbackFrame(motor_counts=0, link_counts=0, seq=0)) == 0


def test_frame_bits_and_times() -> None:
    """test that frame lengths include overhead, interframe space and worst-case stuffing."""
    assert frame_bits(8, stuffing=False) == 111
    assert frame_bits(8) == 135
    assert frame_bits(4, stuffing=False) == 79
    assert frame_bits(4) == 95
    assert frame_bits(0) == 55
    assert frame_bits(8, extended=True) == 160
    assert frame_time_s(8, 1_000_000) == pytest.approx(135e-6)
    assert frame_time_s(4, 500_000) == pytest.approx(190e-6)
    with pytest.raises(ValueError):
        frame_bits(9)


def test_tcp_transport_refuses_non_loopback_addresses():
    """test that the between-process CAN transport only accepts loopback host:port channels"""
    import pytest

    from hardware.tcpcan import parse_channel

    assert parse_channel("127.0.0.1:29536") == ("127.0.0.1", 29536)
    assert parse_channel("localhost:1") == ("localhost", 1)
    assert parse_channel("[::1]:5000") == ("::1", 5000)
    for bad in ("10.0.0.1:5000", "192.168.1.2:1", "example.org:80", "127.0.0.1", "127.0.0.1:0", 5):
        with pytest.raises(ValueError):
            parse_channel(bad)


def test_tcp_transport_keeps_the_last_frame_a_closing_peer_sent():
    """test that the last frames a connecting end sends before it shuts down reach the listening
    end, though frames the listener sent it lie unread in its socket (a close with unread data
    resets the link, and the listener then lost them: a backend's closing stop, so the emulated
    driver kept its torque until its watchdog tripped)"""
    import time

    import can

    from hardware.tcpcan import TcpCanBus

    driver = TcpCanBus("127.0.0.1:0", listen=True)
    try:
        for round_ in range(3):
            backend = TcpCanBus(f"127.0.0.1:{driver.port}")
            first = can.Message(arbitration_id=0x10, data=bytes([round_]), is_extended_id=False)
            backend.send(first)
            assert driver.recv(timeout=2.0).data == first.data  # (the driver accepts the new peer)
            for _ in range(2000):  # feedback the backend never reads
                driver.send(can.Message(arbitration_id=0x20, data=bytes(8), is_extended_id=False))
            stop = can.Message(arbitration_id=0x11, data=b"stop", is_extended_id=False)
            backend.send(stop)
            backend.shutdown()
            time.sleep(0.05)  # the reset arrives
            for _ in range(3):  # the driver's periodic feedback, to a peer now gone
                driver.send(can.Message(arbitration_id=0x20, data=bytes(8), is_extended_id=False))
            got = driver.recv(timeout=2.0)
            assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x11, b"stop"), got
            assert driver.recv(timeout=0.2) is None  # then the end of that link, no more frames
    finally:
        driver.shutdown()
