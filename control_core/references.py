"""Reference trajectories with exact derivatives up to the fourth.

Every reference answers ``at(t_s) -> (r, ṙ, r̈, r⃛, r⁗)``, fast for one scalar time (the
2 kHz path), and ``sample(t)`` for an array of times.  Position references are in rad,
force references (desired spring torque) in N·m; the unit is the caller's.

Types: :class:`Constant`, :class:`Sine`, :class:`Step` (sharp or smoothed),
:class:`Waypoints` (through user points, C⁴ everywhere) and :class:`Blend` (the bumpless
start of a reference from where the actuator is).  :func:`reference_from_dict` builds any of
them from the JSON form used by the REST API and the command block; ``to_dict`` inverts it.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "ReferenceError",
    "Reference",
    "Constant",
    "Sine",
    "Step",
    "Waypoints",
    "Blend",
    "reference_from_dict",
    "smoothstep9",
    "MAX_WAYPOINTS",
]

#: Upper bound on user waypoints (keeps a command small and evaluation fast).
MAX_WAYPOINTS = 512

Derivs = tuple[float, float, float, float, float]
_ZERO4 = (0.0, 0.0, 0.0, 0.0)


class ReferenceError(ValueError):
    """A reference definition is invalid (bad type, shape or value); ``field`` names the
    offending field when there is one."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def _finite(name: str, v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ReferenceError(f"{name} must be a number, got {v!r}", name) from None
    if isinstance(v, bool) or not math.isfinite(f):
        raise ReferenceError(f"{name} must be a finite number, got {v!r}", name)
    return f


def _horner_derivs(coeffs: Sequence[Sequence[float]], x: float) -> list[float]:
    """Evaluate precomputed derivative polynomials (lowest power first) at ``x``."""
    out = []
    for c in coeffs:
        acc = 0.0
        for a in reversed(c):
            acc = acc * x + a
        out.append(acc)
    return out


def _derivative_table(c: Sequence[float], n: int = 4) -> list[list[float]]:
    """[p, p', …, p⁽ⁿ⁾] as coefficient lists (lowest power first)."""
    table = [list(c)]
    for _ in range(n):
        prev = table[-1]
        table.append([i * prev[i] for i in range(1, len(prev))] or [0.0])
    return table


# S(x) = x⁵(126 − 420x + 540x² − 315x³ + 70x⁴): 0→1 with derivatives 1..4 zero at both ends.
SMOOTHSTEP9_COEFFS = (0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0)
_SMOOTH9 = _derivative_table(SMOOTHSTEP9_COEFFS)


def smoothstep9(x: float) -> Derivs:
    """The degree-9 smooth step and its derivatives (w.r.t. x) for x in ℝ (clamped)."""
    if x <= 0.0:
        return (0.0, 0.0, 0.0, 0.0, 0.0)
    if x >= 1.0:
        return (1.0, 0.0, 0.0, 0.0, 0.0)
    v = _horner_derivs(_SMOOTH9, x)
    return (v[0], v[1], v[2], v[3], v[4])


class Reference:
    """Base class: subclasses implement :meth:`at` and :meth:`to_dict`."""

    kind = "reference"

    def at(self, t_s: float) -> Derivs:  # pragma: no cover - abstract
        raise NotImplementedError

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        """Values and derivatives at the times ``t_s``: array of shape (5, len(t_s))."""
        t = np.asarray(t_s, dtype=float).ravel()
        out = np.empty((5, t.size))
        for i, ti in enumerate(t.tolist()):
            out[:, i] = self.at(ti)
        return out

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.to_dict()})"


class Constant(Reference):
    """A constant value (e.g. zero force)."""

    kind = "constant"

    def __init__(self, value: float = 0.0) -> None:
        self.value = _finite("value", value)

    def at(self, t_s: float) -> Derivs:
        return (self.value, 0.0, 0.0, 0.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "constant", "value": self.value}


class Sine(Reference):
    """offset + amplitude·sin(2π·frequency_hz·t + phase_rad)."""

    kind = "sine"

    def __init__(self, amplitude: float, frequency_hz: float, offset: float = 0.0, phase_rad: float = 0.0) -> None:
        self.amplitude = _finite("amplitude", amplitude)
        self.frequency_hz = _finite("frequency_hz", frequency_hz)
        if self.frequency_hz < 0:
            raise ReferenceError(f"frequency_hz must be >= 0, got {frequency_hz!r}", "frequency_hz")
        self.offset = _finite("offset", offset)
        self.phase_rad = _finite("phase_rad", phase_rad)
        self._w = 2.0 * math.pi * self.frequency_hz

    def at(self, t_s: float) -> Derivs:
        w = self._w
        a = self.amplitude
        x = w * t_s + self.phase_rad
        s = math.sin(x)
        c = math.cos(x)
        w2 = w * w
        return (self.offset + a * s, a * w * c, -a * w2 * s, -a * w2 * w * c, a * w2 * w2 * s)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "sine", "amplitude": self.amplitude, "frequency_hz": self.frequency_hz,
                "offset": self.offset, "phase_rad": self.phase_rad}


