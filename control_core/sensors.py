"""Sensors: quantised encoders and filtered finite differences.

Velocity and acceleration are not measured: they come from differences of the encoder
angles, low-pass filtered by a cascade of first-order sections (ERRATA.md).  Raw
differences of the 1024-PPR link encoder at 2 kHz jump by 3 rad/s per count.
"""

from __future__ import annotations

import math

__all__ = ["quantize", "LowPass", "Differentiator"]


def quantize(x_rad: float, resolution_rad: float) -> float:
    """The angle an encoder of ``resolution_rad`` per count reports (0 = ideal)."""
    if resolution_rad <= 0.0:
        return x_rad
    return round(x_rad / resolution_rad) * resolution_rad


class LowPass:
    """``sections`` first-order low-pass filters in series, cut-off ``omega_rad_s`` each.

    Each section is the exact discretisation of 1/(s/ω + 1) for a held input:
    y ← y + a·(x − y) with a = 1 − e^(−ωT).  ``sections = 0`` passes the input through.
    """

    __slots__ = ("a", "y", "sections")

    def __init__(self, omega_rad_s: float, sections: int, dt_s: float) -> None:
        self.sections = sections
        self.a = 1.0 - math.exp(-omega_rad_s * dt_s)
        self.y = [0.0] * sections

    def reset(self, value: float = 0.0) -> None:
        for i in range(self.sections):
            self.y[i] = value

    def __call__(self, x: float) -> float:
        a = self.a
        y = self.y
        for i in range(self.sections):
            yi = y[i] + a * (x - y[i])
            y[i] = yi
            x = yi
        return x

    @property
    def delay_s(self) -> float:
        """Low-frequency group delay of the cascade, s (sections/ω in continuous time)."""
        if self.sections == 0 or self.a <= 0:
            return 0.0
        return self.sections * (1.0 - self.a) / self.a


class Differentiator:
    """Backward difference of a sampled signal, then a :class:`LowPass`.

    The first call after :meth:`reset` returns 0 (no previous sample).
    """

    __slots__ = ("dt_s", "prev", "filt", "primed")

    def __init__(self, omega_rad_s: float, sections: int, dt_s: float) -> None:
        self.dt_s = dt_s
        self.prev = 0.0
        self.primed = False
        self.filt = LowPass(omega_rad_s, sections, dt_s)

    def reset(self, x: float, rate: float = 0.0) -> None:
        """Restart from sample ``x`` with derivative ``rate`` (filter state set to it)."""
        self.prev = x
        self.primed = True
        self.filt.reset(rate)

    def __call__(self, x: float) -> float:
        if not self.primed:
            self.reset(x)
            return 0.0
        d = (x - self.prev) / self.dt_s
        self.prev = x
        return self.filt(d)
