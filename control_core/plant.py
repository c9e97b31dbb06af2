"""The simulated SEA: eq. (1) with the true parameters, friction, gravity and an environment.

State ``(q, q̇, θ, θ̇)`` in rad and rad/s, link side.  The true dynamics are::

    J_l q̈ = τ_s − b_l q̇ − F_l(q̇) − τ_g(q) − τ_env − τ_dis
    J_m θ̈ = τ_m − τ_s − b_m θ̇ − F_m(θ̇)
    τ_s   = k (θ − q) + b_s (θ̇ − q̇)

with smoothed Coulomb friction F(v) = F_c·tanh(v/v_s), gravity τ_g = m g l cos q, and an
environment that is a spring-damper to an anchor while it is engaged (eq. 7 with J_e = 0).

Integration: the motor torque is held over the control tick (zero-order hold) and the tick
is split into ``substeps``.  The linear part (inertias, spring, viscous friction and the
engaged environment's spring-damper) is advanced **exactly** with a precomputed matrix
exponential; the nonlinear terms (Coulomb friction, gravity) are held over a substep.  A
stiff wall (10⁴ N·m/rad) is therefore integrated stably at any step: its spring is part of
the exact linear step, not an explicit force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import PlantParams

__all__ = ["Environment", "FreeMotion", "Wall", "Human", "Plant", "expm", "zoh_discretize"]


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a degree-18 Taylor series.

    Accurate to machine precision for the small, well-conditioned matrices used here.
    """
    a = np.asarray(a, dtype=float)
    norm = np.linalg.norm(a, 1)
    s = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0 else 0
    b = a / (2.0**s)
    term = np.eye(a.shape[0])
    out = np.eye(a.shape[0])
    for i in range(1, 19):
        term = term @ b / i
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def zoh_discretize(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ẋ = A x + B u over ``dt_s`` seconds."""
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b
    e = expm(big * dt_s)
    return e[:n, :n], e[:n, n:]


def _check_finite(obj: object, *names: str) -> None:
    """Raise ``ValueError`` unless each field ``names`` of ``obj`` is a finite number."""
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{type(obj).__name__}.{name} must be a finite number, got {v!r}")


class Environment:
    """What the link touches: a spring-damper (K_e N·m/rad, D_e N·m·s/rad) to an anchor.

    ``engagement(t_s, q_rad, q_dot_rad_s)`` returns ``None`` when the environment exerts
    no torque, else ``(K_e, D_e, q_e_rad, q_e_dot_rad_s)``.  ``K_e, D_e`` must come from a
    small fixed set (the plant caches one discretisation per pair).
    """

    def engagement(self, t_s: float, q_rad: float, q_dot_rad_s: float) -> tuple[float, float, float, float] | None:
        return None

    def describe(self) -> dict:
        return {"type": "free"}


class FreeMotion(Environment):
    """No contact: the link moves freely (position scenarios)."""


@dataclass
class Wall(Environment):
    """A unilateral stiff wall at ``q_wall_rad``: engaged when the link presses into it.

    ``side = +1``: the wall stops motion towards larger q; ``−1``: towards smaller q.  The
    contact pushes only (no sticking): it disengages as soon as its torque would pull.
    """

    q_wall_rad: float = 0.0
    stiffness_Nm_rad: float = 1.0e4
    damping_Nms_rad: float = 2.0
    side: int = 1

    def __post_init__(self) -> None:
        _check_finite(self, "q_wall_rad", "stiffness_Nm_rad", "damping_Nms_rad")
        if self.stiffness_Nm_rad <= 0 or self.damping_Nms_rad < 0:
            raise ValueError("Wall: stiffness_Nm_rad > 0 and damping_Nms_rad >= 0")
        if self.side not in (1, -1) or isinstance(self.side, bool):
            raise ValueError(f"Wall.side must be 1 or -1, got {self.side!r}")

    def engagement(self, t_s: float, q_rad: float, q_dot_rad_s: float) -> tuple[float, float, float, float] | None:
        pen = (q_rad - self.q_wall_rad) * self.side
        if pen <= 0.0:
            return None
        if self.stiffness_Nm_rad * pen + self.damping_Nms_rad * q_dot_rad_s * self.side <= 0.0:
            return None
        return (self.stiffness_Nm_rad, self.damping_Nms_rad, self.q_wall_rad, 0.0)

    def describe(self) -> dict:
        return {"type": "wall", "q_wall_rad": self.q_wall_rad, "stiffness_Nm_rad": self.stiffness_Nm_rad,
                "damping_Nms_rad": self.damping_Nms_rad, "side": self.side}


@dataclass
class Human(Environment):
    """A "human" hand: spring-damper to a target moving as a sum of sines.

    target(t) = offset + Σ aᵢ·sin(2π fᵢ t + φᵢ), amplitudes in rad, frequencies in Hz.
    ``hold_rad`` (set live, e.g. by a dragged handle) replaces the moving target when not
    ``None``.  ``engaged`` False releases the link.
    """

    stiffness_Nm_rad: float = 20.0
    damping_Nms_rad: float = 0.3
    amplitudes_rad: tuple[float, ...] = (0.25, 0.1)
    frequencies_hz: tuple[float, ...] = (0.4, 1.3)
    phases_rad: tuple[float, ...] = (0.0, 1.0)
    offset_rad: float = 0.0
    engaged: bool = True
    hold_rad: float | None = None

    def __post_init__(self) -> None:
        _check_finite(self, "stiffness_Nm_rad", "damping_Nms_rad", "offset_rad")
        if self.hold_rad is not None:
            _check_finite(self, "hold_rad")
        if self.stiffness_Nm_rad <= 0 or self.damping_Nms_rad < 0:
            raise ValueError("Human: stiffness_Nm_rad > 0 and damping_Nms_rad >= 0")
        if not isinstance(self.engaged, bool):
            raise ValueError(f"Human.engaged must be true or false, got {self.engaged!r}")
        sines = (self.amplitudes_rad, self.frequencies_hz, self.phases_rad)
        if len({len(x) for x in sines}) != 1:
            raise ValueError("Human: amplitudes_rad, frequencies_hz and phases_rad need the same length")
        for name, values in zip(("amplitudes_rad", "frequencies_hz", "phases_rad"), sines):
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
                raise ValueError(f"Human.{name} must be finite numbers, got {values!r}")

    def target(self, t_s: float) -> tuple[float, float]:
        """Target angle (rad) and its velocity (rad/s) at ``t_s``."""
        if self.hold_rad is not None:
            return self.hold_rad, 0.0
        p = self.offset_rad
        v = 0.0
        for a, f, ph in zip(self.amplitudes_rad, self.frequencies_hz, self.phases_rad):
            w = 2.0 * math.pi * f
            p += a * math.sin(w * t_s + ph)
            v += a * w * math.cos(w * t_s + ph)
        return p, v

    def engagement(self, t_s: float, q_rad: float, q_dot_rad_s: float) -> tuple[float, float, float, float] | None:
        if not self.engaged:
            return None
        p, v = self.target(t_s)
        return (self.stiffness_Nm_rad, self.damping_Nms_rad, p, v)

    def describe(self) -> dict:
        return {"type": "human", "stiffness_Nm_rad": self.stiffness_Nm_rad, "damping_Nms_rad": self.damping_Nms_rad,
                "amplitudes_rad": list(self.amplitudes_rad), "frequencies_hz": list(self.frequencies_hz),
                "phases_rad": list(self.phases_rad), "offset_rad": self.offset_rad}


class Plant:
    """The true SEA, advanced one control tick at a time.

    ``step(tau_m_Nm, tau_dis_Nm)`` holds both torques over the tick: the motor torque (link
    side, saturated at ``tau_max_Nm``) and an external torque on the link (positive
    opposes positive q, like gravity).  Returns the torque actually applied.
    """

    def __init__(self, params: PlantParams, dt_s: float, environment: Environment | None = None,
                 q0_rad: float = 0.0, theta0_rad: float | None = None) -> None:
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.params = params
        self.dt_s = dt_s
        self.h_s = dt_s / params.substeps
        self.environment = environment or FreeMotion()
        self._cache: dict[tuple[float, float], tuple[tuple[float, ...], tuple[float, ...]]] = {}
        self.t_s = 0.0
        self.q = float(q0_rad)
        self.qd = 0.0
        # Start at static equilibrium with gravity if no motor angle is given.
        if theta0_rad is None:
            theta0_rad = q0_rad + params.gravity_Nm * math.cos(q0_rad) / params.k
        self.th = float(theta0_rad)
        self.thd = 0.0
        self.tau_env_Nm = 0.0
        self._free = self._discretization(0.0, 0.0)

    # -- linear part -------------------------------------------------------------------
    def _discretization(self, K_e: float, D_e: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        key = (K_e, D_e)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        p = self.params
        Jl, Jm, k, bs = p.J_l_total, p.J_m, p.k, p.b_s
        a = np.array([
            [0.0, 1.0, 0.0, 0.0],
            [-(k + K_e) / Jl, -(bs + p.b_l + D_e) / Jl, k / Jl, bs / Jl],
            [0.0, 0.0, 0.0, 1.0],
            [k / Jm, bs / Jm, -k / Jm, -(bs + p.b_m) / Jm],
        ])
        # inputs: motor-side torque, link-side torque (both N·m)
        b = np.array([[0.0, 0.0], [0.0, 1.0 / Jl], [0.0, 0.0], [1.0 / Jm, 0.0]])
        ad, bd = zoh_discretize(a, b, self.h_s)
        out = (tuple(ad.ravel().tolist()), tuple(bd.ravel().tolist()))
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = out
        return out

    # -- public ---------------------------------------------------------------------
    @property
    def state(self) -> tuple[float, float, float, float]:
        """(q rad, q̇ rad/s, θ rad, θ̇ rad/s)."""
        return (self.q, self.qd, self.th, self.thd)

    def spring_torque_Nm(self) -> float:
        """τ_s = k(θ − q) + b_s(θ̇ − q̇), N·m."""
        p = self.params
        return p.k * (self.th - self.q) + p.b_s * (self.thd - self.qd)

    def reset(self, q_rad: float = 0.0, theta_rad: float | None = None) -> None:
        """Put the actuator at rest at ``q_rad`` (and ``theta_rad``)."""
        p = self.params
        self.q, self.qd = float(q_rad), 0.0
        self.th = float(q_rad + p.gravity_Nm * math.cos(q_rad) / p.k if theta_rad is None else theta_rad)
        self.thd = 0.0

    def step(self, tau_m_Nm: float, tau_dis_Nm: float = 0.0) -> float:
        """Advance one control tick; returns the applied (saturated) motor torque, N·m."""
        p = self.params
        lim = p.tau_max_Nm
        tau = tau_m_Nm
        if tau > lim:
            tau = lim
        elif tau < -lim:
            tau = -lim
        elif tau != tau:  # NaN: the plant applies nothing
            tau = 0.0
        Fm, Fl, vs, mgl = p.coulomb_m_Nm, p.coulomb_l_Nm, p.coulomb_smooth_rad_s, p.gravity_Nm
        env = self.environment
        free = self._free
        q, qd, th, thd = self.q, self.qd, self.th, self.thd
        h = self.h_s
        t = self.t_s
        tanh, cos = math.tanh, math.cos
        tau_env = 0.0
        for _ in range(p.substeps):
            eng = env.engagement(t, q, qd)
            if eng is None:
                ad, bd = free
                u_l = 0.0
                tau_env = 0.0
            else:
                K_e, D_e, q_e, qd_e = eng
                ad, bd = self._discretization(K_e, D_e)
                u_l = K_e * q_e + D_e * qd_e
                tau_env = K_e * (q - q_e) + D_e * (qd - qd_e)
            u_m = tau - Fm * tanh(thd / vs)
            u_l += -tau_dis_Nm - Fl * tanh(qd / vs) - mgl * cos(q)
            (a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23, a30, a31, a32, a33) = ad
            (b00, b01, b10, b11, b20, b21, b30, b31) = bd
            q, qd, th, thd = (
                a00 * q + a01 * qd + a02 * th + a03 * thd + b00 * u_m + b01 * u_l,
                a10 * q + a11 * qd + a12 * th + a13 * thd + b10 * u_m + b11 * u_l,
                a20 * q + a21 * qd + a22 * th + a23 * thd + b20 * u_m + b21 * u_l,
                a30 * q + a31 * qd + a32 * th + a33 * thd + b30 * u_m + b31 * u_l,
            )
            t += h
        self.q, self.qd, self.th, self.thd = q, qd, th, thd
        self.t_s += self.dt_s
        self.tau_env_Nm = tau_env
        return tau
