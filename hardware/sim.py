"""The simulator backend: the control_core plant, environment, encoders and injected
disturbances behind the :class:`~hardware.base.Backend` interface, at any tick rate.

Time advances by one tick per :meth:`read` (the torque written since the previous read is
held over it), so the simulated physics does not depend on how punctual the loop is: a late
tick is late on the wall clock only.  After a safe stop the plant keeps moving with zero
torque (a weight falls), as a real actuator would.

Simulator-only controls (:class:`~hardware.base.SimulatorControls`, which
:meth:`SimBackend.simulator` returns; the loop calls them between ticks): :meth:`set_plant`,
:meth:`set_environment`, :meth:`inject` / :meth:`clear_disturbances`, :meth:`set_human_hold`,
:meth:`reset_state`.  Injected disturbances are given in *backend time*; ``inject`` takes
times relative to now.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from control_core.disturbances import Disturbance, DisturbanceSet, Shifted, disturbance_from_dict
from control_core.params import PlantParams, SensorParams
from control_core.plant import Environment, FreeMotion, Human, Plant
from control_core.scenario import environment_from_dict
from control_core.sensors import quantize
from hardware.base import Backend, BackendOption, Feedback, SimulatorControls, json_object

__all__ = ["SIM_OPTIONS", "SimBackend"]

SIM_OPTIONS = (
    BackendOption("q0_rad", float, "initial link angle, rad", default=0.0, flag="--sim-q0-rad", metavar="RAD"),
    BackendOption("environment", json_object,
                  'environment at start, JSON: {"type": "wall", "q_wall_rad": 0.1}, {"type": "human", ...} '
                  "(default: free motion)", flag="--sim-environment", metavar="JSON"),
)
"""The simulator's command-line options (the emulated CAN backend takes them too)."""


