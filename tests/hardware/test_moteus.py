"""Tests of the moteus backend over python-can's real ``virtual`` interface, against the
emulated moteus: frames equal to the ``moteus`` package's (made and parsed by it), link-side
units and signs, missed replies, the driver's watchdog, faults through the control loop,
wrong configurations refused before any torque, and a preset matching the simulator."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import can
import moteus
import numpy as np
import pytest
from moteus import multiplex as mp
from moteus.protocol import Mode, Register, parse_message, parse_registers

from hardware import (
    BackendIOError,
    BackendState,
    BackendStateError,
    BackendTimeoutError,
    Status,
    backend_class,
    create_backend,
)
from hardware.driver_can import LinkSideUnits, fd_frame_time_s
from hardware.moteus_backend import EmulatedMoteusBackend, InProcessMoteusBackend, MoteusBackend
from hardware.moteus_protocol import ParseMemo, TorqueCommandTemplate, reply_frame, request_parts
from server.protocol.commands import Fault
from server.testing.waiting import wait_until
from tests.hardware.driver_helpers import fault_through_the_loop, preset_matches_the_simulator, refused_at_start, spying

CALM = {"feedback_timeout_s": 1.0, "watchdog_timeout_s": 2.0, "emulate_timing": False}


def _position_commands(frames: list) -> list[dict[int, float]]:
    """The register writes of every position-mode command among ``frames``."""
    out = []
    for f in frames:
        writes = parse_registers(bytes(f.data)).command
        if writes.get(Register.MODE) == Mode.POSITION:
            out.append(writes)
    return out


# -- golden frames --------------------------------------------------------------------------


def test_frames_on_the_bus_are_the_moteus_packages_own() -> None:
    """test that the torque command, the stop and the start-up query on the bus are byte for byte
    what moteus.Controller makes and moteus.Transport frames (CAN-FD, BRS, 29-bit ID with the
    reply bit), padded with the NOP byte to the FD length, and that the reply parsed by
    moteus.protocol.parse_message gives the angles the backend reports"""
    b = InProcessMoteusBackend(node_id=3, link_source=2, gear_ratio=20.0, tau_max_Nm=6.0, watchdog_timeout_s=0.05,
                              feedback_timeout_s=1.0, emulate_timing=False)
    ctl = moteus.Controller(id=3, query_resolution=b.controller.query_resolution)
    transport = moteus.Transport([])
    with spying(b) as spy, b:
        start = spy.take()
        b.read()
        b.write(1.5)
        fb = b.read()
        b.safe_stop()
        b.read()
        sent = spy.take()
        reply = next(f for f in spy_replies(b, sent))  # the device's reply to the torque command
    expect = [
        ctl.make_query(),
        ctl.make_stop(query=True),
    ]
    torque = ctl.make_position(position=math.nan, velocity=0.0, feedforward_torque=1.5 / 20.0, kp_scale=0.0,
                               kd_scale=0.0, maximum_torque=6.0 / 20.0, watchdog_timeout=0.05, query=True)
    host = [f for f in start + sent if f.arbitration_id & 0x7F == 3]
    stop = ctl.make_stop(query=True)
    assert len(host) == 5  # query, stop (start-up); torque; safe stop; the stopped read's keep-alive stop
    for frame, cmd in zip(host, [*expect, torque, stop, stop], strict=True):
        vendor = transport._command_to_frame(cmd)
        assert (frame.arbitration_id, frame.is_extended_id, frame.is_fd, frame.bitrate_switch) == \
               (vendor.arbitration_id, vendor.is_extended_id, True, True)
        assert bytes(frame.data[:len(vendor.data)]) == vendor.data
        assert set(frame.data[len(vendor.data):]) <= {0x50} and len(frame.data) in (8, 12, 16, 20, 24, 32, 48, 64)
    assert vendor.arbitration_id == 0x8003  # the reply bit, destination 3, source 0
    values = parse_message(reply).values
    assert values[Register.MODE] == Mode.POSITION
    assert fb.theta_rad == pytest.approx(2 * math.pi * values[Register.POSITION] / 20.0, abs=1e-12)
    assert fb.q_rad == pytest.approx(2 * math.pi * values[Register.ENCODER_2_POSITION], abs=1e-12)
    assert values[Register.TORQUE] == pytest.approx(1.5 / 20.0)


def test_the_cached_torque_command_is_the_packages_frame_for_any_torque() -> None:
    """test that the torque command the backend sends each tick (the package's frame made once,
    the torque written in) is byte for byte moteus.Controller.make_position's for torques over
    the range, their float32 roundings and zero, and that a layout without the torque as one
    float32 is refused"""
    b = MoteusBackend(interface="virtual", channel="unused", node_id=5, gear_ratio=10.0, tau_max_Nm=7.0,
                      watchdog_timeout_s=0.02)
    ctl = moteus.Controller(id=5, query_resolution=b.controller.query_resolution)
    transport = moteus.Transport([])
    rng = np.random.default_rng(1)
    for tau_link in [0.0, -0.0, 7.0, -7.0, 1e-9, 0.1, *rng.uniform(-7.0, 7.0, 50)]:
        ours = b._position_frame(float(tau_link))
        vendor = transport._command_to_frame(ctl.make_position(
            position=math.nan, velocity=0.0, feedforward_torque=float(tau_link) / 10.0, kp_scale=0.0, kd_scale=0.0,
            maximum_torque=0.7, watchdog_timeout=0.02, query=True))
        assert ours.arbitration_id == vendor.arbitration_id and ours.is_fd and ours.bitrate_switch
        assert bytes(ours.data[:len(vendor.data)]) == vendor.data, tau_link
    scaled = moteus.PositionResolution()
    scaled.feedforward_torque = mp.INT16  # scaled: not a float32 to write in
    with pytest.raises(ValueError, match="float32"):
        TorqueCommandTemplate(moteus.Controller(id=5, position_resolution=scaled), maximum_torque_Nm=0.7,
                              watchdog_timeout_s=0.02)


def spy_replies(b: EmulatedMoteusBackend, frames: list) -> list:
    """The driver's replies (from id ``b.node_id`` to the host) among ``frames``, answering a
    position command."""
    return [f for f in frames if (f.arbitration_id >> 8) & 0x7F == b.node_id
            and parse_message(f).values.get(Register.MODE) == Mode.POSITION]


def test_fd_frame_time_matches_the_bit_count_by_hand() -> None:
    """test the CAN-FD frame time against a count by hand: 64 bytes, 29-bit ID, 1/5 Mbit/s, no
    stuffing: 48 nominal bits (36 arbitration + 12 end) and 5 + 512 + 5 + 21 + 6 + 1 = 550 data-phase bits"""
    assert fd_frame_time_s(64, 1e6, 5e6, stuffing=False) == pytest.approx(48e-6 + 550 / 5e6)
    assert fd_frame_time_s(8, 1e6, 1e6, extended=False, brs=False, stuffing=False) == \
        pytest.approx((17 + 12 + 5 + 64 + 5 + 17 + 5 + 1) * 1e-6)
    assert fd_frame_time_s(33, 1e6, 5e6) == fd_frame_time_s(48, 1e6, 5e6)  # rounded up to a valid length
    with pytest.raises(ValueError):
        fd_frame_time_s(65, 1e6, 5e6)


# -- units and signs --------------------------------------------------------------------------


def test_link_side_units_round_trip_and_conserve_power() -> None:
    """test that LinkSideUnits converts angles both ways exactly and that torque × speed is the
    same on both sides of the gear (signs included)"""
    for u in (LinkSideUnits(20.0, 1, 1), LinkSideUnits(6.0, -1, -1), LinkSideUnits(1.0, 1, -1)):
        assert u.theta_rad(u.motor_rev(0.7)) == pytest.approx(0.7) and u.q_rad(u.link_rev(-0.3)) == pytest.approx(-0.3)
        tau, w = 2.5, 0.4  # link side N·m, rad/s
        assert u.driver_torque(tau) * u.motor_rev(w) * 2 * math.pi == pytest.approx(tau * w)
        assert u.link_torque(u.driver_torque(tau)) == pytest.approx(tau)
    u = LinkSideUnits(20.0, -1, 1)
    assert u.driver_torque(1.0) == pytest.approx(-0.05) and u.theta_rad(1.0) == pytest.approx(-2 * math.pi / 20)
    for bad in ({"gear_ratio": 0.0}, {"motor_sign": 2}, {"link_sign": 0}):
        with pytest.raises(ValueError):
            LinkSideUnits(**bad)


def test_negative_signs_and_gear_reach_the_driver_and_come_back_link_side() -> None:
    """test that with the motor wired backwards (motor_sign −1) and moteus reporting the reducer's
    output (gear ratio 1), a positive link-side torque goes out as a negative feedforward torque
    of the same size, and θ still grows positive in SEA Lab's convention"""
    units = LinkSideUnits(1.0, -1, -1)
    b = InProcessMoteusBackend(gear_ratio=1.0, motor_sign=-1, link_sign=-1, device_units=units, **CALM)
    with spying(b) as spy, b:
        th0 = b.read().theta_rad
        for _ in range(100):
            b.write(1.0)
            fb = b.read()
        cmds = _position_commands(spy.take())
    assert cmds and all(c[Register.COMMAND_FEEDFORWARD_TORQUE] == pytest.approx(-1.0) for c in cmds)
    assert fb.theta_rad > th0 + 0.01 and fb.theta_true_rad == pytest.approx(fb.theta_rad, abs=1e-4)
    assert fb.q_rad == pytest.approx(fb.q_true_rad, abs=2e-3)  # one link count


