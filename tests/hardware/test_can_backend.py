"""Tests of the CAN backend and the emulated SEA device over python-can's real ``virtual``
interface: handshake, the tick protocol, missing/stale frames, the device watchdog, faults,
bus accounting, python-can configuration, simulator resets, and presets run by the real
control loop over the emulated bus matching the simulator."""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from control_core.controllers import MODE_CODES
from control_core.scenario import get_preset, simulate
from hardware import (
    BackendInitError,
    BackendIOError,
    BackendState,
    BackendStateError,
    BackendTimeoutError,
    Status,
    backend_class,
    create_backend,
)
from hardware.can_backend import CanBackend, EmulatedCanBackend, bus_config
from hardware.can_protocol import (
    DEVICE_ENABLED,
    DeviceState,
    FaultCode,
    frame_bits,
)
from hardware.emulated_device import EmulatedSeaDevice
from hardware.sim import SimBackend
from server.analysis.records import metrics_from_records
from server.ipc.shm import StateSegment
from server.loop.control import ControlLoop
from server.protocol.layout import ACK_OK
from server.testing.waiting import wait_until
from tests.loop_helpers import test_segment_name

# Tests of behaviour, not of real-time timing: deadlines long enough that a loaded test machine
# neither misses a frame nor trips the device watchdog (the tests that want those set their own).
SLOW_OK = 1.0  # s, feedback deadline
CALM_WATCHDOG = 2.0  # s, device watchdog
MISS_WAIT = 0.3  # s, feedback deadline of tests that lose answers on purpose (each loss waits it)


def _channel() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def emulated() -> Iterator[EmulatedCanBackend]:
    b = EmulatedCanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False)
    b.open()
    try:
        yield b
    finally:
        b.close()


# -- handshake and tick protocol ---------------------------------------------------------


def test_first_read_is_the_initial_sample_like_the_simulator() -> None:
    """test that the handshake's Initial frame is the first read() and equals SimBackend's first read."""
    sim = SimBackend().open()
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK) as b:  # default watchdog; never enabled here
        fb, ref = b.read(), sim.read()
        assert (fb.t_s, fb.q_rad, fb.theta_rad) == (ref.t_s, ref.q_rad, ref.theta_rad)
        assert b.device.state is DeviceState.DISABLED  # configured, torque not yet enabled
        assert b.device.watchdog_timeout_s == pytest.approx(0.050)  # the host default reaches the device
    sim.close()


def test_emulated_feedback_equals_the_simulator_tick_for_tick() -> None:
    """test that with torques on the 0.5 mN·m grid the emulated loop reproduces SimBackend exactly."""
    sim = SimBackend().open()
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False) as b:
        for i in range(300):
            fb, ref = b.read(), sim.read()
            assert (fb.t_s, fb.q_rad, fb.theta_rad, fb.q_true_rad, fb.tau_s_true_Nm) == \
                   (ref.t_s, ref.q_rad, ref.theta_rad, ref.q_true_rad, ref.tau_s_true_Nm)
            tau = round(math.sin(i / 20.0) / 0.0005) * 0.0005
            b.write(tau)
            sim.write(tau)
    sim.close()


def test_receive_latch_reports_samples_one_tick_old() -> None:
    """test that latch='receive' answers with the encoders latched when the command arrived."""
    sim = SimBackend().open()
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False,
                            latch="receive") as b:
        ref = [sim.read()]
        got = [b.read()]
        for _ in range(50):
            b.write(1.0)
            sim.write(1.0)
            got.append(b.read())
            ref.append(sim.read())
    assert [g.theta_rad for g in got[1:]] == [r.theta_rad for r in ref[:-1]]
    sim.close()


def test_open_without_a_device_fails_with_init_error() -> None:
    """test that open() on a silent channel raises BackendInitError after the handshake timeout."""
    b = CanBackend(interface="virtual", channel=_channel(), handshake_timeout_s=0.05)
    with pytest.raises(BackendInitError, match="no answer"):
        b.open()
    assert b.state is BackendState.CLOSED


