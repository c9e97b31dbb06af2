"""Identification math: excitation signals, the model's responses, FRF estimates, the fit,
the preview (pure, fast: the closed loop is computed in the frequency domain)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_core.identification import (
    ExcitationError,
    ExcitationSpec,
    HoldGains,
    IdentificationSpec,
    TwoMassModel,
    analyze,
    bandwidth_3db,
    excitation,
    h1,
    plan,
    preview,
)
from control_core.identification.experiment import _hold_closed_loop
from control_core.params import NominalModel

FS = 2000.0
TRUE = TwoMassModel(J_m=1.1e-3, J_l=2.135e-3, k=53.2, b_m=8e-3, b_l=2e-3, b_s=1e-2)


def test_each_excitation_fills_its_band_starts_and_ends_at_zero_and_keeps_its_peak():
    """test that chirp, PRBS, multisine and stepped sine put their power inside [f0, f1], fade in
    and out to zero, and never exceed the amplitude"""
    from scipy import signal  # (here: scipy.signal costs every worker a second at collection)

    for kind in ("chirp", "prbs", "multisine", "stepped_sine"):
        spec = ExcitationSpec(kind=kind, amplitude=0.4, f0_hz=5.0, f1_hz=100.0, duration_s=4.0)
        x = excitation(spec, FS)
        assert x.size == 8000 and np.max(np.abs(x)) <= 0.4 + 1e-12, kind
        assert abs(x[0]) < 1e-9 and abs(x[-1]) < 1e-3, kind
        f, pxx = signal.welch(x, FS, nperseg=1024)
        inside = pxx[(f >= 4.0) & (f <= 120.0)].sum() / pxx.sum()
        assert inside > {"prbs": 0.7, "stepped_sine": 0.93}.get(kind, 0.97), (kind, inside)


def test_schroeder_multisine_has_a_low_crest_factor():
    """test that the multisine's Schroeder phases keep its crest factor near that of a sine"""
    x = excitation(ExcitationSpec(kind="multisine", f0_hz=2.0, f1_hz=200.0, duration_s=8.0, fade_s=0.0), FS)
    crest = np.max(np.abs(x)) / np.sqrt(np.mean(x**2))
    assert crest < 2.2, crest


@pytest.mark.parametrize("fields, bad", [
    ({"f0_hz": -1.0}, "f0_hz"), ({"f1_hz": 0.5}, "f1_hz"), ({"amplitude": math.nan}, "amplitude"),
    ({"kind": "noise"}, "kind"), ({"duration_s": 0.5}, "duration_s"), ({"bogus": 1}, "bogus"),
])
def test_bad_excitation_settings_name_their_field(fields, bad):
    """test that a bad setting raises ExcitationError naming it"""
    with pytest.raises(ExcitationError) as err:
        ExcitationSpec.from_dict(fields)
    assert err.value.field == bad


def test_a_band_above_nyquist_is_refused_at_f1():
    """test that f1 at or above half the tick rate is refused before anything is built"""
    with pytest.raises(ExcitationError) as err:
        plan(IdentificationSpec(excitation=ExcitationSpec(f1_hz=1000.0)), FS)
    assert err.value.field == "excitation.f1_hz"


def test_prbs_is_refused_at_a_reference_point():
    """test that a PRBS (no derivatives) may not drive the controllers' reference"""
    with pytest.raises(ExcitationError) as err:
        IdentificationSpec(injection="position", excitation=ExcitationSpec(kind="prbs"))
    assert err.value.field == "excitation.kind"


def test_sampled_model_response_matches_the_exact_discretisation():
    """test that the ZOH factor of TwoMassModel.frf matches C(zI − A_d)⁻¹B_d within 0.1 % to 200 Hz,
    and that the undamped resonance formulas are where the response peaks and dips"""
    f = np.linspace(1, 200, 400)
    approx, exact = TRUE.frf(f, 1 / FS), TRUE.frf_exact(f, 1 / FS)
    for name in ("theta", "q"):
        assert np.max(np.abs(approx[name] / exact[name] - 1)) < 1e-3, name
    lightly = TwoMassModel(TRUE.J_m, TRUE.J_l, TRUE.k, 0.0, 0.0, 1e-4)
    ff = np.linspace(5, 100, 20000)
    th = np.abs(lightly.frf(ff)["theta"])
    assert ff[np.argmin(th)] == pytest.approx(lightly.antiresonance_hz, rel=2e-3)
    assert ff[np.argmax(th * ff**2)] == pytest.approx(lightly.resonance_hz, rel=2e-3)