# -- missed replies, watchdog, faults ---------------------------------------------------------


def test_a_missing_reply_is_counted_and_the_command_held() -> None:
    """test that a lost reply raises BackendTimeoutError and counts a miss with the backend still
    ACTIVE, that a read with nothing in flight re-sends the held torque, and the next tick recovers"""
    with InProcessMoteusBackend(gear_ratio=20.0, feedback_timeout_s=0.3, watchdog_timeout_s=2.0,
                               emulate_timing=False) as b, spying(b) as spy:
        b.read()
        b.device.drop_replies(1)
        b.write(0.8)
        with pytest.raises(BackendTimeoutError):
            b.read()
        assert b.state is BackendState.ACTIVE and (b.stats.missed, b.stats.consecutive_missed) == (1, 1)
        spy.take()
        b.read()  # nothing in flight: the held command goes again
        held = _position_commands(spy.take())
        assert len(held) == 1 and held[0][Register.COMMAND_FEEDFORWARD_TORQUE] == pytest.approx(0.8 / 20.0)
        assert b.stats.consecutive_missed == 0 and b.device.applied_torque_Nm == pytest.approx(0.8)


def test_a_burst_of_missing_replies_faults_and_stops_the_driver() -> None:
    """test that max_missed replies lost in a row raise BackendIOError, fault the backend and
    leave the driver stopped (mode STOPPED, no torque)"""
    with InProcessMoteusBackend(gear_ratio=20.0, feedback_timeout_s=0.2, watchdog_timeout_s=2.0, max_missed=3,
                               emulate_timing=False) as b:
        b.read()
        b.device.drop_replies(3)
        for _ in range(2):
            b.write(1.0)
            with pytest.raises(BackendTimeoutError):
                b.read()
        b.write(1.0)
        with pytest.raises(BackendIOError, match="3 replies missing"):
            b.read()
        assert b.state is BackendState.FAULTED
        b.read()
        assert b.device.mode == Mode.STOPPED and b.device.applied_torque_Nm == 0.0