def test_protocol_version_mismatch_fails_open() -> None:
    """test that a device speaking another protocol version makes open() raise BackendInitError."""
    ch = _channel()
    with EmulatedSeaDevice(channel=ch, protocol_version=2):
        b = CanBackend(interface="virtual", channel=ch, handshake_timeout_s=0.3)
        with pytest.raises(BackendInitError, match="protocol"):
            b.open()


def test_stale_feedback_is_counted_and_skipped(emulated: EmulatedCanBackend) -> None:
    """test that an answer to a superseded command is counted stale and the newest is returned."""
    emulated.read()
    emulated.write(0.1)
    emulated.write(0.2)  # the first command's answer is now stale
    emulated.read()
    assert emulated.stats.stale == 1 and emulated.stats.missed == 0
    emulated.write(0.0)
    emulated.read()
    assert emulated.stats.feedback_ok == 2


def test_one_missing_frame_raises_timeout_and_keeps_state() -> None:
    """test that one lost answer raises BackendTimeoutError, counts a miss, and the next tick recovers."""
    with EmulatedCanBackend(feedback_timeout_s=MISS_WAIT, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False) as b:
        b.read()
        b.device.drop_feedback(1)
        b.write(0.1)
        with pytest.raises(BackendTimeoutError):
            b.read()
        assert b.state is BackendState.ACTIVE
        assert (b.stats.missed, b.stats.consecutive_missed) == (1, 1)
        b.write(0.1)
        b.read()
        assert b.stats.consecutive_missed == 0 and b.stats.max_consecutive_missed == 1
        # a loop that skips write() after a miss still gets feedback (read re-sends the command)
        b.device.drop_feedback(1)
        b.write(0.1)
        with pytest.raises(BackendTimeoutError):
            b.read()
        b.read()
        assert b.state is BackendState.ACTIVE


def test_lost_feedback_burst_latches_the_fault_and_stops_safely() -> None:
    """test that max_missed answers lost in a row raise BackendIOError, fault and safe-stop the device."""
    with EmulatedCanBackend(feedback_timeout_s=MISS_WAIT, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False,
                            max_missed=3) as b:
        b.read()
        b.write(1.0)
        b.read()
        assert b.device.applied_torque_Nm == pytest.approx(1.0)
        b.device.drop_feedback(3)
        for _ in range(2):
            b.write(1.0)
            with pytest.raises(BackendTimeoutError):
                b.read()
        b.write(1.0)
        with pytest.raises(BackendIOError, match="3 feedback frames missing"):
            b.read()
        assert b.state is BackendState.FAULTED and "missing" in b.fault_reason
        fb = b.read()  # the answer to the safe-stop command
        assert not fb.status & DEVICE_ENABLED
        assert b.device.state is DeviceState.DISABLED and b.device.applied_torque_Nm == 0.0
        b.resume()
        assert b.state is BackendState.ACTIVE
        b.read()
        b.write(0.5)
        b.read()
        assert b.device.state is DeviceState.ENABLED


def test_device_watchdog_zeroes_torque_when_commands_stop() -> None:
    """test that the device zeroes torque and latches WATCHDOG when commands stop, and the host faults."""
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK, emulate_timing=False, watchdog_timeout_s=0.02) as b:
        b.read()
        b.write(2.0)
        assert b.read().status & DEVICE_ENABLED
        wait_until(lambda: b.device.state is DeviceState.FAULT, timeout_s=10,  # no command for > 20 ms
                   what="the device watchdog tripped", describe=lambda: (b.device.state, b.device.stats))
        assert b.device.applied_torque_Nm == 0.0 and b.device.fault_code is FaultCode.WATCHDOG
        assert b.device.stats.watchdog_trips == 1
        b.write(2.0)  # refused by the faulted device: answered with Fault + Watchdog
        with pytest.raises(BackendIOError, match="WATCHDOG"):
            b.read()
        assert b.state is BackendState.FAULTED
        assert b.read().status & Status.WATCHDOG
        assert b.device.applied_torque_Nm == 0.0
        b.resume()  # ClearFault
        assert not b.read().status & Status.FAULT
        b.write(0.5)
        assert b.read().status & DEVICE_ENABLED