class Step(Reference):
    """From ``initial`` to ``initial + amplitude`` at ``t0_s``.

    ``rise_s = 0``: a sharp step (its derivatives are zero away from the jump).
    ``rise_s > 0``: a degree-9 smooth step over ``rise_s`` seconds, C⁴.
    """

    kind = "step"

    def __init__(self, amplitude: float, t0_s: float = 0.0, initial: float = 0.0, rise_s: float = 0.0) -> None:
        self.amplitude = _finite("amplitude", amplitude)
        self.t0_s = _finite("t0_s", t0_s)
        self.initial = _finite("initial", initial)
        self.rise_s = _finite("rise_s", rise_s)
        if self.rise_s < 0:
            raise ReferenceError(f"rise_s must be >= 0, got {rise_s!r}", "rise_s")

    def at(self, t_s: float) -> Derivs:
        if self.rise_s <= 0.0:
            return (self.initial + (self.amplitude if t_s >= self.t0_s else 0.0), 0.0, 0.0, 0.0, 0.0)
        r = self.rise_s
        s = smoothstep9((t_s - self.t0_s) / r)
        a = self.amplitude
        return (self.initial + a * s[0], a * s[1] / r, a * s[2] / r**2, a * s[3] / r**3, a * s[4] / r**4)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "step", "amplitude": self.amplitude, "t0_s": self.t0_s, "initial": self.initial,
                "rise_s": self.rise_s}


# Inverse of the 10×10 Hermite matrix of a degree-9 polynomial on [0, 1]: rows are
# p(0), p'(0), …, p⁗(0), p(1), …, p⁗(1) applied to the monomials s^0..s^9.
def _hermite9_inverse() -> np.ndarray:
    m = np.zeros((10, 10))
    for n in range(5):
        for r in range(10):
            if r >= n:
                fall = math.factorial(r) / math.factorial(r - n)
                m[n + 5, r] = fall  # at s = 1
                if r == n:
                    m[n, r] = fall  # at s = 0
    return np.linalg.inv(m)


_HERMITE9_INV = _hermite9_inverse()


class Waypoints(Reference):
    """A trajectory through user waypoints ``(t_s, value)``, continuous to the 4th derivative.

    Between consecutive waypoints each segment is the degree-9 polynomial that matches the
    value, velocity and acceleration at both ends, with zero jerk and snap there; the
    velocity at an interior waypoint is the harmonic mean of the adjacent slopes when they
    have the same sign, else zero (no overshoot of a local extremum), the acceleration is
    zero.  The trajectory rests (all derivatives zero) at the first and last waypoint and
    holds those values before and after.  ``period_s`` > 0 repeats it (the last value must
    then equal the first).
    """

    kind = "waypoints"

    def __init__(self, points: Sequence[Sequence[float]], period_s: float = 0.0) -> None:
        try:
            pts = [(float(p[0]), float(p[1])) for p in points]
        except (TypeError, ValueError, IndexError):
            raise ReferenceError("points must be a list of [t_s, value] pairs", "points") from None
        if len(pts) < 2:
            raise ReferenceError(f"need at least 2 waypoints, got {len(pts)}", "points")
        if len(pts) > MAX_WAYPOINTS:
            raise ReferenceError(f"at most {MAX_WAYPOINTS} waypoints, got {len(pts)}", "points")
        for i, (t, v) in enumerate(pts):
            if not (math.isfinite(t) and math.isfinite(v)):
                raise ReferenceError(f"waypoint {i} is not finite: {(t, v)!r}", "points")
        for i in range(1, len(pts)):
            if pts[i][0] - pts[i - 1][0] < 1e-3:
                raise ReferenceError(f"waypoint times must increase by at least 1 ms (waypoint {i})", "points")
        self.period_s = _finite("period_s", period_s)
        if self.period_s < 0:
            raise ReferenceError("period_s must be >= 0", "period_s")
        if self.period_s > 0:
            if self.period_s < pts[-1][0] - pts[0][0]:
                raise ReferenceError("period_s must be at least the span of the waypoints", "period_s")
            if abs(pts[-1][1] - pts[0][1]) > 1e-12:
                raise ReferenceError("a periodic trajectory must end where it starts", "period_s")
        self.points = pts
        self._times = [p[0] for p in pts]
        self._segments = self._build(pts)

    @staticmethod
    def _knot_velocities(pts: list[tuple[float, float]]) -> list[float]:
        slopes = [(pts[i + 1][1] - pts[i][1]) / (pts[i + 1][0] - pts[i][0]) for i in range(len(pts) - 1)]
        v = [0.0] * len(pts)
        for i in range(1, len(pts) - 1):
            a, b = slopes[i - 1], slopes[i]
            if a * b > 0:
                ha = pts[i][0] - pts[i - 1][0]
                hb = pts[i + 1][0] - pts[i][0]
                # weighted harmonic mean (Fritsch–Butland): monotone, no overshoot
                v[i] = (ha + hb) / (ha / a + hb / b)
        return v

    def _build(self, pts: list[tuple[float, float]]) -> list[tuple[float, float, list[list[float]]]]:
        v = self._knot_velocities(pts)
        segs = []
        for i in range(len(pts) - 1):
            (t0, p0), (t1, p1) = pts[i], pts[i + 1]
            h = t1 - t0
            rhs = np.array([p0, v[i] * h, 0.0, 0.0, 0.0, p1, v[i + 1] * h, 0.0, 0.0, 0.0])
            coeffs = (_HERMITE9_INV @ rhs).tolist()
            table = _derivative_table(coeffs)
            # fold the 1/hⁿ chain rule into the tables
            table = [[c / h**n for c in row] for n, row in enumerate(table)]
            segs.append((t0, h, table))
        return segs

    def at(self, t_s: float) -> Derivs:
        t_first = self._times[0]
        if self.period_s > 0 and t_s > t_first:
            t_s = t_first + math.fmod(t_s - t_first, self.period_s)
        if t_s <= t_first:
            return (self.points[0][1], *_ZERO4)
        if t_s >= self._times[-1]:
            return (self.points[-1][1], *_ZERO4)
        i = bisect.bisect_right(self._times, t_s) - 1
        t0, h, table = self._segments[i]
        v = _horner_derivs(table, (t_s - t0) / h)
        return (v[0], v[1], v[2], v[3], v[4])

    @property
    def duration_s(self) -> float:
        return self._times[-1] - self._times[0]

    def to_dict(self) -> dict[str, Any]:
        return {"type": "waypoints", "points": [list(p) for p in self.points], "period_s": self.period_s}


