"""The control loop: commands, faults, bumpless switching — in-process, tick by tick."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_core.scenario import PRESETS, simulate
from hardware import BackendState
from hardware.sim import SimBackend
from server.analysis.records import metrics_from_records
from server.ipc.shm import StateSegment
from server.loop.control import ACK_INVALID, ACK_REFUSED, ControlLoop, Fault
from server.protocol.layout import ACK_OK
from tests.loop_helpers import run, send, test_segment_name


@pytest.fixture
def loop():
    seg = StateSegment.create(test_segment_name("unit"))
    backend = SimBackend()
    backend.open()
    lp = ControlLoop(backend, seg)
    yield lp
    backend.close()
    seg.close(unlink=True)




def test_preset_through_the_loop_matches_sealab_sim(loop):
    """test that fig6a run through ControlLoop and the ring gives the metrics of `sealab sim fig6a`"""
    run(loop, 100)
    status, msg = send(loop, {"op": "preset", "name": "fig6a", "settings": {"duration_s": 4}})
    assert status == ACK_OK, msg
    seq0 = loop.preset["seq0"]
    run(loop, 8000 - 1)
    recs = loop.seg.window(8000)
    assert recs["seq"][0] == seq0
    got = metrics_from_records(recs, PRESETS["fig6a"])
    want = simulate(PRESETS["fig6a"], duration_s=4.0).metrics()
    for k in ("rms_error", "max_error", "hf_torque_rms", "peak_torque"):
        assert got[k] == pytest.approx(want[k], rel=1e-9), k


def test_command_changes_behaviour_at_the_tick_it_is_applied(loop):
    """test that a mode command takes effect at exactly the tick whose record carries its version"""
    run(loop, 50)
    v = loop.seg.send_command({"ops": [{"op": "reference", "kind": "position",
                                        "reference": {"type": "sine", "amplitude": 0.1, "frequency_hz": 1}},
                                       {"op": "mode", "mode": "position"}]})
    run(loop, 50)
    recs = loop.seg.window(100)
    first = int(np.argmax(recs["cmd_version"] >= v))
    assert first == 50
    assert np.all(recs["mode"][:first] == 0) and np.all(recs["mode"][first:] == 1)
    assert np.all(recs["tau_m_applied_Nm"][:first] == 0.0)
    assert np.any(recs["tau_m_applied_Nm"][first:] != 0.0)


def test_invalid_command_changes_nothing(loop):
    """test that a command with one bad op is refused whole, with a field-level message"""
    before = loop.stack.config
    status, msg = send(loop, {"ops": [{"op": "params", "set": {"position.rho_Nm": 0.05}},
                                      {"op": "params", "set": {"position.g_smc_rad_s": -3}}]})
    assert status == ACK_INVALID
    assert "ops[1]" in msg and "g_smc_rad_s" in msg
    assert loop.stack.config == before
    status, msg = send(loop, {"op": "params", "set": {"position.rho_Nm": 0.05}})
    assert status == ACK_OK and loop.stack.config.position.rho_Nm == 0.05


@pytest.mark.parametrize("payload", [{"op": "warp"}, {"ops": []}, {"op": "mode", "mode": "turbo"},
                                     {"op": "reference", "reference": {"type": "sine", "amplitude": "x"}},
                                     {"op": "params", "set": {"nope.x": 1}}, {"op": "preset", "name": "fig99"},
                                     {"op": "sim", "action": "weight", "weight_kg": "heavy"},
                                     {"op": "sim", "action": "weight", "weight_kg": 1e6},
                                     {"op": "sim", "action": "teleport"}])
def test_malformed_commands_are_refused(loop, payload):
    """test that malformed commands get an error ack and leave the mode idle"""
    status, msg = send(loop, payload)
    assert status == ACK_INVALID and msg
    assert loop.stack.mode == "idle"


def test_nan_cannot_even_be_sent(loop):
    """test that NaN is refused when the command is written (strict JSON), before the loop sees it"""
    with pytest.raises(ValueError):
        loop.seg.send_command({"op": "params", "set": {"position.rho_Nm": float("nan")}})


def test_fault_latches_safe_stops_and_clears(loop):
    """test that a deflection-limit violation latches, zeroes the torque, refuses commands and clears"""
    send(loop, {"op": "preset", "name": "fig4b"})
    run(loop, 400)
    status, _ = send(loop, {"op": "safety", "set": {"deflection_max_rad": 1e-4}})
    assert status == ACK_OK
    run(loop, 5)
    assert loop.fault & Fault.DEFLECTION_LIMIT
    assert loop.backend.state == BackendState.SAFE_STOPPED
    recs = loop.seg.window(3)
    assert np.all(recs["tau_m_applied_Nm"] == 0.0) and np.all(recs["fault"] & int(Fault.DEFLECTION_LIMIT))
    assert loop.seg.fault & int(Fault.DEFLECTION_LIMIT)
    status, msg = send(loop, {"op": "mode", "mode": "position"})
    assert status == ACK_REFUSED and "DEFLECTION_LIMIT" in msg
    # cleared while the cause persists: idle applies no torque, but a controller re-latches at once
    send(loop, {"op": "clear_fault"})
    run(loop, 2)
    assert loop.fault == 0
    send(loop, {"op": "mode", "mode": "position"})
    run(loop, 2)
    assert loop.fault & Fault.DEFLECTION_LIMIT and loop.stack.mode == "idle"
    send(loop, {"op": "safety", "set": {"deflection_max_rad": 0.25}})
    send(loop, {"op": "clear_fault"})
    run(loop, 2)
    assert loop.fault == 0 and loop.backend.state == BackendState.ACTIVE
    status, _ = send(loop, {"op": "mode", "mode": "position"})
    assert status == ACK_OK


def test_estop_latches_until_cleared(loop):
    """test that the emergency stop zeroes the torque and holds until clear_fault"""
    send(loop, {"op": "preset", "name": "fig4b"})
    run(loop, 200)
    send(loop, {"op": "estop"})
    run(loop, 200)
    recs = loop.seg.window(200)
    assert np.all(recs["tau_m_applied_Nm"] == 0.0) and np.all(recs["mode"] == 0)
    assert loop.fault == Fault.ESTOP
    send(loop, {"op": "clear_fault"})
    assert loop.fault == 0


class _DyingEncoder(SimBackend):
    """A simulator whose link encoder starts reading NaN after ``n`` samples."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def _read(self):
        fb = super()._read()
        self.n -= 1
        if self.n < 0:
            fb.q_rad = math.nan
        return fb