def test_device_stays_safe_while_disabled_without_commands() -> None:
    """test that a safe-stopped (disabled) device does not trip its watchdog when commands stop,
    while an enabled one does."""
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK, emulate_timing=False, watchdog_timeout_s=0.1) as b:
        b.read()
        b.write(0.5)
        b.read()
        b.safe_stop()
        b.read()
        assert b.device.state is DeviceState.DISABLED and b.device.applied_torque_Nm == 0.0
        time.sleep(0.5)  # five watchdog periods without a command (the point of the test, not a sync)
        assert b.device.state is DeviceState.DISABLED and b.device.stats.watchdog_trips == 0
        b.resume()
        b.read()
        b.write(0.5)
        b.read()  # enabled: now the same silence trips the watchdog
        wait_until(lambda: b.device.stats.watchdog_trips == 1, timeout_s=10, what="the watchdog tripped",
                   describe=lambda: (b.device.state, b.device.stats))


def test_estop_faults_the_backend(emulated: EmulatedCanBackend) -> None:
    """test that an engaged estop reports ESTOP, faults the backend and blocks resume until released."""
    emulated.read()
    emulated.write(1.0)
    emulated.read()
    emulated.device.set_estop(True)
    emulated.write(1.0)
    with pytest.raises(BackendIOError, match="ESTOP"):
        emulated.read()
    assert emulated.read().status & Status.ESTOP
    with pytest.raises(BackendStateError, match="fault"):
        emulated.resume()
    assert emulated.state is BackendState.FAULTED
    emulated.device.set_estop(False)
    emulated.resume()
    assert emulated.state is BackendState.ACTIVE


def test_device_torque_limit_clamps_and_reports() -> None:
    """test that the device clamps to its own limit and sets TORQUE_LIMITED in the feedback."""
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False,
                            device_tau_max_Nm=2.0) as b:
        b.read()
        b.write(5.0)
        fb = b.read()
        assert fb.status & Status.TORQUE_LIMITED
        assert b.device.applied_torque_Nm == pytest.approx(2.0)
        b.write(1.0)
        assert not b.read().status & Status.TORQUE_LIMITED


def test_two_nodes_share_one_bus() -> None:
    """test that node IDs keep two actuators on one channel apart."""
    ch = _channel()
    with EmulatedSeaDevice(channel=ch, node_id=1) as d1, EmulatedSeaDevice(channel=ch, node_id=2) as d2:
        calm = {"feedback_timeout_s": SLOW_OK, "watchdog_timeout_s": CALM_WATCHDOG}
        with CanBackend(interface="virtual", channel=ch, node_id=1, **calm) as b1, \
             CanBackend(interface="virtual", channel=ch, node_id=2, **calm) as b2:
            b1.read()
            b2.read()
            b1.write(1.0)
            b2.write(-1.0)
            b1.read()
            b2.read()
            assert d1.applied_torque_Nm == pytest.approx(1.0) and d2.applied_torque_Nm == pytest.approx(-1.0)
            assert b1.stats.stale == b2.stats.stale == 0


# -- timing and accounting ----------------------------------------------------------------


def test_device_answers_after_the_frame_times_of_the_bitrate() -> None:
    """test that each answer is sent no earlier than command + answer frame times + processing."""
    for bitrate in (1_000_000, 250_000):
        with EmulatedCanBackend(bitrate=bitrate, feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG,
                                processing_delay_s=20e-6) as b:
            b.read()
            nominal = (frame_bits(4) + frame_bits(8)) / bitrate + 20e-6
            for _ in range(20):
                t0 = time.monotonic()
                b.write(0.0)
                b.read()
                assert time.monotonic() - t0 >= nominal - 5e-6  # the host sees it no earlier
            delays = b.device.stats.reply_delays_s
            assert len(delays) == 20
            assert min(delays) >= nominal - 5e-6  # slack for the wall/monotonic clock conversion


