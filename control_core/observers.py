"""Disturbance observers (section III), discretised so the error poles sit at z = e^(−gT).

One channel of eq. (9) reads ``v̇ = u − δ``: ``v`` is a measured velocity (rad/s), ``u``
the acceleration the nominal model predicts from known signals (rad/s²), ``δ`` the lumped
disturbance (rad/s²).  The second-order DOb of the paper estimates δ, δ̇, δ̈ with error
dynamics (s + g)³ per channel (eq. 20, L1 = 3g, L2 = 3g², L3 = g³); the force loop's
zero-order DOb estimates δ alone with error dynamics (s + g).

Discretisation (derived in docs/derivations.md): over one tick T, if δ is a polynomial of
degree < n (n = number of estimated states) and u is known over the tick,

    y_{k−1} = T·ū_{k−1} − (v_k − v_{k−1}) = ∫ δ dt = H η_{k−1},  η_k = Φ η_{k−1}

with η = (δ, δ̇, δ̈, …), Φ = e^{FT} (F the shift matrix) and H = (T, T²/2!, T³/3!, …).
The observer η̂_k = Φ η̂_{k−1} + K (y_{k−1} − H η̂_{k−1}) has error e_k = (Φ − KH) e_{k−1};
K is placed by Ackermann's formula so that det(zI − Φ + KH) = (z − e^{−gT})ⁿ.  Constant,
ramp and parabolic disturbances are therefore estimated with zero steady-state error,
whatever g·T is.  (The "obvious" Euler discretisation of eqs. 16–18 with the velocity held
over a sample does not have this property: it estimates about 66 % of a ramp at gT = 0.25.)
"""

from __future__ import annotations

import functools
import math

import numpy as np

__all__ = ["PolyDisturbanceObserver", "observer_gain", "observer_matrices"]


