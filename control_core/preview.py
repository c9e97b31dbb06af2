"""What a reference asks of the actuator, before it is applied: its samples, peaks and an
estimate of the motor torque (the panel's preview, ``POST /api/reference/preview``).

Pure math on ``control_core`` objects (no I/O, no HTTP), next to the references.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .params import NominalModel, PlantParams, SafetyLimits
from .references import Reference, Sine, Step, Waypoints

__all__ = ["MAX_PREVIEW_SAMPLES", "default_duration_s", "preview"]

#: samples the preview evaluates (it returns at most 1000 of them)
MAX_PREVIEW_SAMPLES = 4000


def default_duration_s(ref: Reference) -> float:
    """A preview length that shows ``ref``: its waypoints (two periods of a periodic one),
    three periods of a sine (at most 20 s), a step and one second after it; else 5 s.  At
    least 0.5 s."""
    return max(0.5, _duration_s(ref))


def _duration_s(ref: Reference) -> float:
    if isinstance(ref, Waypoints):
        if ref.period_s > 0:
            return 2 * ref.period_s
        return ref.points[-1][0] + 0.5
    if isinstance(ref, Sine):
        return min(20.0, 3.0 / ref.frequency_hz) if ref.frequency_hz > 0 else 5.0
    if isinstance(ref, Step):
        return ref.t0_s + ref.rise_s + 1.0
    return 5.0


def preview(ref: Reference, kind: str, duration_s: float, *, nominal: NominalModel, plant: PlantParams,
            safety: SafetyLimits, tau_max_Nm: float) -> dict[str, Any]:
    """Sample ``ref`` (``kind`` "position": rad, "force": N·m) over ``duration_s`` and estimate
    the motor torque it needs with the ``nominal`` model and the ``plant``'s gravity torque:

    * position: τ_m ≈ (J_l + J_m) q̈ + J_m J_l q⁗ / k + m g l cos q (spring quasi-static);
    * force: τ_m ≈ τ_s,des + J_m τ̈_s,des / k (the link at rest).

    Warns when the trajectory leaves the ``safety`` position limits, needs more than
    ``tau_max_Nm`` (it will saturate), or is a sharp step.  Returns at most 1000 samples of
    each curve and the peaks; the values are finite (a ``ValueError`` otherwise)."""
    n = int(min(MAX_PREVIEW_SAMPLES, max(200, duration_s * 500)))
    t = np.linspace(0.0, duration_s, n)
    v = ref.sample(t)
    warnings: list[str] = []
    if kind == "position":
        torque = (nominal.J_l + nominal.J_m) * v[2] + nominal.J_m * nominal.J_l * v[4] / nominal.k \
            + plant.gravity_Nm * np.cos(v[0])
        if v[0].min() < safety.q_min_rad or v[0].max() > safety.q_max_rad:
            warnings.append(f"the trajectory leaves the position limits [{safety.q_min_rad}, {safety.q_max_rad}] rad")
    else:
        torque = v[0] + nominal.J_m * v[2] / nominal.k
    with np.errstate(all="ignore"):
        if not (np.all(np.isfinite(v[:3])) and np.all(np.isfinite(torque))):
            raise ValueError("the reference is too steep to preview (its derivatives are not finite)")
    peak_torque = float(np.max(np.abs(torque)))
    if peak_torque > tau_max_Nm:
        warnings.append(f"needs about {peak_torque:.2f} N·m, more than the {tau_max_Nm:g} N·m limit: it will saturate")
    if isinstance(ref, Step) and ref.rise_s == 0.0:
        warnings.append("a sharp step: the sliding mode reaches it at a fixed rate αρ (slow with a small ρ); "
                        "give rise_s > 0 for a smooth step")
    step = max(1, n // 1000)
    return {
        "kind": kind, "duration_s": duration_s,
        "t_s": t[::step].tolist(), "value": v[0][::step].tolist(), "velocity": v[1][::step].tolist(),
        "acceleration": v[2][::step].tolist(), "torque_Nm": torque[::step].tolist(),
        "peak_velocity": float(np.max(np.abs(v[1]))), "peak_acceleration": float(np.max(np.abs(v[2]))),
        "peak_torque_Nm": peak_torque, "warnings": warnings,
    }