def test_a_late_device_thread_answers_in_model_time_and_a_late_loop_still_gets_it() -> None:
    """test that when the emulator thread and the loop are both held up past the deadline (the
    machine stalled), the answer keeps its bus-time stamp and is received, not counted missing;
    the emulator's lag is counted."""
    with EmulatedCanBackend(feedback_timeout_s=0.6e-3, watchdog_timeout_s=CALM_WATCHDOG) as b:
        b.read()
        for _ in range(5):
            sent = len(b.device.stats.reply_delays_s)  # appended once the answer is on the bus
            with b.device._lock:  # the device thread cannot answer while this is held
                b.write(0.0)
                time.sleep(0.003)  # and the loop comes 2.4 ms past its deadline
            # the device catches up before the loop reads (whether it catches up within the
            # read's own grace wait depends on the machine's load: not what is tested here)
            wait_until(lambda sent=sent: len(b.device.stats.reply_delays_s) > sent, timeout_s=10,
                       what="the late answer sent", describe=lambda: b.device.stats)
            b.read()
        assert b.stats.missed == 0 and b.stats.feedback_ok >= 5
        assert b.device.stats.late_answers >= 5 and b.device.stats.max_lag_s > 1e-3
        # a device that does not answer at all is still missing, however late the loop is
        b.device.drop_feedback(1)
        b.write(0.0)
        time.sleep(0.003)
        with pytest.raises(BackendTimeoutError):
            b.read()
        assert b.stats.missed == 1


def test_a_wait_overrun_by_a_stall_waits_again_but_not_forever() -> None:
    """test the emulated backend's rule for waits the machine stalled: a wait that woke far past
    its end waits another period (again after each stall, up to STALL_WAIT_MAX_S per read);
    one that ended on time is final."""
    b = EmulatedCanBackend(tick_rate_hz=2000.0)  # not opened: the rule alone
    now = time.monotonic_ns()
    b._wait_end_ns(now - 10_000_000)  # a read starting now, its deadline long past
    assert b._wait_more_ns(time.monotonic_ns()) is None  # woke on time, nothing came: missing
    more = b._wait_more_ns(time.monotonic_ns() - 3_000_000)  # woke 3 ms late: a stall
    assert more is not None and more - time.monotonic_ns() > 400_000  # ≈ one period more
    assert b._wait_more_ns(time.monotonic_ns() - 3_000_000) is not None  # and again after another
    b._read_start_ns -= int(EmulatedCanBackend.STALL_WAIT_MAX_S * 1e9) + 1
    assert b._wait_more_ns(time.monotonic_ns() - 3_000_000) is None  # but not past the cap


def test_bus_bits_count_every_frame(emulated: EmulatedCanBackend) -> None:
    """test that the bus-load figure counts every frame sent and received with its stuffed length."""
    emulated.read()
    for _ in range(100):
        emulated.write(0.0)
        emulated.read()
    s = emulated.stats
    received_8_byte = 1 + s.heartbeats + s.feedback_ok + s.stale  # Initial FB, heartbeats, answers
    assert s.bits == frame_bits(8) + frame_bits(4) * s.commands_sent + frame_bits(8) * received_8_byte
    assert emulated.bus_load(1.0) == pytest.approx(s.bits / 1e6)
    assert emulated.bus_load(1.0, stuffing=False) < emulated.bus_load(1.0)


# -- configuration and registry -------------------------------------------------------------


