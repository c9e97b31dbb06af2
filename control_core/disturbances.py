"""External disturbance torques on the link (N·m; positive opposes positive q).

* :class:`RandomWindow`: band-limited Gaussian torque inside a time window with smooth
  edges, reproducible from a seed (the paper's "random external disturbances").
* :class:`TorqueStep`: a constant torque switched on at ``t0_s`` (and off at ``t1_s``).
* :class:`DisturbanceSet`: the sum of several, evaluated once per control tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .references import SMOOTHSTEP9_COEFFS

__all__ = ["Disturbance", "RandomWindow", "TorqueStep", "Shifted", "DisturbanceSet", "disturbance_from_dict"]


def _smooth_edge(x: np.ndarray) -> np.ndarray:
    """The C⁴ smooth step of :func:`references.smoothstep9` on an array (clamped to [0, 1])."""
    x = np.clip(x, 0.0, 1.0)
    return np.polynomial.polynomial.polyval(x, SMOOTHSTEP9_COEFFS)


class Disturbance:
    """A torque on the link as a function of time."""

    def torque_Nm(self, t_s: float) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def window_s(self) -> tuple[float, float] | None:
        """(start, end) of the time it acts, s, or None."""
        return None

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass
class RandomWindow(Disturbance):
    """Band-limited Gaussian torque, ``rms_Nm`` inside [t0_s, t1_s], edges ramped over ``edge_s``.

    White Gaussian noise from ``seed`` is shaped in the frequency domain by a Gaussian
    low-pass of corner ``bandwidth_hz``, normalised to ``rms_Nm``, sampled at
    ``sample_hz`` and interpolated linearly.
    """

    t0_s: float = 10.0
    t1_s: float = 15.0
    rms_Nm: float = 0.2
    bandwidth_hz: float = 4.0
    edge_s: float = 0.25
    seed: int = 1
    sample_hz: float = 1000.0
    _samples: np.ndarray = field(init=False, repr=False)
    _list: list = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("t0_s", "t1_s", "rms_Nm", "bandwidth_hz", "edge_s", "sample_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"RandomWindow.{name} must be a finite number, got {v!r}")
        if self.t1_s <= self.t0_s:
            raise ValueError("RandomWindow needs t1_s > t0_s")
        if self.rms_Nm < 0 or self.bandwidth_hz <= 0 or self.edge_s < 0 or self.sample_hz <= 0:
            raise ValueError("RandomWindow: rms_Nm >= 0, bandwidth_hz > 0, edge_s >= 0, sample_hz > 0")
        span = self.t1_s - self.t0_s
        n = int(math.ceil(span * self.sample_hz)) + 2
        if n > 10_000_000:
            raise ValueError("RandomWindow is too long")
        rng = np.random.default_rng(int(self.seed))
        nfft = 1 << int(math.ceil(math.log2(max(n, 16) * 2)))
        white = rng.standard_normal(nfft)
        spec = np.fft.rfft(white)
        f = np.fft.rfftfreq(nfft, 1.0 / self.sample_hz)
        spec *= np.exp(-0.5 * (f / self.bandwidth_hz) ** 2)
        x = np.fft.irfft(spec, nfft)[:n]
        x -= x.mean()
        std = x.std()
        x = x / std * self.rms_Nm if std > 0 else x * 0
        t = np.arange(n) / self.sample_hz
        if self.edge_s > 0:
            x = x * _smooth_edge(t / self.edge_s) * _smooth_edge((span - t) / self.edge_s)
        self._samples = x
        self._list = x.tolist()

    def torque_Nm(self, t_s: float) -> float:
        if t_s < self.t0_s or t_s >= self.t1_s:
            return 0.0
        pos = (t_s - self.t0_s) * self.sample_hz
        i = int(pos)
        frac = pos - i
        s = self._list
        if i + 1 >= len(s):
            return s[-1]
        return s[i] + frac * (s[i + 1] - s[i])

    @property
    def window_s(self) -> tuple[float, float]:
        return (self.t0_s, self.t1_s)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "random", "t0_s": self.t0_s, "t1_s": self.t1_s, "rms_Nm": self.rms_Nm,
                "bandwidth_hz": self.bandwidth_hz, "edge_s": self.edge_s, "seed": self.seed}


@dataclass
class TorqueStep(Disturbance):
    """``torque_Nm_value`` from ``t0_s`` until ``t1_s`` (inf = forever)."""

    torque_Nm_value: float = 0.1
    t0_s: float = 0.0
    t1_s: float = math.inf

    def __post_init__(self) -> None:
        for name in ("torque_Nm_value", "t0_s", "t1_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or \
                    (math.isinf(v) and name != "t1_s"):
                raise ValueError(f"TorqueStep.{name} must be a finite number, got {v!r}")
        if self.t1_s <= self.t0_s:
            raise ValueError("TorqueStep needs t1_s > t0_s")

    def torque_Nm(self, t_s: float) -> float:
        return self.torque_Nm_value if self.t0_s <= t_s < self.t1_s else 0.0

    @property
    def window_s(self) -> tuple[float, float]:
        return (self.t0_s, self.t1_s)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "step", "torque_Nm": self.torque_Nm_value, "t0_s": self.t0_s,
                "t1_s": None if math.isinf(self.t1_s) else self.t1_s}


class Shifted(Disturbance):
    """``base`` delayed by ``offset_s``: torque(t) = base.torque(t − offset_s).  Cheap to make,
    so a prepared disturbance can be started "now" inside a control tick."""

    def __init__(self, base: Disturbance, offset_s: float) -> None:
        self.base = base
        self.offset_s = float(offset_s)

    def torque_Nm(self, t_s: float) -> float:
        return self.base.torque_Nm(t_s - self.offset_s)

    @property
    def window_s(self) -> tuple[float, float] | None:
        w = self.base.window_s
        return None if w is None else (w[0] + self.offset_s, w[1] + self.offset_s)

    def to_dict(self) -> dict[str, Any]:
        return {**self.base.to_dict(), "offset_s": self.offset_s}


class DisturbanceSet(Disturbance):
    """The sum of several disturbances."""

    def __init__(self, items: list[Disturbance] | None = None) -> None:
        self.items = list(items or [])

    def torque_Nm(self, t_s: float) -> float:
        total = 0.0
        for d in self.items:
            total += d.torque_Nm(t_s)
        return total

    @property
    def window_s(self) -> tuple[float, float] | None:
        ws = [d.window_s for d in self.items if d.window_s is not None]
        if not ws:
            return None
        return (min(w[0] for w in ws), max(w[1] for w in ws))

    def to_dict(self) -> dict[str, Any]:
        return {"type": "set", "items": [d.to_dict() for d in self.items]}


def disturbance_from_dict(d: dict[str, Any]) -> Disturbance:
    """Build a disturbance from its JSON form (``{"type": "random" | "step", ...}``)."""
    if not isinstance(d, dict):
        raise ValueError("a disturbance must be an object with a 'type'")
    kind = d.get("type")
    args = {k: v for k, v in d.items() if k != "type"}
    try:
        if kind == "random":
            return RandomWindow(**args)
        if kind == "step":
            t1 = args.pop("t1_s", None)
            return TorqueStep(torque_Nm_value=float(args.pop("torque_Nm", 0.1)),
                              t1_s=math.inf if t1 is None else float(t1), **args)
        if kind == "set":
            return DisturbanceSet([disturbance_from_dict(x) for x in args.get("items", [])])
    except TypeError as exc:
        raise ValueError(f"bad fields for a {kind!r} disturbance: {exc}") from None
    raise ValueError(f"unknown disturbance type {kind!r}; known: random, step, set")
