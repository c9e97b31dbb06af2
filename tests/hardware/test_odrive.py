"""Tests of the ODrive backend over python-can's real ``virtual`` interface, against the
emulated ODrive: golden frames written by hand from the ODrive CAN Simple document, the bus
load limit on the tick rate, link-side units, missed replies, the driver's watchdog (set and
verified over SDO at start), faults through the control loop, wrong configurations refused
before any torque, and a preset matching the simulator."""

from __future__ import annotations

import logging
import struct
import time

import can
import pytest

from hardware import (
    BackendIOError,
    BackendOptionError,
    BackendState,
    BackendStateError,
    BackendTimeoutError,
    Status,
    backend_class,
)
from hardware.driver_can import LinkSideUnits
from hardware.odrive_backend import (
    EmulatedODriveBackend,
    InProcessODriveBackend,
    ODriveBackend,
    max_tick_rate_hz,
    tick_bits,
)
from hardware.odrive_protocol import (
    AxisState,
    Cmd,
    WatchdogEndpoints,
    decode,
    decode_tx_sdo,
    firmware_version,
    frame,
    remote,
    sdo_read,
    sdo_value,
    sdo_write,
)
from server.protocol.commands import Fault
from server.testing.waiting import wait_until
from tests.hardware.driver_helpers import fault_through_the_loop, preset_matches_the_simulator, refused_at_start, spying

CALM = {"feedback_timeout_s": 1.0, "watchdog_timeout_s": 2.0, "emulate_timing": False}


def _torques(frames: list[can.Message], node: int = 0) -> list[float]:
    """The Set_Input_Torque setpoints to ``node`` among ``frames``, N·m."""
    return [struct.unpack("<f", bytes(f.data))[0] for f in frames
            if not f.is_remote_frame and f.arbitration_id == (node << 5 | 0x0E)]


# -- golden frames: expected bytes written from the ODrive CAN protocol document --------------
# ID = node_id << 5 | cmd_id; little-endian; IEEE 754 float32.


@pytest.mark.parametrize(("made", "arbitration_id", "data"), [
    # Set_Input_Torque (0x0E) node 1, 1.5 N·m: float32 1.5 = 0x3FC00000
    (lambda: frame(1, Cmd.SET_INPUT_TORQUE, Input_Torque=1.5), 0x02E, bytes([0x00, 0x00, 0xC0, 0x3F])),
    # Set_Input_Torque node 0, -2.0 N·m: 0xC0000000
    (lambda: frame(0, Cmd.SET_INPUT_TORQUE, Input_Torque=-2.0), 0x00E, bytes([0x00, 0x00, 0x00, 0xC0])),
    # Set_Axis_State (0x07) node 1, CLOSED_LOOP_CONTROL = 8, uint32
    (lambda: frame(1, Cmd.SET_AXIS_STATE, Axis_Requested_State=8), 0x027, bytes([0x08, 0x00, 0x00, 0x00])),
    # Set_Controller_Mode (0x0B) node 3: TORQUE_CONTROL 1, PASSTHROUGH 1, two uint32
    (lambda: frame(3, Cmd.SET_CONTROLLER_MODE, Control_Mode=1, Input_Mode=1), 0x06B,
     bytes([0x01, 0, 0, 0, 0x01, 0, 0, 0])),
    # Clear_Errors (0x18) node 1, Identify 0
    (lambda: frame(1, Cmd.CLEAR_ERRORS, Identify=0), 0x038, bytes([0x00])),
    # Estop (0x02) node 63: no data
    (lambda: frame(63, Cmd.ESTOP), 0x7E2, b""),
], ids=["torque", "torque-negative", "axis-state", "controller-mode", "clear-errors", "estop"])
def test_host_frames_are_the_documented_bytes(made, arbitration_id: int, data: bytes) -> None:
    """test that the commands are the bytes the CAN Simple document specifies"""
    msg = made()
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame) == \
           (arbitration_id, data, False, False)