def test_non_finite_reading_latches_sensor_fault():
    """test that a NaN encoder reading latches SENSOR_NONFINITE and stops safely"""
    seg = StateSegment.create(test_segment_name("unit"))
    b = _DyingEncoder(300)
    b.open()
    try:
        lp = ControlLoop(b, seg)
        send(lp, {"op": "preset", "name": "fig4b", "settings": {}})
        run(lp, 400)
        assert lp.fault & Fault.SENSOR_NONFINITE
        assert b.state == BackendState.SAFE_STOPPED
    finally:
        b.close()
        seg.close(unlink=True)


def test_switching_modes_is_bumpless(loop):
    """test that idle → position starts the reference where the link is, without a torque jump"""
    send(loop, {"op": "sim", "action": "reset", "q0_rad": 0.3})
    run(loop, 400)  # the weight pulls the link; it is somewhere below 0.3
    q_now = loop.seg.latest()["q_true_rad"]
    send(loop, {"ops": [{"op": "reference", "kind": "position", "reference": {"type": "constant", "value": 0.0}},
                        {"op": "mode", "mode": "position"}]})
    run(loop, 40)
    recs = loop.seg.window(40)
    assert recs["q_des_rad"][0] == pytest.approx(q_now, abs=0.01)
    assert np.max(np.abs(recs["tau_m_applied_Nm"])) < 2.0


def test_sim_backend_runs_at_other_tick_rates():
    """test that the simulator backend in the loop at 1 kHz reproduces simulate() at 1 kHz"""
    seg = StateSegment.create(test_segment_name("unit"), tick_rate_hz=1000.0)
    b = SimBackend(tick_rate_hz=1000.0)
    b.open()
    try:
        lp = ControlLoop(b, seg, tick_rate_hz=1000.0)
        send(lp, {"op": "preset", "name": "fig4b", "settings": {"duration_s": 3}})
        run(lp, 2999)
        got = metrics_from_records(lp.seg.window(3000), PRESETS["fig4b"])
        scn = PRESETS["fig4b"]
        from control_core.scenario import apply_settings
        want = simulate(apply_settings(scn, {"tick_rate_hz": 1000}), duration_s=3.0).metrics()
        assert got["rms_error"] == pytest.approx(want["rms_error"], rel=1e-9)
    finally:
        b.close()
        seg.close(unlink=True)


def test_entering_a_mode_outside_the_position_limits_is_refused(loop):
    """test that position or force control is refused (nothing latched) while the link is beyond the limits"""
    send(loop, {"op": "safety", "set": {"q_min_rad": 0.5, "q_max_rad": 2.0}})
    run(loop, 10)  # the link rests at 0 rad, below q_min
    status, msg = send(loop, {"op": "mode", "mode": "position"})
    assert status == ACK_REFUSED and "outside the position limits" in msg
    assert loop.fault == 0 and loop.stack.mode == "idle"
    send(loop, {"op": "sim", "action": "reset", "q0_rad": 1.0})
    run(loop, 3)
    status, msg = send(loop, {"op": "mode", "mode": "position"})
    assert status == ACK_OK, msg


def test_sim_reset_gives_no_false_velocity_and_a_following_switch_holds_the_link(loop):
    """test that after a simulator reset the velocity estimates stay at rest (the angles jump
    between two ticks, the actuator does not move) and position control engaged right after
    holds the link where it was put"""
    run(loop, 2000)  # idle: the link swings down under its weight
    assert loop.seg.latest()["q_rad"] < -0.1
    status, msg = send(loop, {"op": "sim", "action": "reset", "q0_rad": 0.4})
    assert status == ACK_OK, msg
    run(loop, 10)
    recs = loop.seg.window(10)
    assert np.all(np.abs(recs["q_dot_rad_s"]) < 0.5), recs["q_dot_rad_s"]
    assert np.all(np.abs(recs["theta_dot_rad_s"]) < 0.5), recs["theta_dot_rad_s"]
    ref = {"type": "constant", "value": 0.4}
    for payload in ({"op": "reference", "kind": "position", "reference": ref}, {"op": "mode", "mode": "position"}):
        status, msg = send(loop, payload)
        assert status == ACK_OK, msg
    run(loop, 2000)
    recs = loop.seg.window(2000)
    assert loop.fault == 0
    assert np.max(np.abs(recs["q_rad"] - 0.4)) < 0.05, (recs["q_rad"].min(), recs["q_rad"].max())
