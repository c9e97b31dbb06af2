"""The control loop's own safety paths, through the real :class:`ControlLoop` ticked by hand
(faster than real time; the simulator advances one tick per read) and once paced in real
time by :meth:`ControlLoop.run`.

The failures are made on purpose by backends and a controller that are the real ones with
one hook overridden: a simulator whose read or write times out, raises or reads NaN at a
chosen tick, the emulated CAN device losing a burst of answers, a controller stack whose
position law raises or returns NaN.  For each: the fault bit latches, ``tau_m_applied_Nm``
is 0 in the ring from the record of the faulting tick on, and the backend is in its safe
state (nothing written after the fault, zero torque at the driver).

One read per tick: read ``i`` of a freshly opened backend is tick ``i``, whose record has
``seq == i`` in a fresh segment.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Container
from typing import Any

import numpy as np
import pytest

from control_core.controllers import ControlStack
from control_core.params import ControllerConfig
from control_core.scenario import PRESETS, _schedule_value, simulate
from hardware import BackendIOError, BackendState, Feedback
from hardware.sim import SimBackend
from server.analysis.records import metrics_from_records
from server.loop.control import ACK_REFUSED, MAX_FEEDBACK_GAP_S, ControlLoop, Fault
from server.protocol.layout import ACK_OK
from server.testing.waiting import wait_until
from tests.loop_helpers import loop_over, run, send

SINE = {"type": "sine", "amplitude": 0.1, "frequency_hz": 1.0}
NEVER: tuple[int, ...] = ()


def from_tick(k: int, n: int | None = None) -> range:
    """Tick numbers ``k, k+1, ...`` (``n`` of them; for ever when ``n`` is None)."""
    return range(k, k + n if n is not None else 2**62)


class FailingSim(SimBackend):
    """The simulator backend, failing on purpose at chosen ticks.

    ``read_fails`` / ``write_fails``: ticks whose ``read()`` / ``write()`` hook raises
    ``read_error()`` / ``write_error()`` (the base class classifies it: ``TimeoutError`` is a
    timeout, ``OSError`` an I/O error, anything else a bug); ``nan_reads``: ticks whose link
    encoder reads NaN.  Every torque that reaches the simulated driver is logged in
    ``written`` as ``(tick, N·m)``.
    """

    def __init__(self, *, read_fails: Container[int] = NEVER,
                 read_error: Callable[[], BaseException] = lambda: OSError("bus off"),
                 write_fails: Container[int] = NEVER,
                 write_error: Callable[[], BaseException] = lambda: OSError("bus off"),
                 nan_reads: Container[int] = NEVER, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.read_fails, self.read_error = read_fails, read_error
        self.write_fails, self.write_error = write_fails, write_error
        self.nan_reads = nan_reads
        self.reads = 0
        self.written: list[tuple[int, float]] = []

    def _read(self) -> Feedback:
        tick = self.reads
        self.reads += 1
        if tick in self.read_fails:
            raise self.read_error()
        fb = super()._read()
        if tick in self.nan_reads:
            fb.q_rad = math.nan
        return fb

    def _write(self, tau_m_Nm: float) -> None:
        tick = self.reads - 1  # the loop writes after the tick's read
        if tick in self.write_fails:
            raise self.write_error()
        super()._write(tau_m_Nm)
        self.written.append((tick, tau_m_Nm))


class FaultyStack(ControlStack):
    """The real controller stack whose position law fails on purpose once ``failure`` is
    set: ``"raise"`` (a bug deep in the controller) or ``"nan"`` (a non-finite command, which
    the stack's own clamp turns into 0 N·m while reporting ``tau_cmd_Nm`` = NaN)."""

    failure: str | None = None

    def _position(self, *args: Any) -> float:
        if self.failure == "raise":
            raise ZeroDivisionError("float division by zero")
        if self.failure == "nan":
            return math.nan
        return super()._position(*args)


def start_tracking(lp: ControlLoop, ticks: int = 400) -> None:
    """Position control of a 0.1 rad sine, run for ``ticks``; torque is being applied."""
    status, msg = send(lp, {"ops": [{"op": "reference", "kind": "position", "reference": SINE},
                                    {"op": "mode", "mode": "position"}]})
    assert status == ACK_OK, msg
    run(lp, ticks)
    recent = lp.seg.window(50)
    assert lp.fault == 0 and np.all(recent["mode"] == 1) and np.any(recent["tau_m_applied_Nm"] != 0.0)


def all_records(lp: ControlLoop) -> np.ndarray:
    recs = lp.seg.window(lp.seg.write_count)
    assert recs.size == lp.ticks and recs["seq"][0] == 0
    return recs


def assert_latched_at(lp: ControlLoop, k: int, bit: Fault) -> np.ndarray:
    """Fault ``bit`` latched at tick ``k``: no fault before, torque applied up to it, and
    from record ``k`` on the bit set, zero applied torque, idle; the loop, the header and
    the published status agree.  Returns every record."""
    recs = all_records(lp)
    before, after = recs[:k], recs[k:]
    assert after.size >= 2, "run a few ticks past the fault"
    assert np.all(before["fault"] == 0), f"a fault latched before tick {k}: {np.flatnonzero(before['fault'])[:5]}"
    assert before["tau_m_applied_Nm"][-1] != 0.0, "torque was applied up to the fault"
    assert np.all(after["fault"] & int(bit)), f"{bit.name} not set from record {k} on"
    assert np.all(after["tau_m_applied_Nm"] == 0.0), \
        f"torque applied after the fault: {after['tau_m_applied_Nm'][after['tau_m_applied_Nm'] != 0][:5]}"
    assert np.all(after["mode"] == 0)
    assert lp.fault & bit and lp.seg.fault & int(bit) and lp.stack.mode == "idle"
    st = lp.seg.read_status()
    assert bit.name in st["fault_names"] and st["fault_reason"] == lp.last_fault_reason != ""
    assert st["backend_state"] == lp.backend.state.value
    return recs


def assert_sim_safe(b: FailingSim, k: int) -> None:
    """The simulated driver applies zero torque, the backend refuses commands, and nothing
    was written from tick ``k`` on."""
    assert b.state in (BackendState.SAFE_STOPPED, BackendState.FAULTED)
    assert b.applied_torque_Nm == 0.0
    late = [(t, tau) for t, tau in b.written if t >= k]
    assert late == [], f"written after the fault: {late[:5]}"


# -- feedback missing ------------------------------------------------------------------


def test_one_missed_read_holds_the_last_torque_for_that_tick() -> None:
    """test that a read timing out once holds the previous tick's torque (written to the driver),
    counts the miss, and latches nothing"""
    b = FailingSim(read_error=lambda: TimeoutError("no feedback frame"))
    with loop_over(b) as lp:
        start_tracking(lp)
        k = lp.ticks
        b.read_fails = from_tick(k, 1)
        run(lp, 20)
        recs = all_records(lp)
        held = recs["tau_m_applied_Nm"][k - 1]
        assert held != 0.0
        assert recs["tau_m_applied_Nm"][k] == held and recs["tau_m_Nm"][k] == held
        assert (k, held) in b.written  # the hold reached the driver (its watchdog stays fed)
        assert np.all(recs["fault"] == 0) and np.all(recs["mode"][k:] == 1)
        assert recs["tau_m_applied_Nm"][k + 1] != held  # control resumes with fresh feedback
        assert lp.fault == 0 and lp.missed_feedback == 1 and b.state is BackendState.ACTIVE
        lp.publish_status()
        assert lp.seg.read_status()["missed_feedback"] == 1


def test_feedback_missing_too_long_latches_backend_timeout() -> None:
    """test that read timeouts in a row hold the torque up to max_missed_feedback ticks, then latch
    BACKEND_TIMEOUT with zero torque"""
    b = FailingSim(read_error=lambda: TimeoutError("no feedback frame"))
    with loop_over(b) as lp:
        n = lp.max_missed_feedback
        assert n == round(MAX_FEEDBACK_GAP_S * lp.tick_rate_hz) == 40  # 20 ms at 2 kHz
        start_tracking(lp)
        k = lp.ticks
        b.read_fails = from_tick(k)  # feedback never comes back
        run(lp, n + 30)
        recs = assert_latched_at(lp, k + n - 1, Fault.BACKEND_TIMEOUT)
        held = recs["tau_m_applied_Nm"][k - 1]
        assert np.all(recs["tau_m_applied_Nm"][k:k + n - 1] == held)  # held while waiting
        assert lp.fault == Fault.BACKEND_TIMEOUT and f"{n} ticks in a row" in lp.last_fault_reason
        assert lp.missed_feedback == n + 30
        assert_sim_safe(b, k + n - 1)
        # clearing while the feedback is still missing latches again at once
        send(lp, {"op": "clear_fault"})
        assert lp.fault == Fault.BACKEND_TIMEOUT
        # once it is back, clear_fault re-arms the backend and control works again
        b.read_fails = NEVER
        assert send(lp, {"op": "clear_fault"})[0] == ACK_OK
        assert lp.fault == 0 and b.state is BackendState.ACTIVE
        start_tracking(lp)


@pytest.mark.slow
def test_a_burst_of_lost_can_answers_latches_backend_io_and_disables_the_device() -> None:
    """test that over the emulated CAN device the loop holds the torque through lost answers, and
    max_missed in a row latch BACKEND_IO with the device disabled at zero torque"""
    from hardware.can_backend import EmulatedCanBackend
    from hardware.can_protocol import DeviceState

    max_missed = 3
    # generous deadlines: only the dropped answers may go missing on a loaded machine
    b = EmulatedCanBackend(feedback_timeout_s=0.5, watchdog_timeout_s=5.0, emulate_timing=False,
                           max_missed=max_missed)
    with loop_over(b) as lp:
        start_tracking(lp)
        assert b.device.state is DeviceState.ENABLED and b.device.applied_torque_Nm != 0.0
        # the answer to the command in flight is on its way: the next tick reads it, and the
        # answers to the commands from that tick on are lost
        wait_until(lambda: b.device.stats.feedback_sent == b.stats.commands_sent, timeout_s=10,
                   what="the device answered every command", describe=lambda: (b.device.stats, b.stats))
        b.device.drop_feedback(max_missed)
        run(lp, 1)
        k = lp.ticks  # the first tick whose answer is missing
        run(lp, max_missed + 5)
        recs = assert_latched_at(lp, k + max_missed - 1, Fault.BACKEND_IO)
        held = recs["tau_m_applied_Nm"][k - 1]
        assert np.all(recs["tau_m_applied_Nm"][k:k + max_missed - 1] == held)
        assert "missing in a row" in lp.last_fault_reason
        assert lp.missed_feedback == max_missed - 1 and b.stats.missed == max_missed
        assert b.state is BackendState.FAULTED
        wait_until(lambda: b.device.state is DeviceState.DISABLED and b.device.applied_torque_Nm == 0.0,
                   timeout_s=10, what="device disabled at zero torque",
                   describe=lambda: (b.device.state, b.device.applied_torque_Nm))
        # the device answers again: clear_fault re-arms it and the loop controls again
        assert send(lp, {"op": "clear_fault"})[0] == ACK_OK
        assert lp.fault == 0 and b.state is BackendState.ACTIVE
        start_tracking(lp)
        assert b.device.state is DeviceState.ENABLED


# -- read and write errors ---------------------------------------------------------------


@pytest.mark.parametrize("error", [lambda: OSError("bus off"), lambda: BackendIOError("bus off"),
                                   lambda: RuntimeError("bus off: bug in the driver")],
                         ids=["OSError", "BackendIOError", "bug"])
def test_read_error_latches_backend_io_and_safe_stops(error: Callable[[], BaseException]) -> None:
    """test that a read raising (I/O error or a bug in the backend) latches BACKEND_IO at that tick,
    faults the backend at zero torque, and the loop goes on"""
    b = FailingSim(read_error=error)
    with loop_over(b) as lp:
        start_tracking(lp)
        k = lp.ticks
        b.read_fails = from_tick(k, 1)
        run(lp, 50)  # the loop survives the exception and keeps ticking
        assert_latched_at(lp, k, Fault.BACKEND_IO)
        assert lp.fault == Fault.BACKEND_IO and "bus off" in lp.last_fault_reason
        assert b.state is BackendState.FAULTED and "bus off" in b.fault_reason
        assert_sim_safe(b, k)
        status, msg = send(lp, {"op": "mode", "mode": "position"})
        assert status == ACK_REFUSED and "BACKEND_IO" in msg
        assert send(lp, {"op": "clear_fault"})[0] == ACK_OK
        assert lp.fault == 0 and b.state is BackendState.ACTIVE
        start_tracking(lp)


def test_a_read_failing_for_ever_stays_latched_and_safe() -> None:
    """test that a backend whose every read fails stays latched at zero torque, and clear_fault latches again"""
    b = FailingSim()
    with loop_over(b) as lp:
        start_tracking(lp)
        k = lp.ticks
        b.read_fails = from_tick(k)
        run(lp, 200)
        assert_latched_at(lp, k, Fault.BACKEND_IO)
        send(lp, {"op": "clear_fault"})
        run(lp, 5)
        assert lp.fault == Fault.BACKEND_IO and b.state is BackendState.FAULTED
        assert_sim_safe(b, k)


@pytest.mark.parametrize("error", [lambda: OSError("bus off"), lambda: RuntimeError("bug in the driver")],
                         ids=["OSError", "bug"])
def test_write_error_latches_backend_io_with_zero_torque(error: Callable[[], BaseException]) -> None:
    """test that a write raising latches BACKEND_IO at that tick, records zero applied torque and
    leaves the driver at zero"""
    b = FailingSim(write_error=error)
    with loop_over(b) as lp:
        start_tracking(lp)
        k = lp.ticks
        b.write_fails = from_tick(k, 1)
        run(lp, 50)
        recs = assert_latched_at(lp, k, Fault.BACKEND_IO)
        assert recs["tau_m_Nm"][k] != 0.0  # the controller asked for torque; none was applied
        assert "backend write" in lp.last_fault_reason
        assert b.state is BackendState.FAULTED
        assert_sim_safe(b, k)


def test_write_error_while_holding_the_torque_latches_backend_io() -> None:
    """test that when the hold write of a tick without feedback fails, BACKEND_IO latches at that
    tick with zero torque"""
    b = FailingSim(read_error=lambda: TimeoutError("no feedback frame"))
    with loop_over(b) as lp:
        start_tracking(lp)
        k = lp.ticks
        b.read_fails = from_tick(k, 1)
        b.write_fails = from_tick(k, 1)
        run(lp, 20)
        assert_latched_at(lp, k, Fault.BACKEND_IO)
        assert_sim_safe(b, k)


# -- non-finite values and controller bugs ------------------------------------------------


@pytest.mark.parametrize("which", ["q_rad", "theta_rad"])
def test_non_finite_encoder_reading_latches_sensor_nonfinite(which: str) -> None:
    """test that a NaN encoder reading latches SENSOR_NONFINITE at that tick with zero torque"""

    class NanEncoder(FailingSim):
        def _read(self) -> Feedback:
            tick = self.reads
            fb = super()._read()
            if tick in self.nan_reads:
                setattr(fb, which, math.nan)
            return fb

    b = NanEncoder()
    with loop_over(b) as lp:
        start_tracking(lp)
        k = lp.ticks
        b.nan_reads = from_tick(k, 1)
        run(lp, 20)
        assert_latched_at(lp, k, Fault.SENSOR_NONFINITE)
        assert lp.fault == Fault.SENSOR_NONFINITE and b.state is BackendState.SAFE_STOPPED
        assert_sim_safe(b, k)


@pytest.mark.parametrize("failure, bit", [("raise", Fault.CONTROLLER_ERROR), ("nan", Fault.TORQUE_NONFINITE)],
                         ids=["raise", "nan"])
def test_controller_failure_latches_at_that_tick(failure: str, bit: Fault) -> None:
    """test that a controller raising latches CONTROLLER_ERROR, and a non-finite torque command
    TORQUE_NONFINITE, with zero torque from that tick"""
    b = FailingSim()
    with loop_over(b) as lp:
        stack = FaultyStack(ControllerConfig())
        lp.stack = stack  # before any command: reference and mode go to this stack
        start_tracking(lp)
        k = lp.ticks
        stack.failure = failure
        run(lp, 20)
        recs = assert_latched_at(lp, k, bit)
        assert lp.fault == bit and b.state is BackendState.SAFE_STOPPED
        if failure == "raise":
            assert "ZeroDivisionError" in lp.last_fault_reason
        else:
            assert math.isnan(recs["tau_m_Nm"][k])
        assert_sim_safe(b, k)
        # fixed: clearing the fault gives control back
        stack.failure = None
        assert send(lp, {"op": "clear_fault"})[0] == ACK_OK
        start_tracking(lp)


# -- limits ------------------------------------------------------------------------------


@pytest.mark.parametrize("push", [
    # a reference that starts inside the limits and runs beyond them (one that starts outside
    # is refused by the approach: test_kept_state)
    [{"op": "reference", "kind": "position", "reference": {"type": "sine", "amplitude": 3.5, "frequency_hz": 0.2}}],
    [{"op": "sim", "action": "inject", "disturbance": {"type": "step", "torque_Nm": -9.0, "t0_s": 0.0,
                                                       "t1_s": 30.0}}],
], ids=["reference-beyond-the-limit", "disturbance-beyond-the-motor"])
def test_position_run_pushed_past_the_limit_latches_position_limit(push: list[dict[str, Any]]) -> None:
    """test that a position run driven past q_max (a reference beyond it, or a disturbance stronger
    than the motor) latches POSITION_LIMIT at the first tick outside, with zero torque"""
    b = FailingSim()
    with loop_over(b) as lp:
        start_tracking(lp)
        q_max = lp.safety.q_max_rad
        assert q_max == 3.0
        assert send(lp, {"ops": push})[0] == ACK_OK
        for _ in range(20000):  # 10 s of simulated time at most
            lp.tick()
            if lp.fault:
                break
        assert lp.fault == Fault.POSITION_LIMIT, lp.last_fault_reason
        run(lp, 20)
        recs = all_records(lp)
        k = int(np.argmax(recs["fault"] != 0))
        assert recs["q_rad"][k] > q_max and np.all(recs["q_rad"][:k] <= q_max)
        assert_latched_at(lp, k, Fault.POSITION_LIMIT)
        assert "outside" in lp.last_fault_reason and b.state is BackendState.SAFE_STOPPED
        assert_sim_safe(b, k)
        # re-entering control out there is refused without latching anything new
        assert send(lp, {"op": "clear_fault"})[0] == ACK_OK
        status, msg = send(lp, {"op": "mode", "mode": "position"})
        assert status == ACK_REFUSED and "outside the position limits" in msg and lp.fault == 0


# -- the loop paced in real time -----------------------------------------------------------


def test_real_time_run_latches_a_failing_read_and_keeps_running() -> None:
    """test that ControlLoop.run (real-time pacing, command worker) latches BACKEND_IO at the
    failing tick and keeps ticking at zero torque"""
    k = 600  # 0.3 s in
    b = FailingSim(read_fails=from_tick(k, 1))
    with loop_over(b) as lp:
        v = lp.seg.send_command({"ops": [{"op": "reference", "kind": "position", "reference": SINE},
                                         {"op": "mode", "mode": "position"}]})
        lp.run(duration_s=0.5)
        assert lp.ticks == 1000
        assert lp.seg.wait_applied(v, timeout_s=1.0)[0] == ACK_OK
        recs = assert_latched_at(lp, k, Fault.BACKEND_IO)
        first = int(np.argmax(recs["cmd_version"] >= v))
        assert first < k and np.all(recs["mode"][first:k] == 1)
        assert b.state is BackendState.FAULTED
        assert_sim_safe(b, k)


# -- fig4a's ρ schedule ---------------------------------------------------------------------


@pytest.mark.slow
def test_fig4a_rho_schedule_runs_inside_the_loop() -> None:
    """test that fig4a run by the loop raises rho_scale ×20 over 9–14 s (loop, status and records),
    reproducing `sealab sim fig4a`"""
    scn = PRESETS["fig4a"]
    assert scn.rho_schedule == ((9.0, 1.0), (14.0, 20.0)) and scn.duration_s == 20.0
    n = int(round(scn.duration_s * 2000))
    b = FailingSim()
    with loop_over(b) as lp:
        run(lp, 100)  # the loop has been running for a while: the preset's time starts later
        status, msg = send(lp, {"op": "preset", "name": "fig4a"})
        assert status == ACK_OK, msg
        seq0 = lp.preset["seq0"]
        assert seq0 == 100
        slope = (20.0 - 1.0) / (14.0 - 9.0)  # per s
        lag = slope * 0.1 + 1e-9  # the status follows the schedule at 10 Hz
        for t_check, want in ((8.0, 1.0), (10.0, None), (11.5, None), (13.0, None), (16.0, 20.0)):
            run(lp, seq0 + int(round(t_check * 2000)) - lp.ticks)
            t = lp.t_s - lp.rho_t0
            assert t == pytest.approx(t_check - 0.0005, abs=1e-9)
            expect = _schedule_value(scn.rho_schedule, t)
            if want is not None:
                assert expect == want
            assert lp.stack.rho_scale == expect, t_check
            published = lp.seg.read_status()["rho_scale"]
            assert published == pytest.approx(expect, abs=lag), (t_check, published)
            assert lp.seg.read_status()["preset"]["name"] == "fig4a"
        run(lp, seq0 + n - lp.ticks)
        recs = lp.seg.window(n)
        assert recs["seq"][0] == seq0 and lp.fault == 0
    # the records are those of `sealab sim fig4a`, schedule included
    got = metrics_from_records(recs, scn)
    want = simulate(scn).metrics()
    for key in ("rms_error", "max_error", "rms_error_window", "hf_torque_rms", "torque_tv", "peak_torque"):
        assert got[key] == pytest.approx(want[key], rel=1e-9), key
    # and show the schedule's effect: no tracking at ρ × 1 (the weight wins), tracking at ρ × 20
    t = recs["t_s"] - recs["t_s"][0]
    err = np.abs(recs["q_des_rad"] - recs["q_true_rad"])
    low, high = (t >= 5.0) & (t < 9.0), (t >= 15.0)
    assert np.sqrt(np.mean(err[low] ** 2)) > 0.5
    assert np.sqrt(np.mean(err[high] ** 2)) < 0.02
    tv = np.abs(np.diff(recs["tau_m_applied_Nm"]))
    assert tv[high[1:]].mean() > 3 * tv[low[1:]].mean()
