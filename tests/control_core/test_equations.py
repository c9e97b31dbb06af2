"""The corrected sliding-mode equations (ERRATA E1) hold on the nominal model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_core.equations import beta_P_printed, position_terms
from control_core.params import NominalModel, PositionGains

W = 2 * math.pi  # reference frequency, rad/s


def _d2(t, a):
    """Total mismatched disturbance d2(t) (rad/s²) and two derivatives; complex-safe."""
    return (a[0] + a[1] * np.sin(7 * t) + a[2] * t * t,
            7 * a[1] * np.cos(7 * t) + 2 * a[2] * t,
            -49 * a[1] * np.sin(7 * t) + 2 * a[2])


def _d4(t, a):
    return a[3] + a[4] * np.cos(5 * t)


def _ref(t, phase):
    """q_d = 0.16 sin(W t + phase) and four derivatives; complex-safe."""
    x = W * t + phase
    s, c = np.sin(x), np.cos(x)
    return (0.16 * s, 0.16 * W * c, -0.16 * W**2 * s, -0.16 * W**3 * c, 0.16 * W**4 * s)


@pytest.mark.parametrize("seed", range(5))
def test_corrected_beta_satisfies_sigma_dot(seed):
    """test that the corrected β_P gives σ̇ = −α_P τ + β_P on the nominal model to machine
    precision, and the printed one does not"""
    rng = np.random.default_rng(seed)
    n = NominalModel(b_m=1e-3 * rng.random(), b_l=1e-3 * rng.random())
    kl, bl, km, bm = n.k / n.J_l, n.b_l / n.J_l, n.k / n.J_m, n.b_m / n.J_m
    c = PositionGains(g_smc_rad_s=150 + 100 * rng.random()).c
    a = rng.normal(size=5) * (100, 300, 50, 100, 200)
    phase = rng.random()
    x0 = rng.normal(size=4) * (0.2, 2.0, 0.2, 2.0)
    tau = float(rng.normal())
    t0 = float(rng.random())

    def sigma_def(x, t):
        """σ_P by its definition, eqs. (22)–(23), with the total d2."""
        q, v, th, w = x
        r = _ref(t, phase)
        d2, d2_1, _ = _d2(t, a)
        return (r[3] - kl * w + d2_1) + c[2] * (r[2] - kl * th + d2) + c[1] * (r[1] - v) + c[0] * (r[0] - q)

    def f(x, t):
        """Nominal model, eq. (21), with the total disturbances."""
        q, v, th, w = x
        return np.array([v, kl * th - _d2(t, a)[0], w, tau / n.J_m - _d4(t, a)])

    # complex-step derivative along the trajectory: exact to rounding
    h = 1e-30
    x = x0.astype(complex)
    sigma_dot = float(np.imag(sigma_def(x + 1j * h * f(x, t0), t0 + 1j * h)) / h)

    # the controller's terms take the unknown parts δ = d − (nominal part)
    q, v, th, w = x0
    d2s = [float(np.real(z)) for z in _d2(t0, a)]
    d4v = float(np.real(_d4(t0, a)))
    qdd = kl * th - d2s[0]
    qddd = kl * w - d2s[1]
    dl0 = d2s[0] - kl * q - bl * v
    dl1 = d2s[1] - kl * v - bl * qdd
    dl2 = d2s[2] - kl * qdd - bl * qddd
    dm0 = d4v - km * (th - q) - bm * w
    r = tuple(float(np.real(z)) for z in _ref(t0, phase))
    sigma, beta, *_ = position_terms(r, q, v, th, w, dl0, dl1, dl2, dm0, kl, bl, km, bm, c)

    assert sigma == pytest.approx(float(sigma_def(x0, t0)), rel=1e-12, abs=1e-7)
    scale = abs(beta) + abs(n.alpha_P * tau)
    assert abs(sigma_dot - (-n.alpha_P * tau + beta)) <= 1e-12 * scale
    printed = beta_P_printed(r, (q, v, th, w), d2s, d4v, kl, c)
    assert abs(sigma_dot - (-n.alpha_P * tau + printed)) > 1e-3 * scale