def test_device_frames_decode_as_documented() -> None:
    """test that a Heartbeat and a Get_Encoder_Estimates written by hand decode to the documented
    fields, and that the estimates request is a remote frame of the message's ID"""
    # Heartbeat: Axis_Error 0x01000000 (WATCHDOG_TIMER_EXPIRED), Axis_State 1 (IDLE), Procedure_Result 0,
    # Trajectory_Done_Flag 1
    hb = decode(Cmd.HEARTBEAT, bytes([0x00, 0x00, 0x00, 0x01, 0x01, 0x00, 0x01, 0x00]))
    assert (hb["Axis_Error"], hb["Axis_State"], hb["Procedure_Result"], hb["Trajectory_Done_Flag"]) == \
           (0x01000000, 1, 0, 1)
    # Get_Encoder_Estimates: Pos_Estimate 2.0 turns (0x40000000), Vel_Estimate -0.5 turns/s (0xBF000000)
    est = decode(Cmd.GET_ENCODER_ESTIMATES, bytes([0, 0, 0, 0x40, 0, 0, 0, 0xBF]))
    assert (est["Pos_Estimate"], est["Vel_Estimate"]) == (2.0, -0.5)
    rtr = remote(3, Cmd.GET_ENCODER_ESTIMATES)
    assert (rtr.arbitration_id, rtr.is_remote_frame, rtr.dlc, bytes(rtr.data)) == (0x069, True, 8, b"")
    assert bytes(frame(1, Cmd.HEARTBEAT, Axis_Error=0x01000000, Axis_State=1).data) == \
        bytes([0, 0, 0, 0x01, 0x01, 0, 0, 0])


@pytest.mark.parametrize(("made", "arbitration_id", "data"), [
    # RxSdo (0x04) node 0: Opcode 1 WRITE, Endpoint_ID 200 = 0x00C8 (uint16 LE), Reserved 0, then
    # the float32 value 0.05 = 0x3D4CCCCD: 4 + 4 bytes
    (lambda: sdo_write(0, 200, "float", 0.05), 0x004, bytes([0x01, 0xC8, 0x00, 0x00, 0xCD, 0xCC, 0x4C, 0x3D])),
    # RxSdo node 1: WRITE endpoint 201 = 0x00C9, a bool True: 4 + 1 bytes
    (lambda: sdo_write(1, 201, "bool", True), 0x024, bytes([0x01, 0xC9, 0x00, 0x00, 0x01])),
    # RxSdo node 0: Opcode 0 READ endpoint 200: the 4-byte header only
    (lambda: sdo_read(0, 200), 0x004, bytes([0x00, 0xC8, 0x00, 0x00])),
    # RxSdo node 2: READ endpoint 536 = 0x0218 (the id's high byte in byte 2)
    (lambda: sdo_read(2, 536), 0x044, bytes([0x00, 0x18, 0x02, 0x00])),
], ids=["write-float", "write-bool", "read", "read-16-bit-id"])
def test_sdo_frames_are_the_documented_bytes(made, arbitration_id: int, data: bytes) -> None:
    """test that the parameter-access requests (RxSdo) are the bytes the CAN protocol document
    and ODrive's own example (struct '<BHB' + the value's format) give"""
    msg = made()
    assert (msg.arbitration_id, bytes(msg.data), msg.dlc, msg.is_extended_id, msg.is_remote_frame) == \
           (arbitration_id, data, len(data), False, False)


