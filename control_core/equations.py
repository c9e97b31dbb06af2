"""The corrected position-control equations of section IV, as plain functions.

:class:`~control_core.controllers.ControlStack` calls :func:`position_terms` every tick;
tests check it against the definition σ̇ = −α_P τ + β_P on the nominal model.  The paper's
printed β_P (eq. 24) is kept as :func:`beta_P_printed` only to show that it fails (E1).
"""

from __future__ import annotations

__all__ = ["position_terms", "beta_P_printed"]


def position_terms(r: tuple, q: float, qd: float, th: float, thd: float, dl0: float, dl1: float, dl2: float,
                   dm0: float, kl: float, bl: float, km: float, bm: float,
                   c: tuple[float, float, float]) -> tuple[float, float, float, float, float, float, float, float]:
    """σ_P, β̂_P and the intermediate terms of eqs. (21)–(26), corrected (E1).

    ``r`` = (q_d, q̇_d, q̈_d, q⃛_d, q⁗_d) in rad…rad/s⁴; q, θ in rad, q̇, θ̇ in rad/s;
    δ_l, δ̇_l, δ̈_l (``dl0..dl2``) and δ_m (``dm0``) the unknown parts of the disturbances in
    rad/s²… (d2 = (k/J_l)q + (b_l/J_l)q̇ + δ_l, d4 = (k/J_m)(θ−q) + (b_m/J_m)θ̇ + δ_m);
    ``kl`` = k/J_l, ``bl`` = b_l/J_l, ``km`` = k/J_m, ``bm`` = b_m/J_m in SI; ``c`` = (c0, c1, c2).

    Returns ``(sigma, beta, d2, d2', d2'', d4, q̈̂, q⃛̂)``.
    """
    qdd = kl * (th - q) - bl * qd - dl0
    qddd = kl * (thd - qd) - bl * qdd - dl1
    d2 = kl * q + bl * qd + dl0
    d2_1 = kl * qd + bl * qdd + dl1
    d2_2 = kl * qdd + bl * qddd + dl2
    d4 = km * (th - q) + bm * thd + dm0
    r0, r1, r2, r3, r4 = r
    e0 = r0 - q
    e1 = r1 - qd
    e2 = r2 - qdd
    e3 = r3 - qddd
    c0, c1, c2 = c
    sigma = e3 + c2 * e2 + c1 * e1 + c0 * e0
    beta = r4 + d2_2 + kl * d4 + c2 * e3 + c1 * e2 + c0 * e1
    return sigma, beta, d2, d2_1, d2_2, d4, qdd, qddd


def beta_P_printed(r: tuple, x: tuple[float, float, float, float], d2: tuple[float, float, float], d4: float,
                   kl: float, c: tuple[float, float, float]) -> float:
    """β_P exactly as printed in eq. (24) (wrong: E1), for comparison only."""
    _, r1, r2, r3, _ = r
    x1, x2, x3, x4 = x
    c0, c1, c2 = c
    return (r3 + c2 * r2 + c1 * r2 + c0 * r1 - kl * (c0 * x2 + c1 * x3 + c2 * x4)
            + c1 * d2[0] + c2 * d2[1] + d2[2] + kl * d4)