class Blend(Reference):
    """A reference that starts from where the actuator is (bumpless switching).

    r(t) = base(t) + w(t)·(Δp + Δv·(t − t0)) with w falling smoothly (C⁴) from 1 at
    ``t0_s`` to 0 at ``t0_s + duration_s``, Δp = value_now − base(t0), Δv = rate_now − ḃase(t0).
    """

    kind = "blend"

    def __init__(self, base: Reference, t0_s: float, value_now: float, rate_now: float = 0.0,
                 duration_s: float = 0.5) -> None:
        self.base = base
        self.t0_s = _finite("t0_s", t0_s)
        self.duration_s = _finite("duration_s", duration_s)
        if self.duration_s <= 0:
            raise ReferenceError("duration_s must be > 0")
        b0 = base.at(self.t0_s)
        self.dp = _finite("value_now", value_now) - b0[0]
        self.dv = _finite("rate_now", rate_now) - b0[1]
        self.value_now = value_now
        self.rate_now = rate_now

    def at(self, t_s: float) -> Derivs:
        x = (t_s - self.t0_s) / self.duration_s
        if x < 0.0:  # before the blend started: hold its start
            t_s, x = self.t0_s, 0.0
        b = self.base.at(t_s)
        if x >= 1.0:
            return b
        D = self.duration_s
        s = smoothstep9(x)
        w = (1.0 - s[0], -s[1] / D, -s[2] / D**2, -s[3] / D**3, -s[4] / D**4)
        tau = t_s - self.t0_s
        g0 = self.dp + self.dv * tau
        g1 = self.dv
        return (
            b[0] + w[0] * g0,
            b[1] + w[1] * g0 + w[0] * g1,
            b[2] + w[2] * g0 + 2 * w[1] * g1,
            b[3] + w[3] * g0 + 3 * w[2] * g1,
            b[4] + w[4] * g0 + 4 * w[3] * g1,
        )

    def to_dict(self) -> dict[str, Any]:
        return self.base.to_dict()



def reference_from_dict(d: dict[str, Any]) -> Reference:
    """Build a reference from its JSON form, e.g. ``{"type": "sine", "amplitude": 0.1592,
    "frequency_hz": 1.0}``.  Raises :class:`ReferenceError` with the offending field."""
    if not isinstance(d, dict):
        raise ReferenceError("a reference must be an object with a 'type'")
    kind = d.get("type")
    args = {k: v for k, v in d.items() if k != "type"}
    try:
        if kind == "constant":
            return Constant(**args)
        if kind == "sine":
            return Sine(**args)
        if kind == "step":
            return Step(**args)
        if kind == "waypoints":
            return Waypoints(**args)
    except TypeError as exc:
        raise ReferenceError(f"bad fields for a {kind!r} reference: {exc}") from None
    raise ReferenceError(f"unknown reference type {kind!r}; known: constant, sine, step, waypoints")
