"""Disturbance observers: pole placement and exact estimation of polynomial disturbances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_core.controllers import ControlStack
from control_core.disturbances import Disturbance
from control_core.observers import PolyDisturbanceObserver, observer_gain
from control_core.params import PlantParams
from control_core.plant import Plant
from control_core.references import Constant
from control_core.scenario import PRESETS
from control_core.sensors import quantize

T = 5e-4


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("g", [100.0, 500.0, 1500.0])
def test_error_poles_at_exp_minus_gT(order, g):
    """test that the error transition matrix has characteristic polynomial (z − e^(−gT))^n"""
    obs = PolyDisturbanceObserver(order, g, T)
    got = np.poly(obs.error_matrix())
    want = np.poly(np.full(order, math.exp(-g * T)))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_eig_of_defective_triple_pole_scatters():
    """test that numerical eig scatters the defective triple pole (why the tests use the
    characteristic polynomial, ERRATA E4)"""
    obs = PolyDisturbanceObserver(3, 500.0, T)
    ev = np.linalg.eigvals(obs.error_matrix())
    assert np.max(np.abs(ev - math.exp(-500 * T))) > 1e-6


def _run_channel(order, g, d_of_t, n=600):
    """Feed the observer exact samples of v̇ = u − d with u = 0; return (t, d̂ history)."""
    obs = PolyDisturbanceObserver(order, g, T)
    obs.reset(0.0)
    v = 0.0
    # integrate d exactly over each tick with Simpson's rule on a cubic-exact grid
    hist = []
    for k in range(1, n):
        t0, t1 = (k - 1) * T, k * T
        integral = (d_of_t(t0) + 4 * d_of_t(0.5 * (t0 + t1)) + d_of_t(t1)) * T / 6
        v -= integral
        hist.append(list(obs.update(v, 0.0)))
    return np.arange(1, n) * T, np.array(hist)


@pytest.mark.parametrize("kind", ["constant", "ramp", "parabola"])
def test_second_order_dob_zero_steady_state_error(kind):
    """test that the second-order DOb estimates constant, ramp and parabolic disturbances and their
    derivatives with zero steady-state error"""
    coef = {"constant": (3.0, 0.0, 0.0), "ramp": (3.0, 200.0, 0.0), "parabola": (3.0, 200.0, 4000.0)}[kind]

    def d(t):
        return coef[0] + coef[1] * t + coef[2] * t * t

    t, est = _run_channel(3, 500.0, d)
    tl = t[-1]
    assert est[-1, 0] == pytest.approx(d(tl), rel=1e-9, abs=1e-9)
    assert est[-1, 1] == pytest.approx(coef[1] + 2 * coef[2] * tl, rel=1e-7, abs=1e-6)
    assert est[-1, 2] == pytest.approx(2 * coef[2], rel=1e-6, abs=1e-4)


def test_zero_order_dob_tracks_constant_and_lags_ramp_by_1_over_g():
    """test that the zero-order DOb estimates a constant exactly and lags a ramp by about 1/g"""
    t, est = _run_channel(1, 500.0, lambda t: 3.0)
    assert est[-1, 0] == pytest.approx(3.0, rel=1e-12)
    t, est = _run_channel(1, 500.0, lambda t: 100.0 * t)
    lag = (100.0 * t[-1] - est[-1, 0]) / 100.0
    assert lag == pytest.approx(1 / 500.0, rel=0.15)


class _Ramp(Disturbance):
    def __init__(self, rate_Nm_s: float, t0_s: float) -> None:
        self.rate, self.t0 = rate_Nm_s, t0_s

    def torque_Nm(self, t_s: float) -> float:
        return self.rate * max(0.0, t_s - self.t0)


def test_ramp_torque_estimated_with_slope_ratio_one_in_closed_loop():
    """test that a ramp torque on the link of the simulated SEA, quantised encoders and filters
    included, is estimated with a slope ratio of 1.00 ± 0.01"""
    cfg = PRESETS["fig4b"].controller
    n = cfg.nominal
    # the true plant equals the nominal model, so the lumped disturbance is exactly τ_dis/J_l
    plant = Plant(PlantParams(J_m=n.J_m, J_l=n.J_l, k=n.k, b_s=0.0, b_m=0.0, b_l=0.0, coulomb_m_Nm=0.0,
                              coulomb_l_Nm=0.0, weight_kg=0.0), T)
    stack = ControlStack(cfg)
    stack.set_reference(Constant(0.0), kind="position", blend=False)
    stack.set_mode("position")
    dist = _Ramp(0.2, 0.5)  # 0.2 N·m/s on the link
    J_l = cfg.nominal.J_l
    ts, d2 = [], []
    for i in range(int(2.0 / T)):
        t = i * T
        tau = stack.step(t, quantize(plant.q, cfg.sensors.link_resolution_rad),
                         quantize(plant.th, cfg.sensors.motor_resolution_rad))
        plant.step(tau, dist.torque_Nm(t))
        ts.append(t)
        # δ_l: the estimate of the unknown part of d2 (τ_l^d / J_l)
        d2.append(stack.obs_l.estimate[0])
    ts, d2 = np.array(ts), np.array(d2)
    sel = (ts > 1.0) & (ts < 2.0)
    slope = np.polyfit(ts[sel], d2[sel], 1)[0]
    assert slope / (0.2 / J_l) == pytest.approx(1.0, abs=0.01)


def test_observer_gain_rejects_bad_bandwidth():
    """test that a non-positive or non-finite bandwidth is refused with ValueError"""
    for g in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError):
            observer_gain(3, g, T)