def test_sdo_replies_and_the_version_decode_as_documented() -> None:
    """test that TxSdo payloads and a Get_Version written by hand decode to the documented fields,
    and that Get_Version is asked for with a remote frame of ID node << 5 | 0x00"""
    # TxSdo: Reserved0 0, Endpoint_ID 200, Reserved1 0, the float32 0.05
    eid, raw = decode_tx_sdo(bytes([0x00, 0xC8, 0x00, 0x00, 0xCD, 0xCC, 0x4C, 0x3D]))
    assert eid == 200 and sdo_value("float", raw) == struct.unpack("<f", bytes([0xCD, 0xCC, 0x4C, 0x3D]))[0]
    eid, raw = decode_tx_sdo(bytes([0x00, 0xC9, 0x00, 0x00, 0x01, 0x00, 0x00, 0x00]))
    assert eid == 201 and sdo_value("bool", raw) is True
    eid, raw = decode_tx_sdo(bytes([0x00, 0x18, 0x02, 0x00]))  # a write's confirmation (0.6.11+): no value
    assert eid == 536 and raw == b""
    # Get_Version: Protocol_Version 2, Hw 6.2.0 (ODrive Micro X4), Fw 0.6.10, released
    v = firmware_version(bytes([0x02, 0x06, 0x02, 0x00, 0x00, 0x06, 0x0A, 0x00]))
    assert (v.hw_text, v.fw_text, v.unreleased) == ("6.2.0", "0.6.10", False)
    rtr = remote(3, Cmd.GET_VERSION)
    assert (rtr.arbitration_id, rtr.is_remote_frame, rtr.dlc) == (0x060, True, 8)


def _host_frames(frames: list[can.Message]) -> list[tuple[int, bool, bytes]]:
    """What the host sent among ``frames`` (the spy sees both sides): remote frames, RxSdo and
    the commands, as (ID, remote, data)."""
    host_cmds = (0x04, 0x07, 0x0B, 0x0E, 0x18)
    return [(f.arbitration_id, f.is_remote_frame, bytes(f.data)) for f in frames
            if f.is_remote_frame or (f.arbitration_id & 0x1F) in host_cmds]


def test_start_enables_the_odrives_watchdog_over_sdo_before_any_torque() -> None:
    """test that open() asks Get_Version, writes the watchdog timeout and enable_watchdog to the
    endpoint ids of firmware 0.6.10 (200, 201) and reads both back, before the controller mode and
    anything that arms the axis; and that the emulated ODrive (factory setting: disabled) then has
    its watchdog enabled with that timeout"""
    b = InProcessODriveBackend(**{**CALM, "watchdog_timeout_s": 0.03})
    assert b.device.enable_watchdog is False and b.device.watchdog_timeout_s == 0.0
    with spying(b) as spy:
        b.open()
        try:
            sent = _host_frames(spy.take())
            assert sent[:6] == [
                (0x000, True, b""),  # Get_Version
                (0x004, False, bytes([0x01, 0xC8, 0, 0]) + struct.pack("<f", 0.03)),  # write watchdog_timeout
                (0x004, False, bytes([0x01, 0xC9, 0, 0, 0x01])),  # write enable_watchdog True
                (0x004, False, bytes([0x00, 0xC8, 0, 0])),  # read them back
                (0x004, False, bytes([0x00, 0xC9, 0, 0])),
                (0x00B, False, bytes([1, 0, 0, 0, 1, 0, 0, 0])),  # then Set_Controller_Mode
            ]
            assert not any(aid in (0x007, 0x00E) for aid, _, _ in sent)  # nothing armed, no torque
            dev = b.device
            f32 = struct.unpack("<f", struct.pack("<f", 0.03))[0]
            assert dev.enable_watchdog is True and dev.watchdog_timeout_s == f32
            assert b.watchdog_verified and b.firmware is not None and b.firmware.fw_text == "0.6.10"
            assert dev.describe()["device"]["enable_watchdog"] is True
        finally:
            b.close()