def test_bus_config_uses_python_can_configuration(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """test that interface=None takes interface, channel and bitrate from python-can's configuration."""
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    assert bus_config() == {"interface": "virtual", "channel": "from-env", "bitrate": 500000}
    assert bus_config(channel="mine", receive_own_messages=False)["channel"] == "mine"
    assert bus_config("socketcan", "can0", 1_000_000, fd=False) == {
        "interface": "socketcan", "channel": "can0", "bitrate": 1_000_000, "fd": False}


def test_bus_config_without_any_interface_raises(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """test that no interface anywhere raises BackendInitError naming the fix."""
    monkeypatch.setenv("HOME", str(tmp_path))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(BackendInitError, match="CAN_INTERFACE"):
        bus_config()


def test_can_backend_opens_from_python_can_environment(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """test that CanBackend() with no interface finds the bus through python-can's environment variables."""
    ch = _channel()
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", ch)
    with EmulatedSeaDevice(channel=ch) as dev:
        with CanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG) as b:
            b.read()
            b.write(0.25)
            b.read()
            assert dev.applied_torque_Nm == pytest.approx(0.25)


def test_registry_builds_the_can_backends() -> None:
    """test that the lazy registry resolves 'can' and 'can-emulated' and passes tick_rate_hz."""
    assert backend_class("can") is CanBackend
    b = create_backend("can-emulated", tick_rate_hz=1000.0, feedback_timeout_s=SLOW_OK,
                       watchdog_timeout_s=CALM_WATCHDOG)
    assert isinstance(b, EmulatedCanBackend) and b.dt_s == pytest.approx(1e-3)
    with b:
        b.read()
        b.write(0.0)
        assert b.read().t_s == pytest.approx(1e-3)


def test_bad_parameters_raise_value_error() -> None:
    """test that out-of-range constructor arguments raise ValueError."""
    for kwargs in ({"node_id": 0}, {"node_id": 16}, {"tick_rate_hz": 0.0}, {"max_missed": 0},
                   {"tau_max_Nm": 20.0}, {"watchdog_timeout_s": 0.0}):
        with pytest.raises(ValueError):
            CanBackend(interface="virtual", channel="unused", **kwargs)
    with pytest.raises(ValueError):
        EmulatedSeaDevice(latch="sometimes")


def test_device_exposes_the_simulator_controls(emulated: EmulatedCanBackend) -> None:
    """test that backend.device injects disturbances, sets the environment and resets like SimBackend."""
    dev = emulated.device
    emulated.read()
    dev.inject({"type": "step", "torque_Nm": 0.3, "t0_s": 0.0, "t1_s": 1.0})
    emulated.write(0.0)
    assert emulated.read().tau_dis_Nm == pytest.approx(0.3)
    dev.set_environment({"type": "wall", "q_wall_rad": 0.0})
    assert dev.describe()["environment"]["type"] == "wall"
    dev.set_weight(0.0)
    assert dev.plant_params.weight_kg == 0.0
    dev.clear_disturbances()
    dev.reset_state(0.2)
    emulated.write(0.0)
    assert emulated.read().q_true_rad == pytest.approx(0.2, abs=1e-3)


# -- the loop on a backend without simulator controls ---------------------------------------


SIM_COMMANDS = [
    {"op": "sim", "action": "weight", "weight_kg": 0.0},
    {"op": "sim", "action": "inject", "disturbance": {"type": "step", "torque_Nm": 0.3, "t0_s": 0.0, "t1_s": 1.0}},
    {"op": "sim", "action": "clear_disturbances"},
    {"op": "sim", "action": "environment", "environment": {"type": "wall", "q_wall_rad": 0.0}},
    {"op": "sim", "action": "human_hold", "q_rad": 0.1},
    {"op": "sim", "action": "reset", "q0_rad": 0.2},
    {"ops": [{"op": "params", "set": {"position.rho_Nm": 0.05}}, {"op": "sim", "action": "reset"}]},
]


def test_the_loop_refuses_simulator_commands_on_a_backend_without_them() -> None:
    """test that the real control loop over the real CanBackend (a python-can virtual bus, the
    emulated device at its other end) refuses every simulator command with ACK_REFUSED and
    applies nothing of it (the device's simulator and the loop's configuration unchanged),
    publishes no simulator status, and still runs a preset without touching the simulator"""
    from server.protocol.commands import ACK_REFUSED

    channel = _channel()
    dev = EmulatedSeaDevice(interface="virtual", channel=channel, emulate_timing=False).start()
    b = CanBackend(interface="virtual", channel=channel, feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG)
    seg = StateSegment.create(test_segment_name("unit"))
    try:
        b.open()
        assert b.simulator() is None
        lp = ControlLoop(b, seg)
        for _ in range(20):
            lp.tick()
        before = (dev.describe(), dev.plant_params, lp.stack.config)
        assert seg.read_status()["sim"] is None and seg.read_status()["backend"] == "can"
        for cmd in SIM_COMMANDS:
            v = seg.send_command(cmd)
            lp.tick()
            status, msg = seg.wait_applied(v, timeout_s=10)
            assert status == ACK_REFUSED and "the can backend has no simulator controls" in msg, (cmd, status, msg)
            assert lp.cmd_version < v
        for _ in range(20):
            lp.tick()
        after = dev.describe()
        assert (after["environment"], after["disturbances"], after["weight_kg"]) == (
            before[0]["environment"], before[0]["disturbances"], before[0]["weight_kg"])
        assert dev.plant_params == before[1] and lp.stack.config == before[2] and lp.fault == 0
        assert abs(lp.last_q_rad - 0.2) > 0.05  # never reset to 0.2
        # a preset on hardware sets the controller, reference and mode only (fig6a's wall stays
        # physical), and starts where the actuator is: through its approach (2 N·m needs the
        # contact first, sought in position control), never a reset
        v = seg.send_command({"op": "preset", "name": "fig6a", "reset": True})
        lp.tick()
        status, msg = seg.wait_applied(v, timeout_s=10)
        assert status == ACK_OK, msg
        st = lp.status()
        assert st["approach"]["phase"] == "settle" and st["approach"]["needs_contact"] is True  # at rest first
        assert st["preset"]["t0_s"] is None and st["preset"]["reset"] is False
        assert lp.stack.mode == "position" and dev.describe()["environment"] == before[0]["environment"]
    finally:
        try:
            b.close()
        finally:
            dev.stop()
            seg.close(unlink=True)


# -- presets over the emulated bus ---------------------------------------------------------


@pytest.mark.parametrize("hold_device", [False, True], ids=["answered-before-reset", "answered-after-reset"])
def test_first_read_after_a_reset_is_the_reset_state_like_the_simulator(hold_device: bool) -> None:
    """test that write, device.reset_state, read (the loop's order when a preset or sim reset
    applies) returns the reset state itself, as SimBackend does, whether the device answered the
    command before or after the reset."""
    sim = SimBackend().open()
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False) as b:
        for _ in range(50):
            b.read()
            sim.read()
            b.write(0.5)
            sim.write(0.5)
        b.read()
        sim.read()
        n = b.device.stats.commands
        if hold_device:
            with b.device._lock:  # the device thread cannot handle the command before the reset
                b.write(0.5)
                b.device.reset_state(0.2)
        else:
            b.write(0.5)
            wait_until(lambda: b.device.stats.commands > n, timeout_s=10, what="the device handled the command")
            b.device.reset_state(0.2)
        sim.write(0.5)
        sim.reset_state(0.2)
        fb, ref = b.read(), sim.read()
        assert fb.q_true_rad == 0.2
        assert (fb.q_rad, fb.theta_rad, fb.q_true_rad, fb.theta_true_rad) == \
               (ref.q_rad, ref.theta_rad, ref.q_true_rad, ref.theta_true_rad)
        # (the device steps its clock when it handles a command, the simulator when it is
        # read: after a reset the clocks may differ by the tick of the discarded answer)
        t0, t0_ref = fb.t_s, ref.t_s
        for _ in range(20):  # and the runs go on together
            b.write(0.5)
            sim.write(0.5)
            fb, ref = b.read(), sim.read()
            assert (fb.q_rad, fb.theta_rad, fb.q_true_rad) == (ref.q_rad, ref.theta_rad, ref.q_true_rad)
            assert fb.t_s - t0 == pytest.approx(ref.t_s - t0_ref, abs=1e-12)
    sim.close()


def test_reset_before_the_first_read_replaces_the_initial_sample() -> None:
    """test that a reset right after open() makes the first read return the reset state, not the
    handshake's Initial sample."""
    with EmulatedCanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False) as b:
        b.device.reset_state(0.3)
        assert b.read().q_true_rad == 0.3