def observer_matrices(order: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Φ (order×order) and H (order,) of the sampled disturbance model, SI units."""
    phi = np.zeros((order, order))
    for i in range(order):
        for j in range(i, order):
            phi[i, j] = dt_s ** (j - i) / math.factorial(j - i)
    h = np.array([dt_s ** (i + 1) / math.factorial(i + 1) for i in range(order)])
    return phi, h


def observer_gain(order: int, g_rad_s: float, dt_s: float) -> np.ndarray:
    """Gain K with all eigenvalues of Φ − K Hᵀ at e^(−g·dt) (Ackermann, scaled states).

    Raises ``ValueError`` for a non-positive bandwidth or step.
    """
    if not (g_rad_s > 0 and dt_s > 0 and math.isfinite(g_rad_s) and math.isfinite(dt_s)):
        raise ValueError(f"observer bandwidth and step must be finite and > 0, got g={g_rad_s!r}, dt={dt_s!r}")
    # Scale state i by dt^i so that Φ and H are O(1) (T ~ 1e-4 makes them ill-scaled).
    scale = np.array([dt_s**i for i in range(order)])
    phi, h = observer_matrices(order, dt_s)
    phi_s = phi * scale[:, None] / scale[None, :]  # S Φ S⁻¹
    h_s = h / scale / dt_s  # H S⁻¹ / T  (O(1) entries)
    obs = np.vstack([h_s @ np.linalg.matrix_power(phi_s, i) for i in range(order)])
    p = math.exp(-g_rad_s * dt_s)
    # desired characteristic polynomial (z − p)^order evaluated at Φ_s
    coeffs = np.poly(np.full(order, p))
    char = np.zeros((order, order))
    for c in coeffs:
        char = char @ phi_s + c * np.eye(order)
    e_last = np.zeros(order)
    e_last[-1] = 1.0
    k_s = char @ np.linalg.solve(obs, e_last)  # gain for measurement h_s·η_s
    # back to SI: measurement y = T·h_s·η_s, η = S⁻¹ η_s
    return k_s / scale / dt_s


@functools.lru_cache(maxsize=256)
def _gain_tuple(order: int, g_rad_s: float, dt_s: float) -> tuple[float, ...]:
    """:func:`observer_gain` as a tuple, remembered: a gain computed once (≈ 130 µs of numpy)
    costs nothing the next time, so switching between known bandwidths inside a 500 µs tick
    (an approach's quiet DOb, then the experiment's) stays cheap."""
    return tuple(observer_gain(order, g_rad_s, dt_s).tolist())


class PolyDisturbanceObserver:
    """A disturbance observer of ``order`` states (3 = the paper's second-order DOb,
    1 = the conventional zero-order DOb) for one channel ``v̇ = u − δ``.

    Call :meth:`update` once per tick with the velocity at this tick (rad/s) and the mean
    known acceleration over the past tick (rad/s²).  ``estimate`` holds (δ, δ̇, δ̈, …) in
    rad/s², rad/s³, rad/s⁴.
    """

    __slots__ = ("order", "dt_s", "g_rad_s", "_k", "_phi", "_h", "estimate", "_v_prev", "_primed")

    def __init__(self, order: int, g_rad_s: float, dt_s: float) -> None:
        if order not in (1, 2, 3):
            raise ValueError(f"order must be 1, 2 or 3, got {order!r}")
        self.order = order
        self.dt_s = dt_s
        self.g_rad_s = g_rad_s
        phi, h = observer_matrices(order, dt_s)
        self._phi = tuple(tuple(row) for row in phi.tolist())
        self._h = tuple(h.tolist())
        self._k = _gain_tuple(order, float(g_rad_s), float(dt_s))
        self.estimate = [0.0] * order
        self._v_prev = 0.0
        self._primed = False

    def set_bandwidth(self, g_rad_s: float) -> None:
        """Move the error poles to e^(−g·T) (keeps the current estimate)."""
        self._k = _gain_tuple(self.order, float(g_rad_s), self.dt_s)
        self.g_rad_s = g_rad_s

    def reset(self, v_rad_s: float, delta: float = 0.0) -> None:
        """Restart at velocity ``v_rad_s`` with estimate (δ = ``delta``, derivatives 0)."""
        self.estimate = [delta] + [0.0] * (self.order - 1)
        self._v_prev = v_rad_s
        self._primed = True

    def take_state(self, other: PolyDisturbanceObserver) -> None:
        """Continue from ``other``'s estimate and last velocity (same order and tick; the
        gains stay this observer's)."""
        if other.order != self.order or other.dt_s != self.dt_s:
            raise ValueError("take_state needs an observer of the same order and tick")
        self.estimate = list(other.estimate)
        self._v_prev = other._v_prev
        self._primed = other._primed

    def update(self, v_rad_s: float, u_mean_rad_s2: float) -> list[float]:
        """One tick: returns the estimate (δ, δ̇, …) at this tick."""
        if not self._primed:
            self.reset(v_rad_s, 0.0)
            return self.estimate
        y = self.dt_s * u_mean_rad_s2 - (v_rad_s - self._v_prev)
        self._v_prev = v_rad_s
        est = self.estimate
        k = self._k
        if self.order == 3:
            d0, d1, d2 = est
            h0, h1, h2 = self._h
            innov = y - (h0 * d0 + h1 * d1 + h2 * d2)
            T = self.dt_s
            est[0] = d0 + T * d1 + 0.5 * T * T * d2 + k[0] * innov
            est[1] = d1 + T * d2 + k[1] * innov
            est[2] = d2 + k[2] * innov
        elif self.order == 1:
            d0 = est[0]
            est[0] = d0 + k[0] * (y - self._h[0] * d0)
        else:
            d0, d1 = est
            h0, h1 = self._h
            innov = y - (h0 * d0 + h1 * d1)
            est[0] = d0 + self.dt_s * d1 + k[0] * innov
            est[1] = d1 + k[1] * innov
        return est

    def error_matrix(self) -> np.ndarray:
        """Φ − K H: the estimation-error transition matrix (for tests and docs)."""
        phi = np.array(self._phi)
        return phi - np.outer(np.array(self._k), np.array(self._h))