def _linear_experiment(spec: IdentificationSpec, plant: TwoMassModel, noise_rad: float = 0.0):
    """The closed loop (plant under the hold, driven by the plan's r) by FFT: the periodic
    steady state of the linear model, with white measurement noise."""
    p = plan(spec, FS)
    n = p.n
    f = np.fft.rfftfreq(n, 1 / FS)
    f[0] = 1e-6
    gains = HoldGains.from_bandwidth(plant.J_m + plant.J_l, spec.hold_bandwidth_hz)
    resp = _hold_closed_loop(plant, gains, f, 1 / FS)
    rf = np.fft.rfft(p.r)
    sig = {k: np.fft.irfft(v * rf, n) for k, v in resp.items()}
    rng = np.random.default_rng(3)
    th = sig["theta"] + noise_rad * rng.standard_normal(n)
    q = sig["q"] + noise_rad * rng.standard_normal(n)
    return p, {"tau_m_Nm": sig["tau_m"], "theta_rad": th, "q_rad": q, "tau_s_Nm": plant.k * (th - q),
               "q_des_rad": np.zeros(n), "tau_s_des_Nm": np.zeros(n)}


def test_fit_recovers_a_linear_plant_from_a_nominal_that_is_off():
    """test that FRFs + fit recover J_m, J_l, k within 1.5 % and the resonance within 0.2 % from
    the closed-loop data of a linear plant, starting from a nominal 10–25 % away, with VAF > 99 %"""
    spec = IdentificationSpec(excitation=ExcitationSpec(duration_s=10.0, f0_hz=2.0), validation_s=1.5)
    p, sig = _linear_experiment(spec, TRUE, noise_rad=2e-5)
    nominal = TwoMassModel(8.8e-4, 1.6e-3, 56.0)
    res = analyze(sig, p, start=nominal)
    fit = res["fit"]
    for name in ("J_m", "J_l", "k"):
        assert fit["params"][name] == pytest.approx(getattr(TRUE, name), rel=1.5e-2), (name, fit["params"])
        lo, hi = fit["ci95"][name]
        assert lo < fit["params"][name] < hi
    assert fit["resonance_hz"] == pytest.approx(TRUE.resonance_hz, rel=2e-3)
    assert fit["delay_ticks"] == 0
    assert res["n_averages"] >= 7
    f = np.asarray(res["frfs"]["theta"]["f_hz"])
    coh = np.asarray(res["frfs"]["theta"]["coherence"])
    band = coh[(f >= 2) & (f <= 150)]
    assert np.median(band) > 0.99  # (the notch, where the measurement noise wins, is lower)


def test_bandwidth_of_a_first_order_loop():
    """test that the −3 dB bandwidth of y = x filtered by 1/(s/ω + 1) is ω/2π"""
    rng = np.random.default_rng(0)
    x = rng.standard_normal(40000)
    from scipy import signal

    b, a = signal.butter(1, 20.0, fs=FS)
    y = signal.lfilter(b, a, x)
    frf = h1(x, y, FS, 2048)
    assert bandwidth_3db(frf.band(0.5, 1000), 1.0) == pytest.approx(20.0, rel=0.05)


def test_preview_refuses_an_excitation_beyond_the_torque_limit_and_passes_the_default():
    """test that the preview names the amplitude when the peak torque exceeds the limit, and finds
    the default excitation within every limit"""
    kw = {"nominal": NominalModel(), "gravity_Nm": 0.0736, "tau_max_Nm": 8.0, "deflection_max_rad": 0.25,
          "q_limits_rad": (-3.0, 3.0)}
    ok = preview(IdentificationSpec(), FS, **kw)
    assert ok["ok"] and 0.5 < ok["peak_torque_Nm"] < 1.0
    bad = preview(IdentificationSpec(excitation=ExcitationSpec(amplitude=9.0)), FS, **kw)
    assert not bad["ok"] and "torque limit" in bad["problems"]["excitation.amplitude"]
    pos = preview(IdentificationSpec(injection="position", excitation=ExcitationSpec(amplitude=0.01, f1_hz=50)),
                  FS, **kw)
    assert pos["peak_torque_Nm"] > 0 and pos["q_range_rad"][1] == pytest.approx(0.01, rel=0.05)


def test_an_undetermined_parameter_gets_an_unbounded_interval_not_an_error():
    """test that a confidence bound whose log-scale width overflows exp() is infinite (the
    analysis of a short run failed with "math range error" when a friction term was not
    determined by the data)"""
    from control_core.identification.fit import _exp

    assert _exp(0.0) == 1.0 and _exp(800.0) == math.inf and _exp(-800.0) == 0.0


PREVIEW_LIMITS = {"nominal": NominalModel(), "gravity_Nm": 0.0736, "tau_max_Nm": 8.0, "deflection_max_rad": 0.25,
                  "q_limits_rad": (-3.0, 3.0)}