def _preset_over_can_through_the_loop(name: str, duration_s: float) -> tuple[dict[str, float], dict[str, Any]]:
    """Run preset ``name`` for ``duration_s`` with the real ControlLoop (ticked by hand, faster
    than real time) over the emulated CAN backend; return its metrics (from the ring, as
    ``sealab serve`` computes them) and counters."""
    scn = get_preset(name)
    b = EmulatedCanBackend(feedback_timeout_s=SLOW_OK, watchdog_timeout_s=CALM_WATCHDOG, emulate_timing=False)
    seg = StateSegment.create(test_segment_name("unit"))
    try:
        b.open()
        lp = ControlLoop(b, seg)
        for _ in range(100):  # idle first: the link sags, the preset's reset puts it back
            lp.tick()
        # reset: an emulated device stands in for hardware and keeps its state by default
        v = seg.send_command({"op": "preset", "name": name, "settings": {"duration_s": duration_s}, "reset": True})
        lp.tick()
        status, msg = seg.wait_applied(v, timeout_s=10)
        assert status == ACK_OK, msg
        n = int(round(duration_s * scn.controller.tick_rate_hz))
        for _ in range(n - 1):
            lp.tick()
        recs = seg.window(n)
        assert recs["seq"][0] == lp.preset["seq0"] and np.all(recs["mode"] == MODE_CODES[scn.mode])
        assert recs["q_true_rad"][0] == scn.q0_rad  # the reset reached the first sample
        counters = {"fault": lp.fault, "loop_missed": lp.missed_feedback, "can_missed": b.stats.missed,
                    "feedback_ok": b.stats.feedback_ok}
    finally:
        try:
            b.close()
        finally:
            seg.close(unlink=True)
    return metrics_from_records(recs, scn), counters