def test_the_drivers_watchdog_zeroes_the_torque_when_commands_stop() -> None:
    """test that when commands stop the emulated moteus enters TIMEOUT and zeroes the torque
    after its watchdog timeout (not before, and well within a generous bound), and that the
    backend then faults with the watchdog as the reason; its safe stop and resume re-arm it"""
    with InProcessMoteusBackend(gear_ratio=20.0, feedback_timeout_s=1.0, watchdog_timeout_s=0.03,
                               emulate_timing=False) as b:
        b.read()
        b.write(2.0)
        assert b.read().status & Status.FAULT == 0 and b.device.applied_torque_Nm == pytest.approx(2.0)
        wait_until(lambda: b.device.mode == Mode.TIMEOUT, timeout_s=10, what="the moteus watchdog tripped",
                   describe=lambda: (b.device.mode, b.device.stats))
        assert b.device.applied_torque_Nm == 0.0 and b.device.stats.watchdog_trips == 1
        assert 0.03 <= b.device.watchdog_delays_s[0] < 1.0
        b.write(2.0)  # ignored in TIMEOUT; the reply says so
        with pytest.raises(BackendIOError, match="watchdog timeout"):
            b.read()
        assert b.fault_reason and "watchdog" in b.fault_reason
        b.read()  # the fault's safe stop is a moteus stop: it leaves TIMEOUT for STOPPED
        assert b.device.mode == Mode.STOPPED and b.device.applied_torque_Nm == 0.0
        b.resume()
        for _ in range(2):  # the first read returns the resume's answer
            b.write(0.5)
            assert b.read().status & Status.FAULT == 0
        assert b.device.mode == Mode.POSITION and b.device.applied_torque_Nm == pytest.approx(0.5)


