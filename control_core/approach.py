"""The safe start of an experiment on an actuator that cannot be reset.

A real actuator starts wherever it is: hanging under its weight, swinging, resting against
a wall.  Engaging a sliding-mode controller on a reference that starts elsewhere asks for
the torque limit in both directions.  :class:`Approach` runs before every experiment, preset
and entry into position or force control instead (the loop calls :meth:`Approach.update`
once per tick, before ``ControlStack.step``) and drives the stack through these phases
(codes as recorded in the ``phase`` field of every state record):

=========  ====  ========================================================================
phase      code  what happens
=========  ====  ========================================================================
idle       0     no controller (mode idle)
move       1     position control along :class:`Move` (bounded velocity, acceleration and
                 jerk) from the link's angle to the experiment's start
settle     2     holding the start until, over a window of ``settle_s``, the RMS error is
                 within ``position_tol_rad`` and the mean velocity within ``velocity_tol_rad_s``
contact    3     (force experiments whose first force needs contact; after a settle where the
                 link is, so that a swinging link's spring torque is not taken for a contact)
                 position control moving towards the contact at
                 :meth:`ApproachSettings.contact_speed_rad_s`, until the spring torque has risen
                 by ``contact_force_Nm``
force      4     force control, the force reference moved from the measured spring torque to
                 the experiment's first value (rate ``force_rate_Nm_s``; skipped when the
                 spring torque is there already, e.g. zero force in free space), held until within
                 ``force_tol_Nm`` RMS over ``settle_s`` (an environment such as a
                 hand may keep moving the link: the mean error counts, not each sample)
run        5     the experiment's own controller and reference; its clock starts here
failed     6     the approach could not finish (no settling, no contact): the stack holds
                 the link where it is; the experiment does not start
=========  ====  ========================================================================

Contact speed (derivation, docs/derivations.md): a link of inertia J_l hitting an
environment of stiffness k_e at speed v is stopped within a quarter period of
√(k_e/J_l); its kinetic energy ½J_l v² becomes ½F²/k_e, so the peak contact torque is
F = v·√(k_e·J_l).  The approach moves towards contact at v = F_max/√(k_e·J_l) with
``impact_force_max_Nm`` and the stiffest environment expected (``contact_stiffness_Nm_rad``);
the spring in series only lowers the peak (the motor side is decoupled during the impact).

Pure computation: no I/O, no clocks; time is the loop time passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .params import NominalModel, ParameterError
from .references import _SMOOTH9, Constant, Derivs, Reference, smoothstep9

__all__ = [
    "PHASES",
    "PHASE_CODES",
    "Approach",
    "ApproachSettings",
    "Move",
    "SMOOTHSTEP9_PEAKS",
]

PHASES = ("idle", "move", "settle", "contact", "force", "run", "failed")
PHASE_CODES = {name: i for i, name in enumerate(PHASES)}


def _peaks() -> tuple[float, float, float]:
    """max |S'|, |S''|, |S'''| of the degree-9 smooth step on [0, 1]: the largest value at
    the ends and at the real roots in [0, 1] of the next derivative."""
    import numpy as np

    out = []
    for k in (1, 2, 3):
        p = np.polynomial.Polynomial(_SMOOTH9[k])
        xs = [0.0, 1.0] + [float(r.real) for r in p.deriv().roots() if abs(r.imag) < 1e-9 and 0 <= r.real <= 1]
        out.append(max(abs(float(p(x))) for x in xs))
    return out[0], out[1], out[2]


SMOOTHSTEP9_PEAKS: tuple[float, float, float] = _peaks()
"""(max S', max |S''|, max |S'''|) of the degree-9 smooth step: ≈ (2.461, 9.372, 78.75)."""

# ∫₀ˣ S: the antiderivative's coefficients (lowest power first); ∫₀¹ S = ½ by symmetry
_SMOOTH9_INT = [0.0] + [c / (i + 1) for i, c in enumerate(_SMOOTH9[0])]


@dataclass(frozen=True)
class ApproachSettings:
    """How an experiment is started (all limits link side).

    The defaults move the link 1 rad in about 1.6 s with a peak acceleration torque of
    (J_m + J_l)·a_max ≈ 0.01 N·m on the default actuator, and touch a 10⁴ N·m/rad wall
    at 0.5 rad/s.
    """

    enabled: bool = True  #: False: experiments start at once (only where the actuator is already there)
    v_max_rad_s: float = 1.0  #: peak link velocity of the approach move, rad/s
    a_max_rad_s2: float = 4.0  #: peak link acceleration, rad/s²
    j_max_rad_s3: float = 40.0  #: peak link jerk, rad/s³
    position_tol_rad: float = 0.005  #: settled: RMS of q − start over ``settle_s`` below this, rad
    velocity_tol_rad_s: float = 0.05  #: settled: mean |q̇| over ``settle_s`` below this, rad/s
    force_tol_Nm: float = 0.05  #: settled (force): RMS of τ_s − start over ``settle_s`` below this, N·m
    settle_s: float = 0.2  #: settled for this long, s
    settle_timeout_s: float = 5.0  #: not settled this long after the move's end: failed, s
    force_rate_Nm_s: float = 10.0  #: peak rate of the force reference's move, N·m/s
    contact_force_Nm: float = 0.3  #: spring-torque rise that means contact, N·m
    impact_force_max_Nm: float = 2.0  #: peak contact torque allowed at the impact, N·m
    contact_stiffness_Nm_rad: float = 1.0e4  #: stiffest environment expected, N·m/rad
    contact_travel_max_rad: float = 2.0  #: no contact within this travel: failed, rad
    engage_rate_Nm_s: float = 100.0  #: torque-rate limit while a controller engages, N·m/s
    engage_s: float = 0.05  #: how long the rate limit holds after an engagement, s

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ParameterError(f"ApproachSettings.enabled must be true or false, got {self.enabled!r}")
        for name, v in self.__dict__.items():
            if name == "enabled":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterError(f"ApproachSettings.{name} must be a finite number, got {v!r}")
            if name == "engage_s":
                if not 0.0 <= v <= 1.0:
                    raise ParameterError(f"ApproachSettings.engage_s must be in [0, 1] s, got {v!r}")
            elif v <= 0:
                raise ParameterError(f"ApproachSettings.{name} must be > 0, got {v!r}")
        if self.contact_force_Nm >= self.impact_force_max_Nm:
            raise ParameterError("ApproachSettings.contact_force_Nm must be below impact_force_max_Nm")

    def contact_speed_rad_s(self, nominal: NominalModel) -> float:
        """Speed towards the contact, rad/s: F_max/√(k_e·J_l), at most ``v_max_rad_s``."""
        return min(self.v_max_rad_s,
                   self.impact_force_max_Nm / math.sqrt(self.contact_stiffness_Nm_rad * nominal.J_l))


class Move(Reference):
    """A point-to-point move from ``start`` to ``end`` (rad, or N·m for a force) beginning
    at ``t0_s``: the velocity rises along a degree-9 smooth step to the cruise velocity,
    cruises and falls back, so velocity, acceleration and jerk are bounded and the 4th
    derivative the position controller feeds forward is continuous.

    The cruise velocity V = min(v_max, √(D·a_max/S'ₘ), (D²·j_max/S''ₘ)^⅓) and the ramp time
    Tₐ = max(V·S'ₘ/a_max, √(V·S''ₘ/j_max)) keep the peaks within the limits for any
    distance D (S'ₘ, S''ₘ: :data:`SMOOTHSTEP9_PEAKS`); the move lasts D/V + Tₐ.
    """

    kind = "move"

    def __init__(self, start: float, end: float, t0_s: float, v_max: float, a_max: float, j_max: float) -> None:
        self.start, self.end, self.t0_s = float(start), float(end), float(t0_s)
        d = abs(self.end - self.start)
        self.sign = 1.0 if self.end >= self.start else -1.0
        s1, s2, _ = SMOOTHSTEP9_PEAKS
        if d == 0.0:
            self.v, self.ta, self.duration_s = 0.0, 0.0, 0.0
            return
        v = min(v_max, math.sqrt(d * a_max / s1), (d * d * j_max / s2) ** (1.0 / 3.0))
        ta = max(v * s1 / a_max, math.sqrt(v * s2 / j_max))
        self.v, self.ta = v, ta
        self.duration_s = d / v + ta

    def _ramp(self, x: float) -> tuple[float, float, float, float, float]:
        """(∫S, S, S', S'', S''') at x (x in ramp times; clamped outside [0, 1])."""
        if x <= 0.0:
            return (0.0, 0.0, 0.0, 0.0, 0.0)
        if x >= 1.0:
            return (0.5 + (x - 1.0), 1.0, 0.0, 0.0, 0.0)
        i = 0.0
        for a in reversed(_SMOOTH9_INT):
            i = i * x + a
        s = smoothstep9(x)
        return (i, s[0], s[1], s[2], s[3])

    def at(self, t_s: float) -> Derivs:
        if self.v == 0.0:
            return (self.end, 0.0, 0.0, 0.0, 0.0)
        t = t_s - self.t0_s
        if t >= self.duration_s:
            return (self.end, 0.0, 0.0, 0.0, 0.0)
        if t <= 0.0:
            return (self.start, 0.0, 0.0, 0.0, 0.0)
        ta, v = self.ta, self.v
        up = self._ramp(t / ta)
        down = self._ramp((t - (self.duration_s - ta)) / ta)
        sg = self.sign * v
        return (
            self.start + sg * ta * (up[0] - down[0]),
            sg * (up[1] - down[1]),
            sg * (up[2] - down[2]) / ta,
            sg * (up[3] - down[3]) / ta**2,
            sg * (up[4] - down[4]) / ta**3,
        )

    def to_dict(self) -> dict:
        return {"type": "move", "start": self.start, "end": self.end, "duration_s": self.duration_s}


class Approach:
    """The approach to one experiment's start, ticked by the loop (see the module doc).

    Args:
        settings: the limits.
        nominal: the controller's nominal model (J_l for the contact speed).
        mode: the experiment's mode, "position" or "force".
        t_s: the loop time of the first tick, s.
        q_rad, tau_s_Nm: the link angle and the measured spring torque at that tick.
        start_position_rad: where the link must be before the experiment starts (position
            experiments: the reference's start; force experiments: a start position to move
            to first, or None to stay where the link is).
        start_force_Nm: force experiments: the force reference's first value, N·m.
        q_limits_rad: (min, max) link angles the approach must stay inside, rad.
    """

    def __init__(self, settings: ApproachSettings, nominal: NominalModel, mode: str, t_s: float, q_rad: float,
                 tau_s_Nm: float, *, start_position_rad: float | None = None, start_force_Nm: float = 0.0,
                 q_limits_rad: tuple[float, float] = (-math.inf, math.inf)) -> None:
        if mode not in ("position", "force"):
            raise ParameterError(f"an approach is for position or force experiments, not {mode!r}")
        self.settings = settings
        self.mode = mode
        self.nominal = nominal
        self.q_limits = q_limits_rad
        self.start_force_Nm = float(start_force_Nm)
        self.needs_contact = mode == "force" and abs(self.start_force_Nm) > settings.contact_force_Nm
        self.error = ""
        self.phase = "idle"
        self.progress = 0.0
        self.t_start_s = t_s
        self._window_t0: float | None = None
        self._window_sq, self._window_n, self._window_q0 = 0.0, 0, q_rad
        self._last_rms, self._last_v = math.nan, math.nan
        self._deadline_s = math.inf
        self._tau_contact0 = tau_s_Nm
        self._q_contact0 = q_rad
        self.reference: Reference = Constant(q_rad)  #: the reference the stack follows now
        self.stack_mode = "position"  #: the mode the stack runs in now
        self.changed = True  #: the loop must hand ``reference``/``stack_mode`` to the stack
        self.target = q_rad if start_position_rad is None else float(start_position_rad)
        if self.needs_contact:
            # first brought to rest where it is (a swinging link's spring torque would look
            # like a contact), then towards the contact
            self.target = q_rad
            self._begin_move(t_s, q_rad)
        elif mode == "position" or start_position_rad is not None:
            self._begin_move(t_s, q_rad)
        else:
            self._begin_force(t_s, tau_s_Nm)

    # -- phase entries -------------------------------------------------------------------
    def _begin_move(self, t_s: float, q_rad: float) -> None:
        s = self.settings
        lo, hi = self.q_limits
        if not lo <= self.target <= hi:
            self._fail(t_s, q_rad, f"the start {self.target:.3f} rad is outside the position limits [{lo}, {hi}] rad")
            return
        self.phase, self.stack_mode, self.changed = "move", "position", True
        self.reference = Move(q_rad, self.target, t_s, s.v_max_rad_s, s.a_max_rad_s2, s.j_max_rad_s3)
        self._phase_t0 = t_s
        self._deadline_s = t_s + self.reference.duration_s + s.settle_timeout_s

    def _begin_contact(self, t_s: float, q_rad: float, tau_s_Nm: float) -> None:
        s = self.settings
        direction = 1.0 if self.start_force_Nm > 0 else -1.0  # a pushing spring torque needs a wall on that side
        lo, hi = self.q_limits
        margin = 0.05
        end = q_rad + direction * s.contact_travel_max_rad
        end = min(max(end, lo + margin), hi - margin)
        v = s.contact_speed_rad_s(self.nominal)
        self.phase, self.stack_mode, self.changed = "contact", "position", True
        self.reference = Move(q_rad, end, t_s, v, s.a_max_rad_s2, s.j_max_rad_s3)
        self._phase_t0 = t_s
        self._tau_contact0 = tau_s_Nm
        self._q_contact0 = q_rad
        self._contact_dir = direction

    def _begin_force(self, t_s: float, tau_s_Nm: float) -> None:
        s = self.settings
        r = s.force_rate_Nm_s
        self.phase, self.stack_mode, self.changed = "force", "force", True
        self.reference = Move(tau_s_Nm, self.start_force_Nm, t_s, r, 10.0 * r, 100.0 * r)
        self._phase_t0 = t_s
        self._window_t0 = None
        self._deadline_s = t_s + self.reference.duration_s + s.settle_timeout_s

    def _fail(self, t_s: float, q_rad: float, why: str) -> None:
        self.phase, self.error = "failed", why
        self.stack_mode, self.reference, self.changed = "position", Constant(q_rad), True

    # -- the tick ------------------------------------------------------------------------
    def update(self, t_s: float, q_rad: float, q_dot_rad_s: float, tau_s_Nm: float) -> bool:
        """Advance by one tick with this tick's measurements (link angle, rad; filtered link
        velocity, rad/s; spring torque, N·m).  True when the experiment may start now.
        ``changed`` is set when ``reference``/``stack_mode`` must be handed to the stack."""
        s = self.settings
        ph = self.phase
        if ph in ("move", "settle"):
            move = self.reference
            dur = move.duration_s
            self.progress = 1.0 if dur <= 0 else min(1.0, (t_s - self._phase_t0) / dur)
            if t_s - self._phase_t0 < dur:
                return False
            self.phase = "settle"
            done = self._window(t_s, q_rad - self.target, q_rad)
            if done is not None:
                rms, mean_v = done
                self._last_rms, self._last_v = rms, mean_v
            if done is not None and rms <= s.position_tol_rad and abs(mean_v) <= s.velocity_tol_rad_s:
                if self.needs_contact:
                    self._begin_contact(t_s, q_rad, tau_s_Nm)
                    return False
                if self.mode == "position" or abs(tau_s_Nm - self.start_force_Nm) <= s.force_tol_Nm:
                    # at rest at the start with the force already there (e.g. zero force in
                    # free space): the force controller takes over at the experiment's start,
                    # from rest, as on a reset simulator
                    self.phase, self.progress = "run", 1.0
                    return True
                self._begin_force(t_s, tau_s_Nm)
            elif t_s > self._deadline_s:
                self._fail(t_s, q_rad, f"the link did not settle at {self.target:.4f} rad within "
                                       f"{s.settle_timeout_s:g} s: RMS error {self._last_rms:.4f} rad and mean "
                                       f"velocity {self._last_v:+.3f} rad/s over {s.settle_s:g} s (tolerances "
                                       f"{s.position_tol_rad:g} rad, {s.velocity_tol_rad_s:g} rad/s; now "
                                       f"{q_rad - self.target:+.4f} rad, {q_dot_rad_s:+.3f} rad/s)")
            return False
        if ph == "contact":
            move = self.reference
            self.progress = min(1.0, abs(q_rad - self._q_contact0) / s.contact_travel_max_rad)
            if (tau_s_Nm - self._tau_contact0) * self._contact_dir >= s.contact_force_Nm:
                self.target = q_rad
                self._begin_force(t_s, tau_s_Nm)
            elif t_s - self._phase_t0 >= move.duration_s + s.settle_s:
                rise = (tau_s_Nm - self._tau_contact0) * self._contact_dir
                self._fail(t_s, q_rad, f"no contact within {abs(move.end - move.start):.3f} rad of travel "
                                       f"(spring torque rose by {rise:.3f} N·m, contact at {s.contact_force_Nm:g})")
            return False
        if ph == "force":
            move = self.reference
            dur = move.duration_s
            self.progress = 1.0 if dur <= 0 else min(1.0, (t_s - self._phase_t0) / dur)
            if t_s - self._phase_t0 < dur:
                return False
            done = self._window(t_s, tau_s_Nm - self.start_force_Nm, q_rad)
            if done is not None:
                self._last_rms = done[0]
                if done[0] <= s.force_tol_Nm:
                    self.phase, self.progress = "run", 1.0
                    return True
            if t_s > self._deadline_s:
                self._fail(t_s, q_rad, f"the spring torque did not settle at {self.start_force_Nm:.3f} N·m within "
                                       f"{s.settle_timeout_s:g} s: RMS error {self._last_rms:.3f} N·m over "
                                       f"{s.settle_s:g} s (tolerance {s.force_tol_Nm:g})")
            return False
        return ph == "run"

    def _window(self, t_s: float, e: float, q_rad: float) -> tuple[float, float] | None:
        """Accumulate the error ``e`` over consecutive windows of ``settle_s``; at a window's
        end return (RMS error, mean link velocity over the window in rad/s), else None.
        Means, not samples: a held link toggles between two encoder counts, and the filtered
        velocity of that toggling spikes well above any sensible tolerance."""
        if self._window_t0 is None:
            self._window_t0, self._window_sq, self._window_n, self._window_q0 = t_s, 0.0, 0, q_rad
        self._window_sq += e * e
        self._window_n += 1
        span = t_s - self._window_t0
        if span < self.settings.settle_s - 1e-12:
            return None
        self._window_t0 = None
        return math.sqrt(self._window_sq / self._window_n), (q_rad - self._window_q0) / max(span, 1e-12)

    def describe(self) -> dict:
        """Phase, progress (0–1 of the current phase), target and error, for the status."""
        return {"phase": self.phase, "progress": round(self.progress, 4), "target": self.target,
                "start_force_Nm": self.start_force_Nm if self.mode == "force" else None,
                "needs_contact": self.needs_contact, "error": self.error}
