"""Parameter dataclasses: the nominal model the controllers know, the "true" plant the
simulator integrates, the sensors, and the controller gains.

All quantities are referred to the **link side** of the speed reducer (ERRATA.md,
"Conventions adopted"): the paper's Table I values are motor-shaft values and are scaled
by N² (inertia, stiffness) or N (torque).  Angles in rad, velocities in rad/s, torques in
N·m, inertias in kg·m², stiffness in N·m/rad, damping in N·m·s/rad, frequencies in rad/s.

Symbol map (paper -> code), given once here:

=================  ==============================
paper              code
=================  ==============================
J_m^n, J_l^n, k^n  ``NominalModel.J_m``, ``.J_l``, ``.k``
b_m^n, b_l^n       ``NominalModel.b_m``, ``.b_l``
q, θ               link angle ``q``, motor angle ``theta`` (link side)
τ_m, τ_s           motor torque ``tau_m``, spring torque ``tau_s``
d_2, d_4           ``d2`` (link channel), ``d4`` (motor channel), rad/s²
d (force)          ``d_force`` (motor channel of eq. 27), rad/s²
g_DOb, g_SMC       ``g_dob_rad_s``, ``g_smc_rad_s``
c_0..c_2 (P)       ``PositionGains.c`` from (s+g)³
c̃_0..c̃_3 (P)       from (s+g)⁴ (Continuous-SMC)
c_0F               ``ForceGains.c0_rad_s``
ρ_P, ρ_F           ``rho_Nm`` (a torque, applied outside α⁻¹)
ε                  ``epsilon_rad`` (acts on σ/c_0)
=================  ==============================
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

__all__ = [
    "ParameterError",
    "NominalModel",
    "PlantParams",
    "SensorParams",
    "PositionGains",
    "ForceGains",
    "ObserverGains",
    "ControllerConfig",
    "SafetyLimits",
    "GRAVITY_M_S2",
    "flatten",
    "with_updates",
    "poly_coeffs",
]

GRAVITY_M_S2 = 9.81

#: Default speed-reducer ratio used to refer Table I to the link (ERRATA.md).
DEFAULT_REDUCTION = 20.0


DEFAULT_TICK_RATE_HZ: float = 2000.0
"""The control loop's tick rate, Hz (the paper's 0.5 ms sampling period); every default
of the project refers to this one."""


class ParameterError(ValueError):
    """A parameter is out of its valid range or not finite."""


def _check_positive(obj: Any, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ParameterError(f"{type(obj).__name__}.{n} must be a finite number > 0, got {v!r}")


def _check_nonneg(obj: Any, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ParameterError(f"{type(obj).__name__}.{n} must be a finite number >= 0, got {v!r}")


def poly_coeffs(g: float, order: int) -> tuple[float, ...]:
    """Coefficients of (s+g)^order below the leading 1, lowest power first.

    ``poly_coeffs(g, 3) == (g³, 3g², 3g)``, i.e. (c0, c1, c2) of the paper's eq. (23).
    """
    coeffs = [math.comb(order, i) * g ** (order - i) for i in range(order)]
    return tuple(float(c) for c in coeffs)


@dataclass(frozen=True)
class NominalModel:
    """The model the controllers and observers are designed on (eq. 1, nominal values).

    Defaults are Table I referred to the link through ``reduction`` (ERRATA.md):
    J_m = 2.2e-6·N² kg·m², J_l = 4e-6·N² kg·m², k = 0.14·N² N·m/rad.
    """

    J_m: float = 2.2e-6 * DEFAULT_REDUCTION**2  #: motor+reducer inertia, kg·m² (link side)
    J_l: float = 4.0e-6 * DEFAULT_REDUCTION**2  #: link inertia, kg·m²
    k: float = 0.14 * DEFAULT_REDUCTION**2  #: spring stiffness, N·m/rad
    b_m: float = 0.0  #: nominal motor viscous friction, N·m·s/rad
    b_l: float = 0.0  #: nominal link viscous friction, N·m·s/rad

    def __post_init__(self) -> None:
        _check_positive(self, "J_m", "J_l", "k")
        _check_nonneg(self, "b_m", "b_l")

    @classmethod
    def from_table1(cls, reduction: float = DEFAULT_REDUCTION) -> NominalModel:
        """Table I (motor-shaft values) referred to the link through ``reduction``."""
        n2 = reduction**2
        return cls(J_m=2.2e-6 * n2, J_l=4.0e-6 * n2, k=0.14 * n2)

    @property
    def alpha_P(self) -> float:
        """α_P = k/(J_m·J_l), 1/(kg·m²·s²)... i.e. (rad/s⁴) per N·m."""
        return self.k / (self.J_m * self.J_l)

    @property
    def link_natural_rad_s(self) -> float:
        """√(k/J_l), rad/s."""
        return math.sqrt(self.k / self.J_l)


@dataclass(frozen=True)
class PlantParams:
    """The simulated "true" plant (ERRATA.md, default true plant).

    The defaults are the position-scenario plant: J_m +25 %, J_l +10 % plus a weight,
    k −5 % with structural damping, viscous and Coulomb friction, torque limit 8 N·m.
    """

    J_m: float = 1.25 * 2.2e-6 * DEFAULT_REDUCTION**2  #: kg·m²
    J_l: float = 1.10 * 4.0e-6 * DEFAULT_REDUCTION**2  #: kg·m² (without the weight)
    k: float = 0.95 * 0.14 * DEFAULT_REDUCTION**2  #: N·m/rad
    b_s: float = 0.01  #: structural damping of the spring, N·m·s/rad
    b_m: float = 8e-3  #: motor viscous friction, N·m·s/rad
    b_l: float = 2e-3  #: link viscous friction, N·m·s/rad
    coulomb_m_Nm: float = 0.06  #: motor Coulomb friction (link side), N·m
    coulomb_l_Nm: float = 0.01  #: link Coulomb friction, N·m
    coulomb_smooth_rad_s: float = 0.05  #: tanh smoothing velocity of Coulomb friction, rad/s
    weight_kg: float = 0.15  #: attached weight, kg (0 = none)
    weight_arm_m: float = 0.05  #: distance of the weight from the axis, m
    tau_max_Nm: float = 8.0  #: motor torque limit (link side), N·m
    substeps: int = 10  #: integration steps per control tick (ZOH torque)

    def __post_init__(self) -> None:
        _check_positive(self, "J_m", "J_l", "k", "tau_max_Nm", "coulomb_smooth_rad_s")
        _check_nonneg(self, "b_s", "b_m", "b_l", "coulomb_m_Nm", "coulomb_l_Nm", "weight_kg", "weight_arm_m")
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 1000):
            raise ParameterError(f"PlantParams.substeps must be an integer in 1..1000, got {self.substeps!r}")

    @property
    def gravity_Nm(self) -> float:
        """Peak gravity torque m·g·l of the weight, N·m (acts as m·g·l·cos q)."""
        return self.weight_kg * GRAVITY_M_S2 * self.weight_arm_m

    @property
    def J_l_total(self) -> float:
        """Link inertia including the point-mass weight, kg·m²."""
        return self.J_l + self.weight_kg * self.weight_arm_m**2


@dataclass(frozen=True)
class SensorParams:
    """Encoders and the difference filters (ERRATA.md, "Sensors are real").

    ``*_ppr`` are pulses per revolution of the shaft the encoder sits on; quadrature
    gives 4 counts per pulse. The motor encoder sits on the motor shaft, before the
    reduction, so its resolution on the link side is 2π/(4·ppr·N).  A resolution of 0
    disables quantisation.  Filter cut-offs are in rad/s; 0 sections = raw difference.
    """

    motor_ppr: int = 2048
    link_ppr: int = 1024
    reduction: float = DEFAULT_REDUCTION
    quantize: bool = True
    link_filter_rad_s: float = 500.0  #: cut-off of each first-order section, link velocity
    link_filter_sections: int = 3
    motor_filter_rad_s: float = 2000.0  #: motor velocity filter, rad/s
    motor_filter_sections: int = 1
    accel_filter_rad_s: float = 1000.0  #: motor acceleration (Continuous-SMC), rad/s
    accel_filter_sections: int = 2

    def __post_init__(self) -> None:
        _check_positive(self, "motor_ppr", "link_ppr", "reduction", "link_filter_rad_s",
                        "motor_filter_rad_s", "accel_filter_rad_s")
        for n in ("link_filter_sections", "motor_filter_sections", "accel_filter_sections"):
            v = getattr(self, n)
            if not (isinstance(v, int) and 0 <= v <= 8):
                raise ParameterError(f"SensorParams.{n} must be an integer in 0..8, got {v!r}")

    @property
    def motor_resolution_rad(self) -> float:
        """Motor encoder quantum referred to the link side, rad (0 if not quantising)."""
        return 2 * math.pi / (4 * self.motor_ppr * self.reduction) if self.quantize else 0.0

    @property
    def link_resolution_rad(self) -> float:
        """Link encoder quantum, rad (0 if not quantising)."""
        return 2 * math.pi / (4 * self.link_ppr) if self.quantize else 0.0


SWITCHING_LAWS = ("sgn", "quasi", "continuous")


@dataclass(frozen=True)
class ObserverGains:
    """Disturbance-observer bandwidths, rad/s (error poles at s = −g, z = e^(−gT))."""

    g_dob_rad_s: float = 500.0  #: second-order DOb of the position loop
    g_force_dob_rad_s: float = 500.0  #: zero-order DOb of the force loop

    def __post_init__(self) -> None:
        _check_positive(self, "g_dob_rad_s", "g_force_dob_rad_s")


@dataclass(frozen=True)
class PositionGains:
    """Sliding-mode position controller (eqs. 23–26 corrected, E1).

    ``variant``: ``"proposed"`` uses the DOb estimates of d2, ḋ2, d̈2 and d4;
    ``"conventional"`` ignores the mismatched disturbance (d2 and its derivatives are
    taken from the nominal model, only d4 is estimated).
    ``switching``: ``"sgn"`` (eq. 25), ``"quasi"`` (eq. 39, ε on σ/c0 in rad) or
    ``"continuous"`` (eqs. 40–41 corrected, E8; slope ``rho_rate_Nm_s`` with anti-windup).
    """

    g_smc_rad_s: float = 200.0
    rho_Nm: float = 0.02
    epsilon_rad: float = 1e-3
    rho_rate_Nm_s: float = 40.0
    switching: str = "sgn"
    variant: str = "proposed"

    def __post_init__(self) -> None:
        _check_positive(self, "g_smc_rad_s", "epsilon_rad")
        _check_nonneg(self, "rho_Nm", "rho_rate_Nm_s")
        if self.switching not in SWITCHING_LAWS:
            raise ParameterError(f"switching must be one of {SWITCHING_LAWS}, got {self.switching!r}")
        if self.variant not in ("proposed", "conventional"):
            raise ParameterError(f"variant must be 'proposed' or 'conventional', got {self.variant!r}")

    @property
    def c(self) -> tuple[float, float, float]:
        """(c0, c1, c2) = (g³, 3g², 3g) of eq. (23)."""
        return poly_coeffs(self.g_smc_rad_s, 3)  # type: ignore[return-value]

    @property
    def c_tilde(self) -> tuple[float, float, float, float]:
        """(c̃0..c̃3) of (s+g)⁴ for Continuous-SMC (eq. 40 corrected)."""
        return poly_coeffs(self.g_smc_rad_s, 4)  # type: ignore[return-value]


@dataclass(frozen=True)
class ForceGains:
    """Sliding-mode force controller (eqs. 27–33, E6/E7).

    ``accel_feedforward``: use eq. (32) (θ̈_des, needs the link acceleration) instead
    of eq. (33).
    """

    c0_rad_s: float = 150.0
    rho_Nm: float = 0.07
    epsilon_rad: float = 1e-3
    rho_rate_Nm_s: float = 140.0
    switching: str = "sgn"
    accel_feedforward: bool = False

    def __post_init__(self) -> None:
        _check_positive(self, "c0_rad_s", "epsilon_rad")
        _check_nonneg(self, "rho_Nm", "rho_rate_Nm_s")
        if self.switching not in SWITCHING_LAWS:
            raise ParameterError(f"switching must be one of {SWITCHING_LAWS}, got {self.switching!r}")

    @property
    def c_tilde(self) -> tuple[float, float]:
        """(c̃0, c̃1) of (s+c0)² for Continuous-SMC."""
        return poly_coeffs(self.c0_rad_s, 2)  # type: ignore[return-value]


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller stack needs besides the reference."""

    nominal: NominalModel = field(default_factory=NominalModel)
    sensors: SensorParams = field(default_factory=SensorParams)
    observer: ObserverGains = field(default_factory=ObserverGains)
    position: PositionGains = field(default_factory=PositionGains)
    force: ForceGains = field(default_factory=ForceGains)
    tick_rate_hz: float = DEFAULT_TICK_RATE_HZ
    tau_max_Nm: float = 8.0  #: the controller's own output clamp, N·m (link side)

    def __post_init__(self) -> None:
        _check_positive(self, "tick_rate_hz", "tau_max_Nm")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.tick_rate_hz


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted-name view of nested parameter dataclasses: ``{"position.rho_Nm": 0.02, ...}``."""
    out: dict[str, Any] = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def with_updates(obj: Any, updates: dict[str, Any]) -> Any:
    """Return a copy of a nested frozen dataclass with dotted-name ``updates`` applied.

    Values given as strings are converted to the field's current type. Raises
    :class:`ParameterError` for unknown names or bad values; nothing is applied then.
    """
    grouped: dict[str, dict[str, Any]] = {}
    direct: dict[str, Any] = {}
    names = {f.name: f for f in fields(obj)}
    for key, value in updates.items():
        head, _, rest = key.partition(".")
        if head not in names:
            raise ParameterError(f"unknown parameter {key!r}; known: {', '.join(sorted(flatten(obj)))}")
        current = getattr(obj, head)
        if rest:
            if not (dataclasses.is_dataclass(current) and not isinstance(current, type)):
                raise ParameterError(f"{head!r} has no sub-parameter {rest!r}")
            grouped.setdefault(head, {})[rest] = value
        else:
            if dataclasses.is_dataclass(current) and not isinstance(current, type):
                raise ParameterError(f"{key!r} is a group; set one of its fields, e.g. {key}.<name>")
            direct[head] = _coerce(key, value, current)
    for head, sub in grouped.items():
        direct[head] = with_updates(getattr(obj, head), sub)
    try:
        return replace(obj, **direct)
    except ParameterError:
        raise
    except (TypeError, ValueError) as exc:
        raise ParameterError(str(exc)) from exc


def _coerce(name: str, value: Any, current: Any) -> Any:
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.lower() in ("1", "true", "yes", "on")
        raise ParameterError(f"{name} must be a boolean, got {value!r}")
    if isinstance(current, int) and not isinstance(current, bool):
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ParameterError(f"{name} must be an integer, got {value!r}") from None
        if not f.is_integer():
            raise ParameterError(f"{name} must be an integer, got {value!r}")
        return int(f)
    if isinstance(current, float):
        if isinstance(value, bool):
            raise ParameterError(f"{name} must be a number, got {value!r}")
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ParameterError(f"{name} must be a number, got {value!r}") from None
        if not math.isfinite(f):
            raise ParameterError(f"{name} must be finite, got {value!r}")
        return f
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ParameterError(f"{name} must be a string, got {value!r}")
        return value
    return value


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the control loop enforces every tick; a violation latches a fault.

    Torque commands are clamped to ``ControllerConfig.tau_max_Nm`` (never a fault); a
    non-finite command or encoder reading always is, and while a controller runs (position
    or force mode) so is a link angle outside [``q_min_rad``, ``q_max_rad``] or a spring
    deflection |θ − q| above ``deflection_max_rad``.  In idle no torque is applied, so a
    weight that swings past the limits latches nothing; entering a mode there latches at once.
    """

    q_min_rad: float = -3.0
    q_max_rad: float = 3.0
    deflection_max_rad: float = 0.25  #: ≈ 14 N·m of spring torque at k = 56 N·m/rad

    def __post_init__(self) -> None:
        for n in ("q_min_rad", "q_max_rad", "deflection_max_rad"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ParameterError(f"SafetyLimits.{n} must be a finite number, got {v!r}")
        if not self.q_min_rad < self.q_max_rad:
            raise ParameterError("SafetyLimits needs q_min_rad < q_max_rad")
        if self.deflection_max_rad <= 0:
            raise ParameterError("SafetyLimits.deflection_max_rad must be > 0")