def test_a_reference_points_validation_is_faded_smoothly_so_its_preview_stays_small():
    """test that at a reference point the validation multisine fades in and out (C⁴: no step in
    the reference the controllers differentiate four times), its middle period stays whole, and a
    position chirp of 0.02 rad to 20 Hz with the default validation previews well within the
    torque limit (the step at the validation's start asked for ≈ 500 N·m)"""
    spec = IdentificationSpec(injection="position", excitation=ExcitationSpec(amplitude=0.02, f1_hz=20.0,
                                                                              duration_s=10.0))
    p = plan(spec, FS)
    val = p.r[p.val_start:]
    assert abs(val[0]) < 1e-12 and abs(val[-1]) < 1e-6
    per = p.val_period
    torque = plan(IdentificationSpec(excitation=spec.excitation), FS)  # the torque point: unfaded
    assert np.array_equal(val[per:2 * per], torque.r[torque.val_start + per:torque.val_start + 2 * per])
    d4 = np.abs(np.diff(p.r, 4)) * FS**4
    assert d4[p.val_start - 10:p.val_start + 10].max() < 10 * np.median(d4[p.val_start + per:p.val_start + 2 * per])
    pv = preview(spec, FS, **PREVIEW_LIMITS)
    assert pv["ok"] and pv["peak_torque_Nm"] < 1.0, pv["problems"]


def test_a_position_chirp_to_200_hz_is_refused_naming_each_limit_its_value_and_what_would_pass():
    """test that a position reference chirp to 200 Hz is refused at the amplitude with the torque,
    deflection and velocity it needs, their limits, the frequency where they are reached and an
    amplitude that would pass — and that this amplitude does pass (the preview's demands are the
    controllers' feedforward, J q̈ + J_m J_l q⁗/k, rising as f⁴ above the anti-resonance)"""
    ex = {"amplitude": 0.02, "f1_hz": 200.0, "duration_s": 10.0}
    pv = preview(IdentificationSpec(injection="position", excitation=ExcitationSpec(**ex)), FS, **PREVIEW_LIMITS)
    msg = pv["problems"]["excitation.amplitude"]
    assert not pv["ok"] and pv["peak_torque_Nm"] > 100
    for part in ("8 N·m torque limit", "0.25 rad deflection limit", "20 rad/s velocity limit",
                 f"about {pv['peak_torque_Nm']:.3g} N·m", "f⁴"):
        assert part in msg, (part, msg)
    hz = float(msg.split(" near ")[1].split(" Hz")[0])
    assert 150 < hz <= 200
    suggested = float(msg.split("lower the amplitude to about ")[1].split(" rad")[0])
    ok = preview(IdentificationSpec(injection="position", excitation=ExcitationSpec(**{**ex, "amplitude": suggested})),
                 FS, **PREVIEW_LIMITS)
    assert ok["ok"], ok["problems"]


def test_without_coherent_data_above_the_rigid_body_band_the_fit_is_none_with_its_reason():
    """test that an excitation that stays below the anti-resonance gives the frequency responses
    but no fit (None, no model curves) and says why, instead of raising"""
    spec = IdentificationSpec(excitation=ExcitationSpec(duration_s=4.0, f0_hz=2.0, f1_hz=15.0), validation_s=1.5)
    p, sig = _linear_experiment(spec, TRUE, noise_rad=2e-5)
    res = analyze(sig, p, start=TwoMassModel(8.8e-4, 1.6e-3, 56.0))
    assert res["fit"] is None and res["fit_reason"]
    assert any(res["fit_reason"] in w for w in res["warnings"])
    assert set(res["frfs"]) == {"theta", "q", "tau_s"}
    assert all("model_mag_db" not in d for d in res["frfs"].values())


def test_one_parameter_without_effect_leaves_the_other_intervals_bounded():
    """test that a Jacobian column of zeros (a damping driven to where it has no effect) gives that
    parameter an infinite standard deviation and the others their finite ones (it used to make
    every interval (0, ∞), and the fit of a short run counted as undetermined)"""
    from control_core.identification.fit import _standard_deviations

    rng = np.random.default_rng(1)
    jac = rng.standard_normal((200, 4))
    jac[:, 2] = 0.0
    sd = _standard_deviations(jac, 1.0)
    assert np.isinf(sd[2]) and np.all(np.isfinite(sd[[0, 1, 3]]))
    full = np.sqrt(np.diag(np.linalg.inv(jac[:, [0, 1, 3]].T @ jac[:, [0, 1, 3]])))
    assert np.allclose(sd[[0, 1, 3]], full)
