"""One test per paper experiment, asserting the paper's claim (ERRATA.md's table) on the
simulated SEA.  Thresholds leave room for the seeded disturbance; they fail when a
controller, observer or the plant is broken (e.g. conventional SMC passing, the DOb off)."""

from __future__ import annotations

import numpy as np
import pytest

from control_core.metrics import hf_rms
from control_core.scenario import PRESETS, apply_settings, simulate


def _segment(result, t0, t1):
    t = result.t
    return (t >= t0) & (t < t1)


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.mark.slow
def test_fig4a_conventional_fails_at_low_rho_and_chatters_at_high_rho(preset_result):
    """test that conventional SMC does not track at low ρ, tracks after ρ is raised, and then
    chatters more than the proposed controller"""
    a, b = preset_result("fig4a"), preset_result("fig4b")
    low = _segment(a, 1, 9)
    high = _segment(a, 15, 20)
    assert _rms(a.error()[low]) > 20 * _rms(b.error()[low])  # no tracking at low ρ
    assert _rms(a.error()[high]) < 0.01  # tracks at high ρ ...
    tau_a, tau_b = a.signals["tau_m_Nm"], b.signals["tau_m_Nm"]

    def tv(x):
        return np.sum(np.abs(np.diff(x))) / 5.0

    assert tv(tau_a[high]) > 1.6 * tv(tau_b[high])  # ... with more chattering
    assert hf_rms(tau_a[high], 2000) > 1.25 * hf_rms(tau_b[high], 2000)


def test_fig4b_proposed_tracks_accurately_with_low_chattering(preset_result):
    """test that the proposed DOb + SMC tracks the sine within a few mrad, also under the random
    torque, without saturating"""
    m = preset_result("fig4b").metrics()
    assert m["rms_error"] < 0.006  # < 4 % of the 0.1592 rad amplitude
    assert m["rms_error_quiet"] < 0.003
    assert m["rms_error_window"] < 0.012
    assert m["saturated_fraction"] == 0.0
    assert m["hf_torque_rms"] < 0.4


@pytest.mark.slow
def test_fig4c_step_tracked_and_disturbance_rejected(preset_result):
    """test that the step is reached without overshoot and the random torque moves the link by only a few mrad"""
    r = preset_result("fig4c")
    m = r.metrics()
    settled = _segment(r, 8, 13)
    assert abs(np.mean(r.error()[settled])) < 0.002
    assert m["overshoot"] < 0.05
    assert m["settling_time"] < 3.0
    assert m["rms_error_window"] < 0.012


@pytest.mark.slow
def test_fig5_larger_epsilon_worse_accuracy_similar_chattering(preset_result):
    """test that Quasi-SMC with ε = 0.1 tracks worse than with ε = 0.001 at similar control fluctuation"""
    a, b = preset_result("fig5a").metrics(), preset_result("fig5b").metrics()
    assert a["rms_error"] > 1.3 * b["rms_error"]
    assert a["rms_error_quiet"] > 2.0 * b["rms_error_quiet"]
    assert 0.67 < a["hf_torque_rms"] / b["hf_torque_rms"] < 1.5


@pytest.mark.slow
def test_fig5c_continuous_smc_tracks_better_and_is_noisier(preset_result):
    """test that Continuous-SMC tracks better than both Quasi-SMC runs and has more high-frequency torque"""
    a, b, c = (preset_result(n).metrics() for n in ("fig5a", "fig5b", "fig5c"))
    assert c["rms_error"] < 0.5 * min(a["rms_error"], b["rms_error"])
    assert c["rms_error_window"] < min(a["rms_error_window"], b["rms_error_window"])
    assert c["hf_torque_rms"] > 1.3 * b["hf_torque_rms"]


@pytest.mark.slow
def test_fig6a_force_tracked_accurately_without_chattering(preset_result):
    """test that the spring torque tracks 2 + sin(2πt) N·m against the wall; what remains is the stiffness mismatch"""
    r = preset_result("fig6a")
    m = r.metrics()
    s = r.signals
    sel = _segment(r, 1, 20)
    k_ratio = r.scenario.plant.k / r.scenario.controller.nominal.k
    # eq. (5) uses the nominal k: the true torque is k/k_n of the reference; the rest is control error
    control_error = s["ref"][sel] * k_ratio - s["tau_s_true_Nm"][sel]
    assert _rms(control_error) < 0.03
    assert m["rms_error"] < 0.15
    assert m["hf_torque_rms"] < 0.15
    assert np.all(s["tau_env_Nm"][sel] > 0)  # stays in contact


def test_fig6b_force_regulated_after_contact(preset_result):
    """test that the link reaches the wall and the 5 N·m step is regulated (to the stiffness mismatch)"""
    r = preset_result("fig6b")
    m = r.metrics()
    s = r.signals
    assert np.max(s["q_true_rad"]) >= 0.1  # reached the wall at 0.1 rad
    late = _segment(r, 5, 20)
    k_ratio = r.scenario.plant.k / r.scenario.controller.nominal.k
    assert np.mean(s["tau_s_true_Nm"][late]) == pytest.approx(5.0 * k_ratio, abs=0.05)
    assert m["settling_time"] < 1.0
    assert np.std(s["tau_s_true_Nm"][late]) < 0.05


@pytest.mark.slow
def test_fig6c_link_moves_freely_with_small_spring_torque(preset_result):
    """test that under zero-force control the human moves the link by tenths of a rad while the
    spring torque stays small"""
    r = preset_result("fig6c")
    s = r.signals
    sel = _segment(r, 1, 20)
    assert np.ptp(s["q_true_rad"][sel]) > 0.5
    assert _rms(s["tau_s_true_Nm"][sel]) < 0.05
    # the human's own torque stays small too: the link offers little resistance
    assert _rms(s["tau_env_Nm"][sel]) < 0.1


def test_unfiltered_link_differences_make_fig4b_saturate_default_filter_does_not(preset_result):
    """test that raw differences of the 1024-PPR link encoder saturate the controller, the default filter not"""
    raw = simulate(apply_settings(PRESETS["fig4b"], {"link_filter_sections": 0}), duration_s=4.0).metrics()
    assert raw["saturated_fraction"] > 0.1
    assert preset_result("fig4b").metrics()["saturated_fraction"] == 0.0


def test_every_preset_has_a_test():
    """test that the preset list is the paper's nine experiments"""
    assert sorted(PRESETS) == sorted(["fig4a", "fig4b", "fig4c", "fig5a", "fig5b", "fig5c", "fig6a", "fig6b", "fig6c"])