def test_a_driver_fault_latches_the_backend_fault_with_the_drivers_reason() -> None:
    """test that a moteus fault (33, motor driver fault) makes the real control loop latch its
    BACKEND_IO fault with the driver's own reason in the published status (what the panel
    shows), and that resume is refused while the cause persists"""
    b = InProcessMoteusBackend(gear_ratio=20.0, **CALM)
    fault, reason = fault_through_the_loop(b, lambda: b.device.set_fault(33))
    assert fault & Fault.BACKEND_IO, reason
    assert "moteus id 1: fault 33 (motor driver fault)" in reason
    with InProcessMoteusBackend(gear_ratio=20.0, **CALM) as b2:
        b2.read()
        b2.device.set_fault(38)
        b2.write(0.1)
        with pytest.raises(BackendIOError, match="over temperature"):
            b2.read()
        with pytest.raises(BackendStateError, match="still in fault"):
            b2.resume()
        b2.device.release_fault()
        b2.resume()
        assert b2.state is BackendState.ACTIVE


# -- wrong configuration -----------------------------------------------------------------------


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"node_id": 2, "device_node": 1}, "no answer from moteus id 2"),
    ({"device_bitrate": 500_000}, "bit rate"),
    ({"device_data_bitrate": 2_000_000}, "bit rate"),
    ({"link_encoder": False}, "no load encoder"),
], ids=["unknown-id", "bitrate", "data-bitrate", "no-load-encoder"])
def test_wrong_configuration_fails_at_start_before_any_torque(kwargs: dict, needle: str) -> None:
    """test that an unknown id, a bit-rate mismatch and a missing link encoder make open() raise
    BackendInitError naming the problem, with no position (torque) command ever sent"""
    device_node = kwargs.pop("device_node", None)
    b = InProcessMoteusBackend(gear_ratio=20.0, handshake_timeout_s=1.0, **CALM, **kwargs)
    if device_node is not None:
        b.device.node_id = device_node
    frames = refused_at_start(b, needle)
    assert frames and not _position_commands(frames)


def test_registry_and_options() -> None:
    """test that the registry resolves moteus, moteus-emulated (the driver in a process of its
    own: no virtual bus, the host on sealab-tcp) and moteus-emulated-inprocess, and bad options
    are refused"""
    assert backend_class("moteus") is MoteusBackend
    assert backend_class("moteus-emulated-inprocess") is InProcessMoteusBackend
    assert "interface" not in {o.name for o in EmulatedMoteusBackend.options}
    assert InProcessMoteusBackend(**CALM).device.running is False
    b = create_backend("moteus-emulated", tick_rate_hz=1000.0, **CALM)
    assert b.name == "moteus-emulated" and b.interface == "sealab-tcp"
    with b:
        b.read()
        b.write(0.0)
        assert b.read().t_s > 0
    for bad in ({"node_id": 0}, {"node_id": 127}, {"link_source": 3}, {"gear_ratio": -1.0}, {"motor_sign": 0},
                {"can_prefix": 9000}):
        with pytest.raises(ValueError):
            MoteusBackend(interface="virtual", channel="unused", **bad)
    with pytest.raises(ValueError, match="--moteus-link-source"):
        MoteusBackend.from_options({"link_source": "5"}, tick_rate_hz=2000.0)