def test_a_newer_firmware_needs_its_endpoint_ids_and_its_write_confirmations_are_not_read_backs() -> None:
    """test that firmware whose ids SEA Lab does not know (0.6.11) is refused naming the option,
    and that with --odrive-watchdog-endpoints it starts: its write confirmations (TxSdo without a
    value) are not taken for the read-back"""
    newer = {"fw_version": (0, 6, 11), "endpoints": {310: "axis0.config.watchdog_timeout",
                                                      311: "axis0.config.enable_watchdog"}}
    b = InProcessODriveBackend(handshake_timeout_s=1.0, device_options=newer, **CALM)
    frames = refused_at_start(b, r"firmware 0\.6\.11 on hw 6\.2\.0.*--odrive-watchdog-endpoints TIMEOUT_ID,ENABLE_ID")
    assert not _torques(frames) and not any(f.arbitration_id == 0x004 for f in frames)  # nothing written
    with InProcessODriveBackend(watchdog_endpoints="310,311", device_options=newer, **CALM) as b2:
        assert b2.watchdog_endpoints == WatchdogEndpoints(310, 311) and b2.watchdog_verified
        assert b2.device.enable_watchdog is True and b2.device.watchdog_timeout_s == 2.0
        b2.read()
        b2.write(0.5)
        assert b2.read().status & Status.FAULT == 0


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"device_options": {"sdo": False}}, r"does not answer Get_Version .*firmware older than 0\.6 has no parameter "
                                         r"access .*--no-odrive-watchdog-sdo"),
    ({"device_options": {"sdo_writes": False}}, r"watchdog does not verify: axis0\.config\.watchdog_timeout "
                                                r"\(endpoint 200\) reads 0\.0 after writing 2 s, "
                                                r"axis0\.config\.enable_watchdog \(endpoint 201\) reads False"),
    ({"watchdog_endpoints": "300,301"}, r"does not answer the read of endpoint 300 \(axis0\.config\.watchdog_timeout"),
], ids=["no-sdo-firmware-0.5", "writes-refused", "wrong-endpoint-ids"])
def test_a_watchdog_that_cannot_be_set_or_verified_refuses_the_start_before_any_torque(kwargs: dict,
                                                                                      needle: str) -> None:
    """test that firmware without SDO, an ODrive that does not take the writes (the read-back
    shows the old value) and endpoint ids the firmware does not have make open() raise
    BackendInitError saying so, with nothing armed and no torque on the bus"""
    b = InProcessODriveBackend(handshake_timeout_s=1.0, **CALM, **kwargs)
    frames = refused_at_start(b, needle)
    arming = [f for f in frames if (f.arbitration_id & 0x1F) == 0x07 and not f.is_remote_frame and f.data[0] == 8]
    assert not _torques(frames) and not arming
    assert not b.watchdog_verified


def test_the_opt_out_warns_and_leaves_the_watchdog_to_the_odrive(caplog: pytest.LogCaptureFixture) -> None:
    """test that watchdog_sdo=False on firmware 0.5 (no Get_Version answer) starts without any
    SDO on the bus, logs a warning that only SEA Lab's host-side checks protect the axis, reads
    the 0.5 firmware's own error bits (its watchdog, set by hand, trips as WATCHDOG_TIMER_EXPIRED
    0x800), and that the options parse from the command line's words"""
    b = InProcessODriveBackend(watchdog_sdo=False, handshake_timeout_s=1.0,
                               **{**CALM, "watchdog_timeout_s": 0.05})
    assert b.device.sdo is False and b.device.enable_watchdog is True  # set on the ODrive by hand
    with caplog.at_level(logging.WARNING, logger="hardware.odrive_backend"), spying(b) as spy:
        b.open()
        try:
            sent = _host_frames(spy.take())
            b.read()
            b.write(0.5)
            assert b.read().status & Status.FAULT == 0
            wait_until(lambda: b.device.axis_error == 0x800, timeout_s=10, what="the 0.5 watchdog tripped")
            assert "WATCHDOG_TIMER_EXPIRED (axis IDLE)" in _tick_until_fault(b, 0.5)
        finally:
            b.close()
    assert not any(aid == 0x004 for aid, _, _ in sent) and not b.watchdog_verified
    assert "only SEA Lab's host-side checks" in caplog.text and "--no-odrive-watchdog-sdo" in caplog.text
    assert "firmware 0.5" in caplog.text
    opts = ODriveBackend.from_options({"watchdog_sdo": "false", "watchdog_endpoints": "0x120,0x121"},
                                      tick_rate_hz=1000.0)
    assert opts.watchdog_sdo is False and opts.watchdog_endpoints == WatchdogEndpoints(0x120, 0x121)
    with pytest.raises(BackendOptionError, match="--odrive-watchdog-endpoints"):
        ODriveBackend.from_options({"watchdog_endpoints": "200"}, tick_rate_hz=1000.0)
    with pytest.raises(ValueError, match="must differ"):
        ODriveBackend(watchdog_endpoints=(7, 7))


