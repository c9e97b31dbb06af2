"""Identification on the real ControlLoop, ticked by hand faster than real time: accuracy
against the simulator's true plant (simulator and emulated CAN), the identified model as the
controllers' nominal in the paper's experiments, the e-stop, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from control_core.params import PlantParams
from control_core.scenario import apply_settings, get_preset, simulate
from server.analysis.identification import analyze_records
from server.testing.identification import run_identification
from server.testing.kept_state import emulated_can_backend
from tests.image_checks import check_figure
from tests.loop_helpers import loop_over, send

TRUE = PlantParams()  #: the simulator's default plant (with the weight)


def _check_accuracy(res: dict) -> None:
    fit = res["fit"]
    p = fit["params"]
    assert p["k"] == pytest.approx(TRUE.k, rel=0.01), p
    assert p["J_m"] == pytest.approx(TRUE.J_m, rel=0.03), p
    assert p["J_l"] == pytest.approx(TRUE.J_l_total, rel=0.03), p
    from control_core.identification import TwoMassModel

    true_res = TwoMassModel(TRUE.J_m, TRUE.J_l_total, TRUE.k).resonance_hz
    assert fit["resonance_hz"] == pytest.approx(true_res, rel=0.02)


@pytest.fixture(scope="module")
def sim_identification():
    """The default identification on the simulator, from 0.3 rad away (through the approach)."""
    run = run_identification({}, q_start_rad=0.3)
    assert run.fault == 0, run.fault_reason
    return run, analyze_records(run.records, run.config, 2000.0)


@pytest.mark.slow
def test_default_identification_recovers_the_true_plant_on_the_simulator(sim_identification):
    """test that a ≤ 30 s default experiment on the live loop recovers the true k within 1 %, J_m and
    J_l (with the weight) within 3 %, the resonance within 2 %, with coherence ≥ 0.9 over 2–150 Hz
    (motor and spring responses), the motor Coulomb friction, and a validation VAF above 95 %"""
    run, res = sim_identification
    assert run.config["scenario"]["duration_s"] <= 30.0
    _check_accuracy(res)
    for name in ("theta", "tau_s"):
        d = res["frfs"][name]
        f, coh = np.asarray(d["f_hz"]), np.asarray(d["coherence"])
        assert np.all(coh[(f >= 2) & (f <= 150)] >= 0.9), (name, coh[(f >= 2) & (f <= 150)].min())
    assert res["fit"]["coulomb"]["coulomb_m_Nm"] == pytest.approx(TRUE.coulomb_m_Nm, rel=0.15)
    assert min(res["fit"]["vaf"].values()) > 95.0
    assert res["n_averages"] >= 10


@pytest.mark.slow
def test_identified_nominal_removes_fig6a_force_error_and_keeps_fig4b_tracking(sim_identification):
    """test that with the identified model as nominal fig6a's true force error RMS falls to
    ≤ 0.03 N·m (from 0.117) and fig4b's tracking errors are no worse than with the paper's nominal"""
    p = sim_identification[1]["fit"]["params"]
    nominal = {f"controller.nominal.{k}": float(p[k]) for k in ("J_m", "J_l", "k")}
    force = simulate(apply_settings(get_preset("fig6a"), nominal)).metrics()
    assert force["rms_error"] <= 0.03, force
    paper = simulate(get_preset("fig4b")).metrics()
    ours = simulate(apply_settings(get_preset("fig4b"), nominal)).metrics()
    for k in ("rms_error", "rms_error_window", "rms_error_quiet"):
        assert ours[k] <= paper[k] * 1.02, (k, ours[k], paper[k])


@pytest.mark.slow
def test_identification_over_emulated_can_recovers_the_true_plant():
    """test that the same accuracy holds over the emulated CAN device (a 16 s chirp: the emulated
    bus costs ~0.7 s of wall time per second of loop time)"""
    spec = {"excitation": {"duration_s": 16.0}, "validation_s": 3.0}
    run = run_identification(spec, backend=emulated_can_backend, q_start_rad=0.1)
    assert run.fault == 0, run.fault_reason
    _check_accuracy(analyze_records(run.records, run.config, 2000.0))


def test_estop_during_identification_zeroes_the_torque_in_that_tick():
    """test that an e-stop sent during the excitation latches and leaves zero torque from the very
    tick that read it, and the identification is over"""
    sent = {}

    def estop(lp, i):
        if i == 1500:
            sent["v"] = lp.seg.send_command({"op": "estop"})

    spec = {"excitation": {"duration_s": 4.0, "f0_hz": 2.0, "amplitude": 1.0}, "validation_s": 0.0}
    run = run_identification(spec, q_start_rad=0.0, during=estop)
    recs = run.records
    seq0 = run.config["seq0"]
    exp = recs[recs["seq"] >= seq0]
    first = np.nonzero(exp["fault"])[0][0]
    assert first == 1501  # `during(i)` runs before the tick that writes record seq0 + 1 + i
    assert np.all(exp["tau_m_applied_Nm"][first:] == 0.0)
    assert np.any(np.abs(exp["tau_m_applied_Nm"][:first]) > 0.1)  # the excitation was running
    assert run.status["preset"] is None or run.status["mode"] == "idle"


def test_identify_refuses_bad_specs_with_nothing_started():
    """test that the loop refuses an excitation beyond the torque limit, f1 above Nyquist and a
    negative band, naming the field, and nothing starts (NaN cannot reach the loop: the command
    block is strict JSON; the API refuses it, tests/server/api/test_identify_api.py)"""
    from server.testing.kept_state import sim_backend

    with loop_over(sim_backend()) as lp:
        for spec, field in (({"excitation": {"amplitude": 9.0}}, "spec.excitation.amplitude"),
                            ({"excitation": {"f1_hz": 1500.0}}, "spec.excitation.f1_hz"),
                            ({"excitation": {"f0_hz": -2.0}}, "spec.excitation.f0_hz")):
            status, msg = send(lp, {"op": "identify", "spec": spec})
            assert status != 0 and field in msg, (status, msg)
            assert lp.preset is None and lp._injection is None


def test_nominal_op_swaps_the_stack_off_the_tick_and_keeps_the_mode():
    """test that a `nominal` op gives the controllers the new model (status config), keeps the
    running mode, and refuses a bad field"""
    from server.testing.kept_state import sim_backend

    with loop_over(sim_backend()) as lp:
        assert send(lp, {"op": "mode", "mode": "position"})[0] == 0
        for _ in range(3000):
            lp.tick()
        old = lp.stack
        status, msg = send(lp, {"op": "nominal", "set": {"J_m": 1.1e-3, "J_l": 2.1e-3, "k": 53.0}})
        assert status == 0, msg
        assert lp.stack is not old and lp.stack.mode == "position"
        assert lp.status()["config"]["nominal.k"] == 53.0
        for _ in range(200):
            lp.tick()
        assert lp.fault == 0 and abs(lp.last_q_rad) < 0.05
        status, msg = send(lp, {"op": "nominal", "set": {"inertia": 1.0}})
        assert status != 0 and "inertia" in msg


#: short reference-point experiments (4 s chirps from 2 Hz, 1.5 s of validation)
POSITION = {"injection": "position", "validation_s": 1.5,
            "excitation": {"duration_s": 4.0, "f0_hz": 2.0, "f1_hz": 20.0, "amplitude": 0.02}}
FORCE = {"injection": "force", "validation_s": 1.5,
         "excitation": {"duration_s": 4.0, "f0_hz": 2.0, "f1_hz": 100.0, "amplitude": 0.3}}
WALL = {"op": "sim", "action": "environment", "environment": {"type": "wall", "q_wall_rad": 0.05}}


def _closed_loop(res: dict, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = res["frfs"][name]
    return np.asarray(d["f_hz"]), np.asarray(d["mag_db"]), np.asarray(d["coherence"])


@pytest.mark.slow  # (4–5 s of identification)
def test_position_reference_identification_gives_the_closed_loop_and_no_fit_below_the_resonance(tmp_path):
    """test that a position-reference chirp (0.02 rad, 2–20 Hz) on the live loop plays its
    reference (q_des = hold + r: it used to stay at the hold), gives the closed loop q_des → q
    (0 dB at the low end, coherence ≥ 0.9) with its −3 dB bandwidth, and — the band below the
    anti-resonance — no fit (None, with the reason) instead of an error; the text and the Bode
    figure show the closed loop"""
    from control_core.identification import IdentificationSpec, plan
    from server.analysis.identification import plot_identification
    from server.api.identification import _finite, _summary
    from server.cli.identify import _fit_text

    run = run_identification(POSITION)
    assert run.fault == 0, run.fault_reason
    p = plan(IdentificationSpec.from_dict(POSITION), 2000.0)
    exp = run.records[(run.records["seq"] >= run.config["seq0"]) & (run.records["seq"] < run.config["seq0"] + p.n)]
    assert np.allclose(exp["q_des_rad"], p.spec.hold_rad + p.r, atol=1e-3)
    assert np.ptp(exp["q_rad"]) > 0.03  # the link followed
    res = _finite(analyze_records(run.records, run.config, 2000.0))
    f, mag, coh = _closed_loop(res, "position")
    assert np.all(coh >= 0.9), coh.min()
    assert abs(mag[0]) < 1.0
    assert 5.0 < res["bandwidths_hz"]["position"] < 20.0
    assert res["fit"] is None and "anti-resonance" in res["fit_reason"]
    text = _fit_text({"name": "position", "result": _summary(res)})
    assert "no two-mass fit" in text and "position loop" in text
    png = plot_identification(res, tmp_path / "bode.png")
    # magnitude, phase, coherence: the three plant responses and the closed loop (C3) drawn across
    check_figure(png, panels=[["C0", "C1", "C2", "C3"], ["C1", "C2", "C3"], ["C2", "C3"]])


def test_force_reference_identification_against_a_wall_gives_the_closed_loop_without_a_free_link_fit():
    """test that a force-reference chirp (0.3 N·m about 1 N·m, 2–100 Hz) against a simulated wall
    runs to the end, gives the closed loop τ_s,des → τ_s (0 dB at the low end, coherence ≥ 0.9)
    with its −3 dB bandwidth, and no fit (the link presses on the wall: the free two-mass model
    does not describe it), saying so"""
    run = run_identification(FORCE, before=[WALL])
    assert run.fault == 0 and run.config.get("seq0") is not None, (run.fault_reason, run.status.get("approach"))
    res = analyze_records(run.records, run.config, 2000.0)
    f, mag, coh = _closed_loop(res, "force")
    assert np.all(coh >= 0.9), coh.min()
    assert abs(mag[0]) < 1.0
    assert 10.0 < res["bandwidths_hz"]["force"] < 60.0
    assert res["fit"] is None and "environment" in res["fit_reason"]


def test_position_reference_identification_over_the_resonance_reports_the_fit_with_its_vaf():
    """test that a position-reference chirp reaching past the resonance (5 mrad, 2–60 Hz) gives a
    fit and the variance it accounts for on the validation run (θ and q, the fitted plant under
    the same controllers) — a VAF wherever there is a fit, not only at the torque point"""
    spec = {**POSITION, "excitation": {**POSITION["excitation"], "f1_hz": 60.0, "amplitude": 0.005}}
    run = run_identification(spec)
    assert run.fault == 0, run.fault_reason
    res = analyze_records(run.records, run.config, 2000.0)
    fit = res["fit"]
    assert fit is not None, res["fit_reason"]
    assert set(fit["vaf"]) == {"theta", "q"} and all(0 < v <= 100 for v in fit["vaf"].values()), fit["vaf"]
    assert "controllers" in fit["vaf_method"]
    assert "model_mag_db" in res["frfs"]["theta"] and res["bandwidths_hz"]["position"] > 5.0