def test_bus_timing_follows_the_bit_rates() -> None:
    """test that with timing emulation each reply comes no earlier than the command's and the
    reply's CAN-FD frame times plus the processing delay, at two data bit rates"""
    for data_rate in (5_000_000, 1_000_000):
        with InProcessMoteusBackend(gear_ratio=20.0, data_bitrate=data_rate, feedback_timeout_s=1.0,
                                   watchdog_timeout_s=2.0, processing_delay_s=20e-6) as b:
            b.read()
            for _ in range(10):
                t0 = time.monotonic()
                b.write(0.0)
                b.read()
                # the 48-byte command, the 32-byte reply (make_controller's query)
                floor = (fd_frame_time_s(48, 1e6, data_rate, stuffing=False)
                         + fd_frame_time_s(32, 1e6, data_rate, stuffing=False) + 20e-6)
                assert time.monotonic() - t0 >= floor - 5e-6
            assert min(b.device.stats.reply_delays_s[-10:]) >= floor - 5e-6  # (the start-up frames are shorter)


@pytest.mark.slow
def test_a_preset_over_the_emulated_moteus_matches_the_simulator() -> None:
    """test that fig4b run by the real control loop over the emulated moteus at 2 kHz — the driver
    in its own process, as `sealab serve --backend moteus-emulated` runs it — reaches the
    simulator's metrics within the CAN backend's tolerance, without a fault"""
    preset_matches_the_simulator(
        lambda: EmulatedMoteusBackend(feedback_timeout_s=0.2, watchdog_timeout_s=5.0, emulate_timing=False), 2000.0)


# -- the driver in a process of its own (moteus-emulated) ----------------------------------------


def test_fd_frames_cross_the_loopback_bus_unchanged() -> None:
    """test that the sealab-tcp interface carries the moteus CAN-FD frames (48 and 32 bytes, BRS,
    29-bit IDs) and classic and remote frames unchanged, binds a free port when asked for port 0,
    and sends a frame's own timestamp only with preserve_timestamps"""
    device = can.Bus(interface="sealab-tcp", channel="127.0.0.1:0", listen=True, preserve_timestamps=True)
    host = can.Bus(interface="sealab-tcp", channel=f"127.0.0.1:{device.port}")
    try:
        b = MoteusBackend(interface="virtual", channel="unused", gear_ratio=20.0)
        sent = [b._position_frame(1.25), b._stop_frame, can.Message(arbitration_id=0x2C, data=b"\x01\x02\x03",
                                                                     is_extended_id=False),
                can.Message(arbitration_id=0x029, is_remote_frame=True, dlc=8, is_extended_id=False)]
        for msg in sent:
            host.send(msg)
        for msg in sent:
            got = device.recv(5.0)
            assert got is not None
            assert (got.arbitration_id, got.is_extended_id, got.is_fd, got.bitrate_switch, got.is_remote_frame,
                    got.dlc, bytes(got.data)) == (msg.arbitration_id, msg.is_extended_id, msg.is_fd,
                                                  msg.bitrate_switch, msg.is_remote_frame, msg.dlc, bytes(msg.data))
        reply = reply_frame(1, 0, request_parts(sent[0].data)[1], {Register.MODE: 10, Register.POSITION: 0.5})
        reply.timestamp = 1234.5
        device.send(reply)
        got = host.recv(5.0)
        assert got is not None and got.timestamp == 1234.5 and len(got.data) == 32
        assert parse_message(got).values[Register.POSITION] == 0.5
        host.send(can.Message(timestamp=99.0, arbitration_id=1, data=b"", is_extended_id=False))
        got = device.recv(5.0)
        assert got is not None and got.timestamp > 1e9  # the host's bus stamps the time of sending
    finally:
        host.shutdown()
        device.shutdown()


def test_the_emulated_moteus_runs_in_its_own_process_with_its_faults_and_ends_with_the_backend() -> None:
    """test that moteus-emulated runs the driver in a child process (its pid is not ours; the
    simulator controls reach it), that a fault raised there latches the loop's BACKEND_IO fault
    with the driver's reason, and that closing the backend ends the process"""
    b = EmulatedMoteusBackend(**CALM)
    holder: dict = {}

    def inject() -> None:
        holder["pid"] = b.device.describe()["device"]["process"]
        b.device.set_fault(33)  # a remote call of the driver's own test hook

    fault, reason = fault_through_the_loop(b, inject)
    assert fault & Fault.BACKEND_IO and "moteus id 1: fault 33 (motor driver fault)" in reason, reason
    assert holder["pid"] not in (None, os.getpid())
    assert b.device.proc is None and not b.device.running
    with pytest.raises(ProcessLookupError):  # the child is gone (reaped: no such process)
        os.kill(holder["pid"], 0)