def test_a_tick_on_the_bus_is_the_documented_sequence() -> None:
    """test that one enabled tick puts on the bus Set_Axis_State(8) once, then Set_Input_Torque of
    the link-side torque over the gear ratio (float32) and remote frames for both nodes' estimates,
    and a stop puts a zero torque and Set_Axis_State(1)"""
    b = InProcessODriveBackend(node_id=2, load_node_id=5, gear_ratio=20.0, **CALM)
    with spying(b) as spy, b:
        b.read()
        spy.take()
        b.write(3.0)
        b.read()
        b.write(-1.0)
        b.read()
        b.safe_stop()
        b.read()
        sent = [f for f in spy.take() if (f.arbitration_id & 0x1F) != 0x01]  # not the heartbeats
    host = [(f.arbitration_id, f.is_remote_frame, bytes(f.data)) for f in sent
            if f.is_remote_frame or (f.arbitration_id & 0x1F) in (0x07, 0x0E)]
    rtr = [(0x049, True, b""), (0x0A9, True, b"")]  # Get_Encoder_Estimates of nodes 2 and 5
    assert host == [(0x047, False, bytes([8, 0, 0, 0])), (0x04E, False, struct.pack("<f", 0.15)), *rtr,
                    (0x04E, False, struct.pack("<f", -0.05)), *rtr,
                    (0x04E, False, bytes(4)), (0x047, False, bytes([1, 0, 0, 0])), *rtr,
                    *rtr]  # the stopped read's keep-alive


def test_the_tick_rate_is_limited_by_the_bus_load() -> None:
    """test the bus-load figure by hand (4-byte torque 95 bits, remote frames 55, 8-byte replies 135
    with worst-case stuffing: 475 bits a tick) and that a rate beyond 80 % of the bus is refused
    with the highest rate named, at 1 Mbit/s (2 kHz does not fit) and at 500 kbit/s"""
    assert tick_bits() == 95 + 2 * (55 + 135) == 475
    assert tick_bits(stuffing=False) == 79 + 2 * (47 + 111)
    assert max_tick_rate_hz(1e6) == pytest.approx(0.8e6 / 475)
    with pytest.raises(ValueError, match=r"--rate 1684 or lower"):
        ODriveBackend(interface="virtual", channel="unused", load_node_id=1, tick_rate_hz=2000.0)
    with pytest.raises(ValueError, match="95%"):
        ODriveBackend(interface="virtual", channel="unused", load_node_id=1, tick_rate_hz=2000.0)
    ODriveBackend(interface="virtual", channel="unused", load_node_id=1, tick_rate_hz=1000.0)
    with pytest.raises(ValueError, match="--rate 842"):
        ODriveBackend(interface="virtual", channel="unused", bitrate=500_000, load_node_id=1, tick_rate_hz=1000.0)


def test_current_speaking_odrive_gets_amps_and_signs_apply() -> None:
    """test that with a torque constant configured the setpoint is τ_link / N / Kt (A), with the
    motor sign applied, and the emulated ODrive applies the link-side torque asked for"""
    b = InProcessODriveBackend(gear_ratio=10.0, motor_sign=-1, torque_constant_Nm_per_A=0.05,
                              device_units=LinkSideUnits(10.0, -1, 1), **CALM)
    with spying(b) as spy, b:
        b.read()
        b.write(1.0)
        b.read()
        b.write(1.0)
        b.read()
        assert _torques(spy.take()) == [pytest.approx(-1.0 / 10.0 / 0.05)] * 2
        assert b.device.applied_torque_Nm == pytest.approx(1.0)
        th0 = b.read().theta_rad
        for _ in range(100):
            b.write(1.0)
            fb = b.read()
        assert fb.theta_rad > th0 + 0.01 and fb.theta_rad == pytest.approx(fb.theta_true_rad, abs=1e-4)


