"""Per-parameter limits of the live-tunable controller parameters, defined once.

They drive the REST validation, the panel's sliders and the viser GUI.  Names are the
dotted :class:`~control_core.params.ControllerConfig` names.  The dataclasses' own checks
(``ParameterError``) still apply on top (e.g. a bandwidth must be > 0).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from .params import ControllerConfig, ParameterError

__all__ = ["Limit", "PARAM_LIMITS", "check_updates", "CHOICES"]


@dataclass(frozen=True)
class Limit:
    """A numeric parameter's range [min, max], slider step, unit and label."""

    min: float
    max: float
    step: float
    unit: str
    label: str
    group: str
    log: bool = False  #: a log-scale slider suits it (spans decades)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PARAM_LIMITS: dict[str, Limit] = {
    "position.g_smc_rad_s": Limit(20.0, 1000.0, 5.0, "rad/s", "g_SMC (position bandwidth)", "position"),
    "position.rho_Nm": Limit(0.0, 2.0, 0.001, "N·m", "ρ_P (switching gain)", "position", log=True),
    "position.epsilon_rad": Limit(1e-5, 1.0, 1e-5, "rad", "ε (Quasi-SMC, on σ/c0)", "position", log=True),
    "position.rho_rate_Nm_s": Limit(0.0, 1000.0, 1.0, "N·m/s", "ρ·f_s (Continuous-SMC slope)", "position"),
    "force.c0_rad_s": Limit(10.0, 1000.0, 5.0, "rad/s", "c0_F (force bandwidth)", "force"),
    "force.rho_Nm": Limit(0.0, 2.0, 0.001, "N·m", "ρ_F (switching gain)", "force", log=True),
    "force.epsilon_rad": Limit(1e-5, 1.0, 1e-5, "rad", "ε (Quasi-SMC, on σ/c0)", "force", log=True),
    "force.rho_rate_Nm_s": Limit(0.0, 2000.0, 1.0, "N·m/s", "ρ·f_s (Continuous-SMC slope)", "force"),
    "observer.g_dob_rad_s": Limit(50.0, 2000.0, 10.0, "rad/s", "g_DOb (second-order DOb)", "observer"),
    "observer.g_force_dob_rad_s": Limit(50.0, 2000.0, 10.0, "rad/s", "g (force-loop DOb)", "observer"),
    "sensors.link_filter_rad_s": Limit(50.0, 5000.0, 10.0, "rad/s", "link velocity filter cut-off", "sensors"),
    "sensors.link_filter_sections": Limit(0, 5, 1, "", "link filter sections (0 = raw)", "sensors"),
    "sensors.motor_filter_rad_s": Limit(100.0, 10000.0, 10.0, "rad/s", "motor velocity filter cut-off", "sensors"),
    "tau_max_Nm": Limit(0.1, 8.0, 0.1, "N·m", "torque limit (controller clamp)", "safety"),
}

#: Parameters with a fixed set of values.
CHOICES: dict[str, tuple[Any, ...]] = {
    "position.switching": ("sgn", "quasi", "continuous"),
    "position.variant": ("proposed", "conventional"),
    "force.switching": ("sgn", "quasi", "continuous"),
    "force.accel_feedforward": (False, True),
}


def check_updates(updates: dict[str, Any], config: ControllerConfig | None = None) -> dict[str, str]:
    """Field-level problems of ``updates`` (empty if none): unknown names, non-numbers,
    non-finite values, values outside :data:`PARAM_LIMITS` or :data:`CHOICES`.  Only the
    tunable parameters are accepted here (the rest is fixed per experiment)."""
    errors: dict[str, str] = {}
    for name, value in updates.items():
        if name in CHOICES:
            if value not in CHOICES[name] or isinstance(value, bool) != isinstance(CHOICES[name][0], bool):
                errors[name] = f"must be one of {list(CHOICES[name])}"
            continue
        lim = PARAM_LIMITS.get(name)
        if lim is None:
            errors[name] = f"not a tunable parameter; tunable: {', '.join(sorted([*PARAM_LIMITS, *CHOICES]))}"
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            errors[name] = "must be a number"
            continue
        if not math.isfinite(value):
            errors[name] = "must be finite"
            continue
        if not lim.min <= value <= lim.max:
            errors[name] = f"must be within [{lim.min:g}, {lim.max:g}] {lim.unit}".rstrip()
            continue
        if lim.step == 1 and float(value) != int(value):
            errors[name] = "must be an integer"
    if not errors and config is not None:
        try:
            from .params import with_updates

            with_updates(config, updates)
        except ParameterError as exc:
            errors["_"] = str(exc)
    return errors