def test_the_driver_process_mode_needs_its_backend() -> None:
    """test that `sealab emulated-device --driver moteus` without --control, or --control without
    the key its backend gives, is refused with the reason"""
    run = subprocess.run([sys.executable, "-m", "server.cli", "emulated-device", "--driver", "moteus"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--driver needs --control" in run.stderr
    env = {k: v for k, v in os.environ.items() if k != "SEALAB_DEVICE_AUTHKEY"}
    run = subprocess.run([sys.executable, "-m", "server.cli", "emulated-device", "--driver", "odrive", "--control"],
                         capture_output=True, text=True, timeout=60, env=env)
    assert run.returncode == 2 and "SEALAB_DEVICE_AUTHKEY is not set" in run.stderr


def test_the_remembered_parse_equals_the_packages_for_every_frame() -> None:
    """test that ParseMemo gives what moteus.protocol.parse_registers gives for every frame of
    a sequence of torque commands, stops, other limits, and replies whose values (and mode,
    fault, NaNs) change, and that it does read most of them without the package"""
    b = MoteusBackend(interface="virtual", channel="unused", gear_ratio=20.0)
    other = MoteusBackend(interface="virtual", channel="unused", gear_ratio=20.0, tau_max_Nm=3.0)
    rng = np.random.default_rng(2)
    queries = request_parts(b._position_frame(0.0).data)[1]
    commands, replies = ParseMemo(), ParseMemo()
    for i in range(400):
        tau = float(rng.uniform(-8, 8))
        cmd = (b._stop_frame if i % 97 == 5 else other._position_frame(tau) if i % 89 == 7
               else b._position_frame(0.5 if i % 50 < 3 else tau))
        got, want = commands.parse(cmd.data), parse_registers(bytes(cmd.data))
        assert _same_values(got.command, want.command) and got.query == want.query and got.errors == want.errors, i
        values = {Register.MODE: 1 if i % 61 == 3 else 10, Register.POSITION: float(rng.normal()),
                  Register.VELOCITY: 0.0 if i % 40 < 10 else float(rng.normal()),
                  Register.TORQUE: tau / 20.0, Register.FAULT: 33 if i % 61 == 3 else 0,
                  Register.ENCODER_1_POSITION: math.nan if i % 71 == 9 else float(rng.normal()),
                  Register.ENCODER_VALIDITY: 3}
        reply = reply_frame(1, 0, queries, values)
        got, want = replies.parse(reply.data), parse_registers(bytes(reply.data))
        assert _same_values(got.response, want.response), i
    assert commands.hits > 300 and replies.hits > 250, (commands.hits, replies.hits)


def _same_values(a: dict, b: dict) -> bool:
    """Equal register dicts (same registers in the same order, NaN equal to NaN)."""
    return list(a) == list(b) and all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in b)


def test_the_driver_process_leaves_no_state_file_even_when_killed() -> None:
    """test that the state file the backend and its driver process share has no name in
    /dev/shm once both mapped it (the data still flow through it), so a driver process killed
    with SIGKILL, or a crashed control process, leaves nothing behind"""
    folder = "/dev/shm" if os.path.isdir("/dev/shm") else None
    if folder is None:
        pytest.skip("no /dev/shm")

    b = EmulatedMoteusBackend(**CALM)
    try:
        b.device.start()
        path = b.device.state_path  # (other tests' drivers may run beside: this one's file)
        assert path is not None and str(path).startswith(f"{folder}/sealab-driver-"), path
        steps0 = b.device.steps  # read through the shared mapping
        assert not path.exists(), path
        assert b.device.steps == steps0 and b.device.applied_torque_Nm == 0.0
        pid = b.device.proc.pid
        os.kill(pid, 9)
        b.device.proc.wait(timeout=10)
        assert not path.exists(), path
    finally:
        b.device.stop()
    assert not path.exists(), path