class SimBackend(Backend, SimulatorControls):
    """Simulated SEA.

    Parameters: ``plant`` (true plant), ``sensors`` (encoder resolutions), ``tick_rate_hz``,
    ``environment`` (JSON form or an :class:`Environment`), ``q0_rad`` initial link angle.
    """

    name = "sim"
    options = SIM_OPTIONS

    def __init__(self, *, plant: PlantParams | None = None, sensors: SensorParams | None = None,
                 tick_rate_hz: float = 2000.0, environment: dict | Environment | None = None,
                 q0_rad: float = 0.0) -> None:
        super().__init__()
        if not (math.isfinite(tick_rate_hz) and tick_rate_hz > 0):
            raise ValueError(f"tick_rate_hz must be > 0, got {tick_rate_hz!r}")
        self.dt_s = 1.0 / tick_rate_hz
        self._plant_params = plant or PlantParams()
        self.sensors = sensors or SensorParams()
        env = environment if isinstance(environment, Environment) else environment_from_dict(environment)
        self.plant = Plant(self._plant_params, self.dt_s, env, q0_rad=q0_rad)
        self.disturbances = DisturbanceSet()
        self._tau = 0.0
        self._ticks = 0
        self._first = True
        self.tau_dis_Nm = 0.0
        self._env_before_hold: Environment | None = None

    # -- Backend hooks ----------------------------------------------------------------
    def _open(self) -> None:
        self._tau = 0.0
        self._first = True

    def _read(self) -> Feedback:
        p = self.plant
        if self._first:
            self._first = False
        else:
            t = p.t_s
            self.tau_dis_Nm = self.disturbances.torque_Nm(t)
            p.step(self._tau, self.tau_dis_Nm)
            self._ticks += 1
        s = self.sensors
        pp = self._plant_params
        return Feedback(
            t_s=p.t_s,
            q_rad=quantize(p.q, s.link_resolution_rad),
            theta_rad=quantize(p.th, s.motor_resolution_rad),
            q_true_rad=p.q,
            theta_true_rad=p.th,
            tau_s_true_Nm=pp.k * (p.th - p.q) + pp.b_s * (p.thd - p.qd),
            tau_dis_Nm=self.tau_dis_Nm,
            tau_env_Nm=p.tau_env_Nm,
        )

    def _write(self, tau_m_Nm: float) -> None:
        self._tau = tau_m_Nm

    def _safe_stop(self) -> None:
        self._tau = 0.0

    def _close(self) -> None:
        self._tau = 0.0

    # -- simulator controls -------------------------------------------------------------
    def simulator(self) -> SimBackend:
        """This backend: it is its own simulator."""
        return self

    @property
    def plant_params(self) -> PlantParams:
        """The true plant's parameters."""
        return self._plant_params

    @property
    def applied_torque_Nm(self) -> float:
        """The motor torque the simulated driver applies now (0 after a safe stop), N·m."""
        return self._tau

    @property
    def t_s(self) -> float:
        """Backend (simulated) time, s."""
        return self.plant.t_s

    def make_plant(self, params: PlantParams) -> Plant:
        """Build (not install) a plant with ``params`` for this tick rate; the costly part of
        :meth:`set_plant`, safe to call outside the control tick."""
        return Plant(params, self.dt_s, self.plant.environment)

    def set_plant(self, params: PlantParams | Plant) -> None:
        """Replace the true plant (e.g. the weight on/off), keeping the state and time."""
        new = params if isinstance(params, Plant) else self.make_plant(params)
        old = self.plant
        new.q, new.qd, new.th, new.thd = old.state
        new.t_s = old.t_s
        new.environment = old.environment
        self._plant_params = new.params
        self.plant = new

    def set_weight(self, weight_kg: float) -> None:
        """Attach (``> 0``) or remove (0) the link weight, kg."""
        self.set_plant(replace(self.plant_params, weight_kg=float(weight_kg)))

    def set_environment(self, env: dict | Environment) -> None:
        """Free motion, a wall or a human (JSON form, see ``environment_from_dict``)."""
        self.plant.environment = env if isinstance(env, Environment) else environment_from_dict(env)
        self._env_before_hold = None

    def set_human_hold(self, q_rad: float | None) -> None:
        """Hold the human's hand at ``q_rad`` (a dragged handle); ``None`` releases it.

        With a human environment the hold replaces its moving target until released.  With
        any other environment (free motion, a wall) a hand is added for the hold and removed
        on release, giving the previous environment back."""
        env = self.plant.environment
        if q_rad is None:
            if isinstance(env, Human):
                env.hold_rad = None
                if self._env_before_hold is not None:
                    self.plant.environment = self._env_before_hold
            self._env_before_hold = None
            return
        if not isinstance(env, Human):
            self._env_before_hold = env
            env = Human(amplitudes_rad=(), frequencies_hz=(), phases_rad=())
            self.plant.environment = env
        env.hold_rad = float(q_rad)

    def inject(self, spec: dict[str, Any] | Disturbance, *, relative: bool = True) -> Disturbance:
        """Add a disturbance (JSON form or object); its times count from now unless
        ``relative`` is False.  Returns the installed disturbance."""
        d = spec if isinstance(spec, Disturbance) else disturbance_from_dict(dict(spec))
        if relative:
            d = Shifted(d, self.plant.t_s)
        self.disturbances.items.append(d)
        return d

    def clear_disturbances(self) -> None:
        """Remove every injected disturbance."""
        self.disturbances = DisturbanceSet()

    def reset_state(self, q0_rad: float = 0.0) -> None:
        """Put the actuator at rest at ``q0_rad`` (motor at the static equilibrium); the next
        :meth:`read` returns this state itself (like the first sample of ``simulate``)."""
        self.plant.reset(q0_rad)
        self._tau = 0.0
        self._first = True

    def describe(self) -> dict[str, Any]:
        """Simulator state for the API: plant, environment, disturbances, time."""
        env = self.plant.environment
        return {
            "t_s": self.plant.t_s,
            "weight_kg": self.plant_params.weight_kg,
            "environment": env.describe() if not isinstance(env, FreeMotion) else {"type": "free"},
            "disturbances": [d.to_dict() for d in self.disturbances.items],
        }