# -- missed replies, watchdog, faults ---------------------------------------------------------


def _tick_until_fault(b: EmulatedODriveBackend, tau_Nm: float, timeout_s: float = 10.0) -> str:
    """Tick (write, read) until a read raises BackendIOError (the next heartbeat's error);
    return its message."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        b.write(tau_Nm)
        try:
            b.read()
        except BackendIOError as exc:
            return str(exc)
    raise AssertionError(f"no fault within {timeout_s} s: {b.device.describe_driver()}, {b.stats}")


def test_a_missing_reply_is_counted_and_the_command_held() -> None:
    """test that a lost estimates reply raises BackendTimeoutError and counts a miss with the
    backend still ACTIVE, that a read with nothing in flight re-sends the held torque, and that
    max_missed in a row fault the backend and disarm the axis"""
    with InProcessODriveBackend(feedback_timeout_s=0.2, watchdog_timeout_s=2.0, max_missed=3,
                               emulate_timing=False) as b, spying(b) as spy:
        b.read()
        b.device.drop_replies(1)
        b.write(0.8)
        with pytest.raises(BackendTimeoutError):
            b.read()
        assert b.state is BackendState.ACTIVE and b.stats.missed == 1
        spy.take()
        b.read()
        assert _torques(spy.take()) == [pytest.approx(0.8 / 20.0)]
        assert b.stats.consecutive_missed == 0
        b.device.drop_replies(2 * 3)  # each tick has two replies
        for _ in range(2):
            b.write(1.0)
            with pytest.raises(BackendTimeoutError):
                b.read()
        b.write(1.0)
        with pytest.raises(BackendIOError, match="3 replies missing"):
            b.read()
        assert b.state is BackendState.FAULTED
        b.read()
        assert b.device.axis_state is AxisState.IDLE and b.device.applied_torque_Nm == 0.0


def test_the_drivers_watchdog_zeroes_the_torque_when_commands_stop() -> None:
    """test that the watchdog the backend's start enabled (the emulated ODrive starts with it
    disabled) disarms the axis with WATCHDOG_TIMER_EXPIRED when setpoints stop, after its timeout
    (not before), that the backend faults with that reason from the heartbeat, and that resume
    (Clear_Errors) re-arms it"""
    with InProcessODriveBackend(feedback_timeout_s=1.0, watchdog_timeout_s=0.03, emulate_timing=False) as b:
        assert b.device.enable_watchdog and b.device.watchdog_timeout_s == pytest.approx(0.03)
        b.read()
        b.write(2.0)
        assert b.read().status & Status.FAULT == 0 and b.device.applied_torque_Nm == pytest.approx(2.0)
        wait_until(lambda: b.device.axis_state is AxisState.IDLE, timeout_s=10, what="the ODrive watchdog tripped",
                   describe=lambda: (b.device.axis_state, b.device.stats))
        assert b.device.applied_torque_Nm == 0.0 and b.device.stats.watchdog_trips == 1
        assert 0.03 <= b.device.watchdog_delays_s[0] < 1.0
        assert "WATCHDOG_TIMER_EXPIRED (axis IDLE)" in _tick_until_fault(b, 2.0)
        assert b.state is BackendState.FAULTED and "WATCHDOG_TIMER_EXPIRED" in b.fault_reason
        assert b.device.applied_torque_Nm == 0.0
        b.resume()
        for _ in range(2):
            b.write(0.5)
            assert b.read().status & Status.FAULT == 0
        assert b.device.axis_state is AxisState.CLOSED_LOOP_CONTROL


def test_the_odrive_watchdog_latches_the_loops_backend_fault_with_its_reason() -> None:
    """test that when the setpoints stop for longer than the ODrive's watchdog timeout while the
    axis is armed (between ticks of the real control loop), the emulated ODrive disarms it (torque
    zero, not before the timeout, WATCHDOG_TIMER_EXPIRED in the heartbeat) and the loop latches
    BACKEND_IO with that reason"""
    b = InProcessODriveBackend(feedback_timeout_s=1.0, watchdog_timeout_s=0.05, emulate_timing=False)

    def stall() -> None:
        b.write(0.5)  # armed (the loop itself commands nothing without a mode)
        b.read()
        assert b.device.axis_state is AxisState.CLOSED_LOOP_CONTROL
        wait_until(lambda: b.device.stats.watchdog_trips == 1, timeout_s=10, what="the ODrive watchdog tripped")
        assert b.device.applied_torque_Nm == 0.0 and b.device.watchdog_delays_s[0] >= 0.05

    fault, reason = fault_through_the_loop(b, stall)
    assert fault & Fault.BACKEND_IO, reason
    assert "ODrive node 0: WATCHDOG_TIMER_EXPIRED (axis IDLE)" in reason


def test_a_driver_error_latches_the_backend_fault_with_the_drivers_reason() -> None:
    """test that an ODrive axis error (DRV_FAULT) makes the real control loop latch its BACKEND_IO
    fault with the driver's own words in the published status, and that resume is refused while
    the cause persists"""
    b = InProcessODriveBackend(**CALM)
    fault, reason = fault_through_the_loop(b, lambda: b.device.set_error(0x20))
    assert fault & Fault.BACKEND_IO, reason
    assert "ODrive node 0: DRV_FAULT (axis IDLE)" in reason
    with InProcessODriveBackend(**CALM) as b2:
        b2.read()
        b2.device.set_error(0x2000)
        assert "MOTOR_OVER_TEMP" in _tick_until_fault(b2, 0.1)
        with pytest.raises(BackendStateError, match="keeps its errors"):
            b2.resume()
        b2.device.release_error()
        b2.resume()
        assert b2.state is BackendState.ACTIVE


# -- wrong configuration -----------------------------------------------------------------------


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"node_id": 4}, r"no answer from ODrive node 4 .*heartbeats heard from nodes: 0, 1"),
    ({"load_node_id": None}, "no load encoder configured"),
    ({"load_encoder": False}, "no load encoder: no heartbeat from load node 1"),
    ({"device_bitrate": 500_000}, "bit rate"),
], ids=["unknown-node", "no-load-node-configured", "no-load-node-on-the-bus", "bitrate"])
def test_wrong_configuration_fails_at_start_before_any_torque(kwargs: dict, needle: str) -> None:
    """test that an unknown node, no load encoder configured or present, and a bit-rate mismatch
    make open() raise BackendInitError naming the problem, with no torque or arming ever sent"""
    node = kwargs.pop("node_id", None)
    b = InProcessODriveBackend(handshake_timeout_s=1.0, **CALM, **kwargs)
    if node is not None:
        b.node_id = node  # the host asks for node 4; the ODrive on the bus is node 0 (load node 1)
    frames = refused_at_start(b, needle)
    arming = [f for f in frames if (f.arbitration_id & 0x1F) == 0x07 and not f.is_remote_frame and f.data[0] == 8]
    assert not _torques(frames, b.node_id) and not arming


def test_registry_resolves_the_odrive_backends() -> None:
    """test that the registry resolves odrive, odrive-emulated (the driver in a process of its own)
    and odrive-emulated-inprocess"""
    assert backend_class("odrive") is ODriveBackend and backend_class("odrive-emulated") is EmulatedODriveBackend
    assert backend_class("odrive-emulated-inprocess") is InProcessODriveBackend
    assert EmulatedODriveBackend().interface == "sealab-tcp" and InProcessODriveBackend().interface == "virtual"


@pytest.mark.slow
def test_a_preset_over_the_emulated_odrive_matches_the_simulator() -> None:
    """test that fig4b run by the real control loop over the emulated ODrive at 1 kHz (its highest
    round rate at 1 Mbit/s) — the driver in its own process, as `sealab serve --backend
    odrive-emulated` runs it — reaches the simulator's metrics at 1 kHz within the CAN backend's
    tolerance, without a fault"""
    preset_matches_the_simulator(
        lambda: EmulatedODriveBackend(feedback_timeout_s=0.2, watchdog_timeout_s=5.0, emulate_timing=False), 1000.0)
