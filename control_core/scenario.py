"""Scenarios (an experiment's full configuration), the closed-loop simulation, and the
paper's experiments as presets (ERRATA.md, "The paper's scenarios").

A :class:`Scenario` is plain data (JSON-able): mode, reference, controller and plant
parameters, environment, disturbances, a ρ schedule, duration and the metrics window.
:func:`simulate` runs it faster than real time and returns a :class:`SimResult`, whose
``metrics()`` are the names of ``metrics.METRIC_NAMES``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .controllers import ControlStack
from .disturbances import DisturbanceSet, disturbance_from_dict
from .metrics import compute_metrics
from .params import ControllerConfig, ParameterError, PlantParams, PositionGains, flatten, with_updates
from .plant import Environment, FreeMotion, Human, Plant, Wall
from .references import Reference, reference_from_dict
from .sensors import quantize

__all__ = ["Scenario", "SimResult", "simulate", "PRESETS", "get_preset", "apply_settings", "ALIASES",
           "environment_from_dict", "RhoSchedule"]


def environment_from_dict(d: dict[str, Any] | None) -> Environment:
    """``{"type": "free" | "wall" | "human", ...}`` → an :class:`Environment`."""
    if not d or d.get("type", "free") == "free":
        return FreeMotion()
    args = {k: v for k, v in d.items() if k != "type"}
    kind = d["type"]
    try:
        if kind == "wall":
            return Wall(**args)
        if kind == "human":
            for key in ("amplitudes_rad", "frequencies_hz", "phases_rad"):
                if key in args:
                    args[key] = tuple(float(x) for x in args[key])
            return Human(**args)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"bad fields for a {kind!r} environment: {exc}") from None
    raise ParameterError(f"unknown environment type {kind!r}; known: free, wall, human")


RhoSchedule = tuple[tuple[float, float], ...]


def _schedule_value(schedule: RhoSchedule, t_s: float) -> float:
    """Piecewise-linear factor through ``(t_s, factor)`` points, held outside them."""
    if not schedule:
        return 1.0
    if t_s <= schedule[0][0]:
        return schedule[0][1]
    for (t0, v0), (t1, v1) in zip(schedule, schedule[1:]):
        if t_s < t1:
            return v0 + (v1 - v0) * (t_s - t0) / (t1 - t0)
    return schedule[-1][1]


@dataclass(frozen=True)
class Scenario:
    """One experiment.  ``reference`` is rad (position) or N·m (force), JSON form."""

    name: str = "custom"
    mode: str = "position"
    reference: dict = field(default_factory=lambda: {"type": "sine", "amplitude": 0.1592, "frequency_hz": 1.0})
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    plant: PlantParams = field(default_factory=PlantParams)
    environment: dict = field(default_factory=lambda: {"type": "free"})
    disturbances: tuple = ()
    rho_schedule: RhoSchedule = ()  #: ((t_s, factor), ...) multiplying ρ over time
    duration_s: float = 20.0
    window_s: tuple[float, float] | None = None  #: metrics window; default: the disturbances'
    q0_rad: float = 0.0
    description: str = ""
    claim: str = ""

    def __post_init__(self) -> None:
        if self.mode not in ("position", "force"):
            raise ParameterError(f"mode must be 'position' or 'force', got {self.mode!r}")
        if not (isinstance(self.duration_s, (int, float)) and 0 < self.duration_s <= 3600):
            raise ParameterError(f"duration_s must be in (0, 3600], got {self.duration_s!r}")

    # -- builders ---------------------------------------------------------------------
    def build_reference(self) -> Reference:
        return reference_from_dict(self.reference)

    def build_disturbances(self) -> DisturbanceSet:
        return DisturbanceSet([disturbance_from_dict(d) for d in self.disturbances])

    def build_environment(self) -> Environment:
        return environment_from_dict(self.environment)

    def metrics_window(self) -> tuple[float, float] | None:
        if self.window_s is not None:
            return tuple(self.window_s)  # type: ignore[return-value]
        return self.build_disturbances().window_s

    def step_info(self) -> dict[str, float] | None:
        r = self.reference
        if r.get("type") == "step":
            y0 = float(r.get("initial", 0.0))
            return {"t_s": float(r.get("t0_s", 0.0)), "y0": y0, "y1": y0 + float(r["amplitude"])}
        return None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "mode": self.mode, "reference": self.reference,
            "controller": flatten(self.controller), "plant": flatten(self.plant),
            "environment": self.environment, "disturbances": list(self.disturbances),
            "rho_schedule": [list(p) for p in self.rho_schedule], "duration_s": self.duration_s,
            "window_s": list(self.window_s) if self.window_s else None, "q0_rad": self.q0_rad,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Scenario:
        """Inverse of :meth:`to_dict`; missing keys take the defaults.  ``controller`` and
        ``plant`` are flat dotted-name dicts (as ``to_dict`` writes them).  Raises
        :class:`ParameterError` naming the bad field."""
        if not isinstance(d, dict):
            raise ParameterError("a scenario must be an object")
        known = {"name", "mode", "reference", "controller", "plant", "environment", "disturbances", "rho_schedule",
                 "duration_s", "window_s", "q0_rad", "description", "claim"}
        extra = set(d) - known
        if extra:
            raise ParameterError(f"unknown scenario fields {sorted(extra)}; known: {sorted(known)}")
        ctrl = d.get("controller") or {}
        plant = d.get("plant") or {}
        if not isinstance(ctrl, dict) or not isinstance(plant, dict):
            raise ParameterError("controller and plant must be objects of dotted name: value")
        kwargs: dict[str, Any] = {}
        for key in ("name", "mode", "description", "claim"):
            if key in d:
                kwargs[key] = str(d[key])
        for key in ("reference", "environment"):
            if key in d:
                if not isinstance(d[key], dict):
                    raise ParameterError(f"{key} must be an object")
                kwargs[key] = dict(d[key])
        if "disturbances" in d:
            if not isinstance(d["disturbances"], list) or not all(isinstance(x, dict) for x in d["disturbances"]):
                raise ParameterError("disturbances must be a list of objects")
            kwargs["disturbances"] = tuple(dict(x) for x in d["disturbances"])
        if d.get("rho_schedule"):
            try:
                kwargs["rho_schedule"] = tuple((float(t), float(f)) for t, f in d["rho_schedule"])
            except (TypeError, ValueError):
                raise ParameterError("rho_schedule must be a list of [t_s, factor]") from None
        for key in ("duration_s", "q0_rad"):
            if key in d:
                try:
                    kwargs[key] = float(d[key])
                except (TypeError, ValueError):
                    raise ParameterError(f"{key} must be a number") from None
        if d.get("window_s") is not None:
            w = d["window_s"]
            if not (isinstance(w, (list, tuple)) and len(w) == 2):
                raise ParameterError("window_s must be [t0_s, t1_s]")
            kwargs["window_s"] = (float(w[0]), float(w[1]))
        base = cls(**kwargs)
        out = replace(base, controller=with_updates(ControllerConfig(), ctrl) if ctrl else base.controller,
                      plant=with_updates(PlantParams(), plant) if plant else base.plant)
        return apply_settings(out, {})  # validates the JSON parts

    def params(self) -> dict[str, Any]:
        """Flat dotted-name view of every settable parameter."""
        out: dict[str, Any] = {"mode": self.mode, "duration_s": self.duration_s, "q0_rad": self.q0_rad}
        out.update({f"controller.{k}": v for k, v in flatten(self.controller).items()})
        out.update({f"plant.{k}": v for k, v in flatten(self.plant).items()})
        out.update({f"reference.{k}": v for k, v in self.reference.items() if k != "type"})
        out.update({f"environment.{k}": v for k, v in self.environment.items() if k != "type"})
        for i, d in enumerate(self.disturbances):
            out.update({f"disturbances.{i}.{k}": v for k, v in d.items() if k != "type"})
        return out


#: Short names accepted by ``--set`` (and the sweep); the mode picks position/force gains.
ALIASES: dict[str, Callable[[Scenario], str]] = {
    "rho": lambda s: f"controller.{s.mode}.rho_Nm",
    "epsilon": lambda s: f"controller.{s.mode}.epsilon_rad",
    "switching": lambda s: f"controller.{s.mode}.switching",
    "rho_rate": lambda s: f"controller.{s.mode}.rho_rate_Nm_s",
    "g_smc": lambda s: "controller.position.g_smc_rad_s",
    "c0_force": lambda s: "controller.force.c0_rad_s",
    "variant": lambda s: "controller.position.variant",
    "g_dob": lambda s: "controller.observer.g_dob_rad_s",
    "g_force_dob": lambda s: "controller.observer.g_force_dob_rad_s",
    "link_filter": lambda s: "controller.sensors.link_filter_rad_s",
    "link_filter_sections": lambda s: "controller.sensors.link_filter_sections",
    "quantize": lambda s: "controller.sensors.quantize",
    "weight_kg": lambda s: "plant.weight_kg",
    "substeps": lambda s: "plant.substeps",
    "tick_rate_hz": lambda s: "controller.tick_rate_hz",
}


def apply_settings(scn: Scenario, settings: dict[str, Any]) -> Scenario:
    """A copy of ``scn`` with dotted-name (or alias) settings applied; all or nothing.

    Raises :class:`ParameterError` naming the first bad setting.
    """
    ctrl: dict[str, Any] = {}
    plant: dict[str, Any] = {}
    top: dict[str, Any] = {}
    ref = dict(scn.reference)
    env = dict(scn.environment)
    dist = [dict(d) for d in scn.disturbances]
    for key, value in settings.items():
        name = ALIASES[key](scn) if key in ALIASES else key
        head, _, rest = name.partition(".")
        if head == "controller" and rest:
            ctrl[rest] = value
        elif head == "plant" and rest:
            plant[rest] = value
        elif head == "reference" and rest:
            ref[rest] = _number_or_str(value)
        elif head == "environment" and rest:
            env[rest] = _number_or_str(value)
        elif head == "disturbances" and rest:
            idx, _, sub = rest.partition(".")
            if not idx.isdigit() or int(idx) >= len(dist) or not sub:
                raise ParameterError(f"no disturbance setting {key!r} (have {len(dist)} disturbances)")
            dist[int(idx)][sub] = _number_or_str(value)
        elif name in ("duration_s", "q0_rad"):
            try:
                top[name] = float(value)
            except (TypeError, ValueError):
                raise ParameterError(f"{name} must be a number, got {value!r}") from None
        elif name == "mode":
            top[name] = str(value)
        else:
            known = ", ".join(sorted(list(ALIASES) + list(scn.params())))
            raise ParameterError(f"unknown setting {key!r}; known: {known}")
    # sensors.reduction must follow plant-independent keys; keep the controller's tau limit in step
    new_ctrl = with_updates(scn.controller, ctrl) if ctrl else scn.controller
    new_plant = with_updates(scn.plant, plant) if plant else scn.plant
    out = replace(scn, controller=new_ctrl, plant=new_plant, reference=ref, environment=env,
                  disturbances=tuple(dist), **top)
    # validate the JSON parts now, so a bad value fails here and not mid-run
    try:
        out.build_reference()
        out.build_environment()
        out.build_disturbances()
    except ParameterError:
        raise
    except (TypeError, ValueError) as exc:
        raise ParameterError(str(exc)) from exc
    return out


def _number_or_str(v: Any) -> Any:
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


@dataclass
class SimResult:
    """Arrays of one run (one entry per control tick) and the scenario that made them."""

    scenario: Scenario
    signals: dict[str, np.ndarray]

    @property
    def t(self) -> np.ndarray:
        return self.signals["t_s"]

    def error(self) -> np.ndarray:
        """Reference minus the true response: rad (position) or N·m (force)."""
        s = self.signals
        if self.scenario.mode == "position":
            return s["ref"] - s["q_true_rad"]
        return s["ref"] - s["tau_s_true_Nm"]

    def response(self) -> np.ndarray:
        s = self.signals
        return s["q_true_rad"] if self.scenario.mode == "position" else s["tau_s_true_Nm"]

    def metrics(self, t_start_s: float = 1.0) -> dict[str, float]:
        s = self.signals
        scn = self.scenario
        return compute_metrics(s["t_s"], self.error(), s["tau_m_Nm"], s["saturated"],
                               fs_hz=scn.controller.tick_rate_hz, window_s=scn.metrics_window(),
                               t_start_s=t_start_s, step=scn.step_info(), response=self.response())


SIGNALS = ("t_s", "q_true_rad", "q_dot_true_rad_s", "theta_true_rad", "theta_dot_true_rad_s", "q_rad",
           "q_dot_rad_s", "theta_rad", "ref", "q_des_rad", "tau_s_true_Nm", "tau_s_des_Nm", "tau_m_Nm",
           "tau_cmd_Nm", "tau_dis_Nm", "tau_env_Nm", "d2_hat", "d2_dot_hat", "d2_ddot_hat", "d4_hat",
           "d_force_hat", "sigma", "saturated")


def simulate(scn: Scenario, duration_s: float | None = None,
             progress: Callable[[float], None] | None = None) -> SimResult:
    """Run ``scn`` closed loop (plant, encoders, controller) and return every tick.

    ``progress(fraction)`` is called about every 2 % of the run.
    """
    cfg = scn.controller
    T = cfg.dt_s
    dur = scn.duration_s if duration_s is None else float(duration_s)
    n = int(round(dur / T))
    plant = Plant(scn.plant, T, scn.build_environment(), q0_rad=scn.q0_rad)
    stack = ControlStack(cfg)
    ref = scn.build_reference()
    stack.set_reference(ref, kind=scn.mode, blend=False)
    stack.set_mode(scn.mode)
    dist = scn.build_disturbances()
    res_q, res_th = cfg.sensors.link_resolution_rad, cfg.sensors.motor_resolution_rad
    sched = scn.rho_schedule
    cols: dict[str, list] = {k: [] for k in SIGNALS}
    a = {k: cols[k].append for k in SIGNALS}
    out = stack.out
    every = max(1, n // 50)
    k_true = scn.plant.k
    bs = scn.plant.b_s
    for i in range(n):
        t = i * T
        if sched:
            stack.rho_scale = _schedule_value(sched, t)
        q_m = quantize(plant.q, res_q)
        th_m = quantize(plant.th, res_th)
        a["t_s"](t)
        a["q_true_rad"](plant.q)
        a["q_dot_true_rad_s"](plant.qd)
        a["theta_true_rad"](plant.th)
        a["theta_dot_true_rad_s"](plant.thd)
        a["tau_s_true_Nm"](k_true * (plant.th - plant.q) + bs * (plant.thd - plant.qd))
        tau = stack.step(t, q_m, th_m)
        td = dist.torque_Nm(t)
        applied = plant.step(tau, td)
        a["q_rad"](q_m)
        a["theta_rad"](th_m)
        a["q_dot_rad_s"](out.q_dot_rad_s)
        a["ref"](out.ref[0])
        a["q_des_rad"](out.q_des_rad)
        a["tau_s_des_Nm"](out.tau_s_des_Nm)
        a["tau_m_Nm"](applied)
        a["tau_cmd_Nm"](out.tau_cmd_Nm)
        a["tau_dis_Nm"](td)
        a["tau_env_Nm"](plant.tau_env_Nm)
        a["d2_hat"](out.d2)
        a["d2_dot_hat"](out.d2_dot)
        a["d2_ddot_hat"](out.d2_ddot)
        a["d4_hat"](out.d4)
        a["d_force_hat"](out.d_force)
        a["sigma"](out.sigma)
        a["saturated"](out.saturated)
        if progress is not None and i % every == 0:
            progress(i / n)
    if progress is not None:
        progress(1.0)
    signals = {k: np.asarray(v, dtype=bool if k == "saturated" else float) for k, v in cols.items()}
    return SimResult(scenario=scn if duration_s is None else replace(scn, duration_s=dur), signals=signals)


# -- presets ---------------------------------------------------------------------------

_SINE = {"type": "sine", "amplitude": 0.1592, "frequency_hz": 1.0}
_FORCE_PLANT = PlantParams(weight_kg=0.0)


def _random(t0: float, t1: float) -> dict:
    return {"type": "random", "t0_s": t0, "t1_s": t1, "rms_Nm": 0.2, "bandwidth_hz": 4.0, "edge_s": 0.25, "seed": 7}


def _pos(switching: str = "sgn", variant: str = "proposed", epsilon: float = 1e-3) -> ControllerConfig:
    return ControllerConfig(position=PositionGains(switching=switching, variant=variant, epsilon_rad=epsilon))


PRESETS: dict[str, Scenario] = {
    "fig4a": Scenario(
        name="fig4a", mode="position", reference=_SINE, controller=_pos(variant="conventional"),
        rho_schedule=((9.0, 1.0), (14.0, 20.0)), window_s=(9.0, 20.0),
        description="conventional SMC (mismatched disturbance ignored), weight on link, ρ raised ×20 over 9–14 s",
        claim="no tracking at low ρ; tracking with high chattering at high ρ"),
    "fig4b": Scenario(
        name="fig4b", mode="position", reference=_SINE, controller=_pos(), disturbances=(_random(10, 15),),
        description="proposed DOb + SMC (sgn), weight, random external torque 10–15 s",
        claim="accurate tracking, low chattering"),
    "fig4c": Scenario(
        name="fig4c", mode="position", reference={"type": "step", "amplitude": 0.1592, "t0_s": 1.0},
        controller=_pos(), disturbances=(_random(13, 19),),
        description="proposed DOb + SMC, step 0.1592 rad at 1 s, weight, random torque 13–19 s",
        claim="step tracked, disturbance rejected"),
    "fig5a": Scenario(
        name="fig5a", mode="position", reference=_SINE, controller=_pos("quasi", epsilon=0.1),
        disturbances=(_random(7, 14),),
        description="proposed, Quasi-SMC ε = 0.1 rad (on σ/c0), weight, random torque 7–14 s",
        claim="larger ε: worse accuracy, similar control fluctuation"),
    "fig5b": Scenario(
        name="fig5b", mode="position", reference=_SINE, controller=_pos("quasi", epsilon=1e-3),
        disturbances=(_random(7, 14),),
        description="proposed, Quasi-SMC ε = 0.001 rad (on σ/c0), weight, random torque 7–14 s",
        claim="smaller ε: better accuracy, similar control fluctuation"),
    "fig5c": Scenario(
        name="fig5c", mode="position", reference=_SINE, controller=_pos("continuous"),
        disturbances=(_random(7, 14),),
        description="proposed, Continuous-SMC (slope 40 N·m/s, anti-windup), weight, random torque 7–14 s",
        claim="better tracking than Quasi-SMC, noisier"),
    "fig6a": Scenario(
        name="fig6a", mode="force", reference={"type": "sine", "amplitude": 1.0, "frequency_hz": 1.0, "offset": 2.0},
        plant=_FORCE_PLANT, environment={"type": "wall", "q_wall_rad": 0.0},
        description="force control, 2 + sin(2πt) N·m, link in contact with a stiff wall",
        claim="accurate force tracking, no chattering"),
    "fig6b": Scenario(
        name="fig6b", mode="force", reference={"type": "step", "amplitude": 5.0, "t0_s": 1.0},
        plant=_FORCE_PLANT, environment={"type": "wall", "q_wall_rad": 0.1},
        description="force control, 5 N·m step at 1 s, link starts 0.1 rad from the wall",
        claim="regulation accurate; contact transient"),
    "fig6c": Scenario(
        name="fig6c", mode="force", reference={"type": "constant", "value": 0.0},
        plant=_FORCE_PLANT, environment={"type": "human"},
        description="zero-force control while a 'human' spring-damper pushes and pulls the link",
        claim="link moves freely, spring torque stays small"),
}


def get_preset(name: str) -> Scenario:
    """The preset ``name``; raises ``KeyError`` listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None