# Tolerances: over the bus the loop differs from `sealab sim` only in the torque's 0.5 mN·m
# quantisation on the wire (with torques on that grid they agree bit for bit, see
# test_emulated_feedback_equals_the_simulator_tick_for_tick).  A ±0.25 mN·m error in a
# switching (sgn) controller reorders individual switches, so the chattering decorrelates
# while its statistics do not.  The runs are deterministic (the device steps once per
# command); observed (fig4b / fig6a, identical in every run, with and without coverage):
# rms_error 1.74 / 0.17 %, max_error (one sample) 3.01 / 0.18 %, hf_torque_rms 1.36 / 0.18 %,
# torque_tv 0.17 / 0.19 %, peak_torque 0.22 / 0.01 %.
RELATIVE_TOL = {"rms_error": 0.025, "max_error": 0.04, "rms_error_quiet": 0.025, "hf_torque_rms": 0.02,
                "torque_tv": 0.01, "peak_torque": 0.01}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fig4b", "fig6a"])
def test_presets_over_emulated_can_match_the_simulator(name: str) -> None:
    """test that a preset run by the real control loop over the emulated CAN device reaches the
    simulator's metrics, with no frame missing."""
    duration_s = 4.0
    ref = simulate(get_preset(name), duration_s=duration_s).metrics()
    got, counters = _preset_over_can_through_the_loop(name, duration_s)
    assert counters["fault"] == 0 and counters["loop_missed"] == 0 and counters["can_missed"] == 0, counters
    assert counters["feedback_ok"] >= duration_s * 2000, counters
    for key, tol in RELATIVE_TOL.items():
        if math.isnan(ref[key]):
            assert math.isnan(got[key]), key
        else:
            assert got[key] == pytest.approx(ref[key], rel=tol), key
    assert got["saturated_fraction"] == ref["saturated_fraction"] == 0.0
