"""The control process: read → observe → control → write at 2 kHz, one record per tick
into the shared-memory ring, commands from the command block.

Run it with ``sealab control`` (``sealab serve`` starts it too; the command line in
``server/cli/control.py`` parses the arguments and calls :func:`run_process`).  It owns the backend and
keeps running when the server dies or restarts.

Every tick (:meth:`ControlLoop.tick`)::

    wait for the deadline (sleep, then spin)      -> lateness
    apply a new command, if any (validated first, all or nothing)
    backend.read()                                -> encoder angles
    safety checks, ControlStack.step()            -> τ_m
    backend.write(τ_m)
    fill and commit the state record; ack the command

Starts (``control_core/approach.py``): every preset (unless a reset simulator), every entry
into position or force control and every new reference of the running mode goes through an
approach — a bounded move to the reference's start, a settle, for force the contact and a
force ramp — held by a quiet DOb + SMC; then the experiment's own controller engages
bumplessly (estimates carried on, torque-rate limited for ``engage_s``) and its clock starts
(``preset.t0_s``/``seq0`` in the status).  The record field ``phase`` marks every tick.  A
fault, an e-stop, ``disable`` or ``mode: idle`` stops an approach like any experiment.

Faults (bit values in :class:`Fault`) latch: the backend goes to its safe state (zero
torque), the mode drops to idle, and everything but ``clear_fault``/``estop`` is refused
until a ``clear_fault`` command.  A read that times out holds the last torque for that tick;
reads timing out for :data:`MAX_FEEDBACK_GAP_S` in a row latch BACKEND_TIMEOUT.  Any other exception from
the backend's read or write (a backend error, or a bug in the backend) latches BACKEND_IO;
one from the controller CONTROLLER_ERROR.

Commands are JSON objects: ``{"op": ...}`` or ``{"ops": [{"op": ...}, ...]}`` (applied
atomically: all ops are validated before any is applied).  Ops:

==================  ==========================================================================
op                  fields
==================  ==========================================================================
``mode``            ``mode``: idle | position | force
``params``          ``set``: {dotted ControllerConfig name: value} (e.g. ``position.rho_Nm``)
``safety``          ``set``: {SafetyLimits field: value}
``reference``       ``reference``: JSON reference; ``kind``: position | force (default: mode)
``preset``          ``name`` or ``scenario`` (a full ``Scenario.to_dict()``); ``settings`` (as
                    ``sealab sim --set``); ``reset`` (simulator: put the actuator at the
                    preset's start and start the experiment at once, as ``sealab sim``;
                    default: the simulator's ``resets_presets``, true for ``sim``, false for
                    an emulated device).  Without a reset (hardware, or ``reset: false``) the
                    experiment starts through its approach (below)
``approach``        ``set``: {ApproachSettings field: value} (``control_core/approach.py``)
``rho_schedule``    ``points``: [[t_s from now, factor], ...] (empty clears)
``enable``          re-arm a disabled backend
``disable``         zero torque (backend safe stop) without a fault
``estop``           latch the emergency-stop fault
``clear_fault``     clear latched faults (re-latches at once if the cause persists)
``identify``        ``spec``: an identification experiment (``IdentificationSpec.to_dict()``;
                    ``server/loop/excitation.py``), started through the approach like a preset
``nominal``         ``set``: {NominalModel field: value}: the controllers' nominal model (the
                    stack is rebuilt by the worker and swapped in)
``sim``             simulator only: ``action`` = weight (``weight_kg``) | inject
                    (``disturbance``, times relative to now) | clear_disturbances |
                    environment (``environment``) | human_hold (``q_rad`` or null) | reset
                    (``q0_rad``)
==================  ==========================================================================
"""

from __future__ import annotations

import collections
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

from control_core.approach import PHASE_CODES, Approach, ApproachSettings
from control_core.controllers import MODE_CODES, MODES, ControlStack
from control_core.params import ControllerConfig, ParameterError, SafetyLimits, flatten, with_updates
from control_core.references import Reference, reference_from_dict
from control_core.scenario import Scenario, _schedule_value, apply_settings, get_preset
from hardware import (
    Backend,
    BackendError,
    BackendIOError,
    BackendState,
    BackendTimeoutError,
    Feedback,
    SimulatorControls,
    backend_class,
)
from server.ipc.shm import CommandDecodeError, StateSegment
from server.loop import excitation as _excitation
from server.protocol.commands import ACK_INVALID, ACK_REFUSED, CommandError, Fault, fault_names
from server.protocol.layout import ACK_OK, WriterState, record_filler
from server.protocol.strict_json import json_safe as _json_clean
from server.rt import DEFAULT_SPIN_NS
from server.settings import DEFAULT_SHM_NAME, DEFAULT_TICK_RATE_HZ

_clock_ns = time.monotonic_ns
_fill_from_feedback = record_filler("feedback")  # the record fields taken from the backend's reading
_fill_from_out = record_filler("out")  # ... and from the controller's TickOutput

MAX_FEEDBACK_GAP_S = 0.020
"""Longest the loop holds the last torque without feedback, s: after this many ticks of
read timeouts in a row it latches BACKEND_TIMEOUT (40 ticks at 2 kHz; the CAN backend's own
``max_missed`` default, at which it raises BackendIOError first)."""

RHO_STATUS_PERIOD_S = 0.1
"""While a ρ schedule changes ``rho_scale``, the status is republished at most this often, s."""

LOOP_SWITCH_INTERVAL_S = 50e-6
"""The interpreter's GIL switch interval while the loop runs, s (default 5 ms): a thread of
the process that holds the GIL when the loop wakes (command worker, emulated CAN device)
gives it back within this time."""

__all__ = ["ACK_INVALID", "ACK_REFUSED", "CommandError", "ControlLoop", "DEFAULT_SHM_NAME", "Fault", "build_backend",
           "fault_names", "run_process"]

class ControlLoop:
    """The loop's state and one :meth:`tick`; :meth:`run` paces it in real time.

    ``backend`` must be open; ``segment`` is the writer side of the shared memory.
    """

    def __init__(self, backend: Backend, segment: StateSegment, *, config: ControllerConfig | None = None,
                 safety: SafetyLimits | None = None, tick_rate_hz: float = 2000.0,
                 max_missed_feedback: int | None = None) -> None:
        """``max_missed_feedback``: read timeouts in a row that latch BACKEND_TIMEOUT (default
        :data:`MAX_FEEDBACK_GAP_S` worth of ticks)."""
        self.backend = backend
        self.seg = segment
        self.tick_rate_hz = float(tick_rate_hz)
        self.T = 1.0 / self.tick_rate_hz
        cfg = config or ControllerConfig()
        if cfg.tick_rate_hz != self.tick_rate_hz:
            cfg = replace(cfg, tick_rate_hz=self.tick_rate_hz)
        self.safety = safety or SafetyLimits()
        #: how experiments start (control_core.approach); op ``approach`` changes it
        self.approach_settings = ApproachSettings()
        self.stack = self._new_stack(cfg)
        ControlStack(_holding_config(cfg))  # computes (and remembers) the approach's observer gains now, off the tick
        #: the approach to the next experiment's start (None: none running or pending)
        self._approach: Approach | None = None
        self._on_start: Callable[[], None] | None = None  #: installs the experiment when the approach ends
        #: an approach to create at the next reading: (mode, start position, start force)
        self._approach_request: tuple[str, float | None, float] | None = None
        self._last_theta_rad = 0.0
        self._user_config = cfg  #: the controller a manual entry returns to after its approach
        #: the references given (the stack follows the approach's own while approaching)
        self._user_refs: dict[str, Reference] = {"position": self.stack.position_ref, "force": self.stack.force_ref}
        self.fault = 0
        self.enabled = True
        self.ref_t0 = 0.0  #: loop time at which the current reference's t = 0
        self.rho_schedule: tuple = ()
        self.rho_t0 = 0.0
        self.preset: dict[str, Any] | None = None
        self.ticks = 0
        self.overruns = 0
        self.cmd_version = 0
        self.missed_feedback = 0
        self.max_missed_feedback = (max(1, int(round(MAX_FEEDBACK_GAP_S * self.tick_rate_hz)))
                                    if max_missed_feedback is None else int(max_missed_feedback))
        if self.max_missed_feedback < 1:
            raise ValueError(f"max_missed_feedback must be >= 1, got {max_missed_feedback!r}")
        self._missed_in_row = 0
        self._rho_status_every = max(1, int(round(RHO_STATUS_PERIOD_S * self.tick_rate_hz)))
        self._rho_published = 1.0  #: rho_scale in the last published status
        self._last_tau = 0.0
        self.last_q_rad = 0.0  #: link angle of the newest reading, rad
        self._pending_ack: tuple[int, int, str] | None = None
        self.t_s = 0.0
        self.last_fault_reason = ""
        self._simulator = backend.simulator()  # None: real hardware (no sim commands)
        self._is_sim = self._simulator is not None
        # Commands are validated and their objects built off the tick ("prepared"), by a
        # worker thread when the loop runs in real time; the tick only swaps them in.  The
        # shadow holds the configuration as the already-prepared commands leave it.
        self._shadow = {"config": self.stack.config, "safety": self.safety}
        self._ready: collections.deque = collections.deque()
        self._worker: threading.Thread | None = None
        self._worker_stop = threading.Event()
        self._wake = threading.Event()  # the loop wakes the worker: a command, an ack, a status
        self._status_dirty = True
        self._inbox: collections.deque = collections.deque()  # costly commands for the worker
        self._worker_busy = False
        self._injection: _excitation.TorqueInjection | None = None  #: a torque-point identification

    # -- commands ---------------------------------------------------------------------
    def _sim(self) -> SimulatorControls:
        """The simulator controls of the backend (``backend.simulator()``: SimBackend itself,
        or an emulated CAN device); refuses (ACK_REFUSED) on a backend without them."""
        sim = self._simulator
        if sim is None:
            raise CommandError(f"refused: the {self.backend.name} backend has no simulator controls", ACK_REFUSED)
        return sim

    def prepare(self, payload: dict[str, Any]) -> list[Callable[[], None]]:
        """Validate a command and return the actions that apply it (nothing applied yet).

        Raises :class:`CommandError` naming the offending op and field.
        """
        if not isinstance(payload, dict):
            raise CommandError("a command must be a JSON object")
        ops = payload.get("ops", [payload] if "op" in payload else None)
        if not isinstance(ops, list) or not ops:
            raise CommandError("a command needs 'op' or a non-empty 'ops' list")
        actions: list[Callable[[], None]] = []
        # staged copies so that ops in one command see each other (e.g. params then mode)
        staged = dict(self._shadow)
        for i, op in enumerate(ops):
            try:
                actions.extend(self._prepare_op(op, staged))
            except CommandError as exc:
                raise CommandError(f"ops[{i}] ({op.get('op') if isinstance(op, dict) else op!r}): {exc}",
                                   exc.status) from None
            except (ParameterError, ValueError, TypeError, KeyError) as exc:
                msg = exc.args[0] if exc.args else str(exc)
                raise CommandError(f"ops[{i}] ({op.get('op') if isinstance(op, dict) else op!r}): {msg}") from None
        self._shadow = staged
        return actions

    def _prepare_op(self, op: Any, staged: dict[str, Any]) -> list[Callable[[], None]]:
        if not isinstance(op, dict) or not isinstance(op.get("op"), str):
            raise CommandError("each op must be an object with a string 'op'")
        kind = op["op"]
        faulted = self.fault != 0
        if faulted and kind not in self._FAULT_OK:
            raise CommandError(f"refused: fault latched ({', '.join(fault_names(self.fault))}); clear it first",
                               ACK_REFUSED)
        if kind == "mode":
            mode = op.get("mode")
            if mode not in MODES:
                raise CommandError(f"mode must be one of {MODES}, got {mode!r}")
            lim = staged["safety"]
            q = self.last_q_rad
            if mode != "idle" and not (lim.q_min_rad <= q <= lim.q_max_rad):
                raise CommandError(f"refused: the link is at {q:.3f} rad, outside the position limits "
                                   f"[{lim.q_min_rad}, {lim.q_max_rad}] rad; bring it back first "
                                   "(simulator: POST /api/sim/reset)", ACK_REFUSED)
            return [lambda: self._set_mode(mode)]
        if kind == "params":
            updates = op.get("set")
            if not isinstance(updates, dict) or not updates:
                raise CommandError("'set' must be a non-empty object of parameter: value")
            for k, v in updates.items():
                if isinstance(v, float) and not math.isfinite(v):
                    raise CommandError(f"{k} must be finite, got {v!r}")
            new = with_updates(staged["config"], updates)
            if new.tick_rate_hz != self.tick_rate_hz:
                raise CommandError("tick_rate_hz is fixed by the control process (restart it to change)")
            staged["config"] = new
            return [lambda: self.stack.configure(new)]
        if kind == "approach":
            updates = op.get("set")
            if not isinstance(updates, dict) or not updates:
                raise CommandError("'set' must be a non-empty object of ApproachSettings field: value")
            new_a = with_updates(self.approach_settings if "approach" not in staged else staged["approach"], updates)
            staged["approach"] = new_a
            return [lambda: self._set_approach_settings(new_a)]
        if kind == "safety":
            updates = op.get("set")
            if not isinstance(updates, dict) or not updates:
                raise CommandError("'set' must be a non-empty object")
            new_s = with_updates(staged["safety"], updates)
            staged["safety"] = new_s
            return [lambda: setattr(self, "safety", new_s)]
        if kind == "reference":
            ref = reference_from_dict(op.get("reference"))
            rkind = op.get("kind")
            if rkind not in (None, "position", "force"):
                raise CommandError(f"kind must be 'position' or 'force', got {rkind!r}")
            return [lambda: self._set_reference(ref, rkind)]
        if kind == "preset":
            return [self._prepare_preset(op, staged)]
        if kind == "rho_schedule":
            pts = op.get("points", [])
            sched = _validate_schedule(pts)
            return [lambda: self._set_rho_schedule(sched)]
        if kind == "enable":
            return [self._enable]
        if kind == "disable":
            return [self._disable]
        if kind == "estop":
            return [lambda: self.latch(Fault.ESTOP, "emergency stop")]
        if kind == "clear_fault":
            return [self._clear_fault]
        if kind == "sim":
            return [self._prepare_sim(op)]
        if kind == "identify":
            return [_excitation.prepare_identify(self, op, staged)]
        if kind == "nominal":
            return [_excitation.prepare_nominal(self, op, staged)]
        raise CommandError(f"unknown op {kind!r}")

    def _prepare_sim(self, op: dict[str, Any]) -> Callable[[], None]:
        sim = self._sim()
        action = op.get("action")
        if action == "weight":
            w = _finite(op.get("weight_kg"), "weight_kg")
            if not 0 <= w <= 10:
                raise CommandError("weight_kg must be in [0, 10]")
            plant = sim.make_plant(replace(sim.plant_params, weight_kg=w))
            return lambda: sim.set_plant(plant)
        if action == "inject":
            from control_core.disturbances import disturbance_from_dict

            spec = op.get("disturbance")
            d = disturbance_from_dict(spec)  # validates
            return lambda: sim.inject(d)
        if action == "clear_disturbances":
            return sim.clear_disturbances
        if action == "environment":
            from control_core.scenario import environment_from_dict

            env = environment_from_dict(op.get("environment"))
            return lambda: sim.set_environment(env)
        if action == "human_hold":
            q = op.get("q_rad")
            if q is not None:
                q = _finite(q, "q_rad")
                if not -math.pi <= q <= math.pi:
                    raise CommandError("q_rad must be within ±π")
            return lambda: sim.set_human_hold(q)
        if action == "reset":
            q0 = _finite(op.get("q0_rad", 0.0), "q0_rad")
            if not self.safety.q_min_rad < q0 < self.safety.q_max_rad:
                raise CommandError("q0_rad must be inside the position limits")
            return lambda: self._sim_reset(sim, q0)
        raise CommandError(f"unknown sim action {action!r}; known: weight, inject, clear_disturbances, "
                           "environment, human_hold, reset")

    def _prepare_preset(self, op: dict[str, Any], staged: dict[str, Any]) -> Callable[[], None]:
        if "scenario" in op:
            scn = Scenario.from_dict(op["scenario"])
        else:
            name = op.get("name")
            if not isinstance(name, str):
                raise CommandError("'name' must be a preset name (or give a 'scenario')")
            try:
                scn = get_preset(name)
            except KeyError as exc:
                raise CommandError(exc.args[0]) from None
        settings = op.get("settings") or {}
        if not isinstance(settings, dict):
            raise CommandError("'settings' must be an object")
        scn = apply_settings(scn, settings)
        if scn.controller.tick_rate_hz != self.tick_rate_hz:
            scn = replace(scn, controller=replace(scn.controller, tick_rate_hz=self.tick_rate_hz))
        reset = op.get("reset")
        if reset is not None and not isinstance(reset, bool):
            raise CommandError(f"'reset' must be true, false or null, got {reset!r}")
        ref = scn.build_reference()
        dists = scn.build_disturbances()
        env = scn.build_environment()
        # on hardware the environment is physical and nothing can be injected: the preset
        # then sets the controller, reference and mode only
        sim = self._sim() if self._is_sim else None
        # a reset simulator is at the start already (at rest, as `sealab sim` starts); any
        # other start (hardware, or the simulator keeping its state) goes through the approach
        reset = sim is not None and (sim.resets_presets if reset is None else reset)
        approach = not reset and self.approach_settings.enabled
        # both stacks are built here, off the tick (filters and observer gains cost hundreds
        # of µs); the tick only hands the state over (take_state) and swaps them in
        exp_stack = self._new_stack(scn.controller)
        exp_stack.set_reference(ref, kind=scn.mode, blend=False)
        hold_stack = self._new_stack(_holding_config(scn.controller)) if approach else None
        plant = sim.make_plant(scn.plant) if sim is not None else None
        staged["config"] = scn.controller
        return lambda: self._apply_preset(scn, exp_stack, hold_stack, ref, dists, env, sim, plant, reset)

    def _apply_preset(self, scn: Scenario, exp_stack: ControlStack, hold_stack: ControlStack | None, ref: Reference,
                      dists, env, sim, plant, reset: bool) -> None:
        if sim is not None:
            sim.set_plant(plant)
            sim.set_environment(env)
            sim.clear_disturbances()
            if reset:
                self._sim_reset(sim, scn.q0_rad)
        if reset:
            self.stack = exp_stack  # a fresh start at rest, as `sealab sim`
        else:
            stack = hold_stack or exp_stack
            stack.take_state(self.stack)  # bumpless: the estimates and the torque carry on
            self.stack = stack
        self._cancel_approach()
        self._user_config = scn.controller
        self._user_refs[scn.mode] = ref
        self.preset = {"name": scn.name, "t0_s": None, "seq0": None, "scenario": scn.to_dict(),
                       "reset": reset, "approach": None}

        def start() -> None:
            if self.stack is not exp_stack:  # the experiment's own switching law and gains take over
                exp_stack.take_state(self.stack)
                self.stack = exp_stack
            st = self.stack
            st.set_mode(scn.mode)
            st.set_reference(ref, kind=scn.mode)  # blended from where the actuator is, as `sealab sim`
            # a reset simulator starts at rest at the start as `sealab sim` does, and runs its
            # experiment the same, tick for tick; any other start engages rate-limited
            st.engage(rate_limit=not reset)
            self.ref_t0 = self.t_s
            self._set_rho_schedule(tuple(scn.rho_schedule))
            if sim is not None:
                for d in dists.items:  # their times count from the experiment's start
                    sim.inject(d)
            assert self.preset is not None
            self.preset.update(t0_s=self.t_s, seq0=self.ticks)
            self._status_dirty = True

        if hold_stack is None:
            start()
            return
        self.preset["approach"] = {"t0_s": self.t_s, "seq0": self.ticks}
        if scn.mode == "position":
            self._begin_approach("position", start, start_position_rad=ref.at(0.0)[0])
        else:
            # a force preset against a wall first goes to its start position (where `sealab
            # sim` starts it: the distance to the wall is part of the experiment), unless its
            # first force needs the contact: then it seeks the contact from here.  Against a
            # free or a human environment the position is not the experiment's: the force is
            # ramped where the link is.
            wall = scn.environment.get("type") == "wall"
            self._begin_approach("force", start, start_position_rad=scn.q0_rad if wall else None,
                                 start_force_Nm=ref.at(0.0)[0])

    def _sim_reset(self, sim: SimulatorControls, q0: float) -> None:
        sim.reset_state(q0)
        self.stack.restart_measurements()  # the angles jump: no false velocity in the estimates

    def _set_mode(self, mode: str) -> None:
        st = self.stack
        if mode == "idle" or not self.approach_settings.enabled:
            self._cancel_approach()
            st.set_mode(mode)
            self.preset = None if mode == "idle" else self.preset
            return
        if mode == (self._approach_mode() or st.mode):
            return  # already running in that mode, or approaching it
        self.preset = None
        user_cfg = st.config if self._approach_mode() is None else self._user_config
        self._start_manual(mode, self._user_refs[mode], user_cfg)

    def _set_reference(self, ref: Reference, kind: str | None) -> None:
        self._injection = None
        st = self.stack
        running = self._approach_mode() or st.mode
        kind = kind or ("force" if running == "force" else "position")
        self._user_refs[kind] = ref
        self.preset = None
        if running == "idle" or kind != running or not self.approach_settings.enabled:
            self.ref_t0 = self.t_s
            st.set_reference(ref, kind=kind)
            return
        user_cfg = st.config if self._approach_mode() is None else self._user_config
        self._start_manual(kind, ref, user_cfg)

    def _approach_mode(self) -> str | None:
        """The mode of the experiment being approached (None: no approach)."""
        if self._approach is not None:
            return self._approach.mode
        if self._approach_request is not None:
            return self._approach_request[0]
        return None

    # -- the start of an experiment (control_core.approach) -------------------------------
    def _new_stack(self, config: ControllerConfig) -> ControlStack:
        st = ControlStack(config)
        st.engage_rate_Nm_s = self.approach_settings.engage_rate_Nm_s
        st.engage_s = self.approach_settings.engage_s
        return st

    def _set_approach_settings(self, new: ApproachSettings) -> None:
        self.approach_settings = new
        self.stack.engage_rate_Nm_s = new.engage_rate_Nm_s
        self.stack.engage_s = new.engage_s

    def _start_manual(self, mode: str, ref: Reference, user_cfg: ControllerConfig) -> None:
        """Enter ``mode`` on reference ``ref`` (rad or N·m) through the approach to its start."""
        st = self.stack
        self._cancel_approach()
        self._user_config = user_cfg
        hold = _holding_config(user_cfg)
        if st.config != hold:
            st.configure(hold)

        def start() -> None:
            st2 = self.stack
            if st2.config != user_cfg:
                st2.configure(user_cfg)
            st2.set_mode(mode)
            st2.set_reference(ref, kind=mode)
            st2.engage()
            self.ref_t0 = self.t_s
            self._status_dirty = True

        if mode == "position":
            self._begin_approach("position", start, start_position_rad=ref.at(0.0)[0])
        else:
            self._begin_approach("force", start, start_force_Nm=ref.at(0.0)[0])

    def _begin_approach(self, mode: str, on_start: Callable[[], None], *, start_position_rad: float | None = None,
                        start_force_Nm: float = 0.0) -> None:
        """Start the approach of an experiment in ``mode``; ``on_start`` installs it when the
        link is at its start (called in the tick, with the experiment clock starting there)."""
        self._approach = None
        self._approach_request = (mode, start_position_rad, start_force_Nm)
        self._on_start = on_start
        self._status_dirty = True

    def _create_approach(self, fb: Feedback) -> Approach:
        """The approach requested by :meth:`_begin_approach`, from this tick's reading (a
        command in the same tick may have moved the actuator: a simulator reset)."""
        mode, start_position_rad, start_force_Nm = self._approach_request
        self._approach_request = None
        st = self.stack
        lim = self.safety
        q, th = fb.q_rad, fb.theta_rad
        self.ref_t0 = self.t_s  # the approach's references count from now
        ap = Approach(self.approach_settings, st.config.nominal, mode, 0.0, q, st.k_nom * (th - q),
                      start_position_rad=start_position_rad, start_force_Nm=start_force_Nm,
                      q_limits_rad=(lim.q_min_rad, lim.q_max_rad))
        self._approach = ap
        self._install_approach()
        return ap

    def _install_approach(self) -> None:
        """Hand the approach's current reference and mode to the stack (blended from where
        the actuator is; a mode change engages the controller with its rate limit)."""
        ap = self._approach
        assert ap is not None
        ap.changed = False
        self.stack.set_mode(ap.stack_mode)
        self.stack.set_reference(ap.reference, kind=ap.stack_mode)
        self._status_dirty = True

    def _approach_tick(self, ap: Approach, fb: Feedback) -> None:
        """One tick of the approach (before the controller's step); at its end the experiment
        starts in this very tick."""
        st = self.stack
        q = fb.q_rad
        phase = ap.phase
        if ap.update(self.t_s - self.ref_t0, q, st.out.q_dot_rad_s, st.k_nom * (fb.theta_rad - q)):
            on_start = self._on_start
            self._approach = self._on_start = None
            if on_start is not None:
                on_start()
            return
        if ap.changed:
            self._install_approach()
        if ap.phase != phase:
            self._status_dirty = True

    def _cancel_approach(self) -> None:
        self._injection = None  # an identification stops like any experiment
        self._approach = None
        self._approach_request = None
        self._on_start = None

    def _set_rho_schedule(self, sched: tuple) -> None:
        self.rho_schedule = sched
        self.rho_t0 = self.t_s
        if not sched:
            self.stack.rho_scale = 1.0

    def _enable(self) -> None:
        if self.backend.state in (BackendState.SAFE_STOPPED,):
            self.backend.resume()
        self.enabled = True

    def _disable(self) -> None:
        self._cancel_approach()
        self.stack.set_mode("idle")
        if self.backend.state == BackendState.ACTIVE:
            self.backend.safe_stop()
        self.enabled = False

    def _clear_fault(self) -> None:
        self.fault = 0
        self.last_fault_reason = ""
        self.seg.set_fault(0)
        self._cancel_approach()
        self.stack.set_mode("idle")
        if self.backend.state in (BackendState.SAFE_STOPPED, BackendState.FAULTED):
            self.backend.resume()
        self.enabled = True

    def status(self) -> dict[str, Any]:
        """The loop's state as published in the status block (JSON-able)."""
        st = self.stack
        sim = None
        if self._is_sim:
            try:
                sim = self._sim().describe()
            except Exception:  # noqa: BLE001 - describing must never break the loop
                sim = None
        preset = None
        if self.preset is not None:
            preset = {k: v for k, v in self.preset.items() if k != "scenario"}
            preset["scenario"] = self.preset["scenario"]
        return _json_clean({
            "pid": os.getpid(),
            "backend": self.backend.name,
            "backend_state": self.backend.state.value,
            "tick_rate_hz": self.tick_rate_hz,
            "config": flatten(st.config),
            "mode": st.mode,
            "enabled": self.enabled,
            "fault": self.fault,
            "fault_names": fault_names(self.fault),
            "fault_reason": self.last_fault_reason,
            "safety": flatten(self.safety),
            "preset": preset,
            "reference": {"position": self._user_refs["position"].to_dict(),
                          "force": self._user_refs["force"].to_dict(),
                          "t0_s": self.ref_t0},
            "rho_scale": st.rho_scale,
            "approach": (self._approach.describe() if self._approach is not None else
                         {"phase": "move", "progress": 0.0, "target": None, "start_force_Nm": None,
                          "needs_contact": None, "error": ""} if self._approach_request is not None else None),
            "approach_settings": flatten(self.approach_settings),
            "sim": sim,
            "cmd_version": self.cmd_version,
            "missed_feedback": self.missed_feedback,
        })

    def publish_status(self) -> None:
        """Write :meth:`status` into the segment's status block."""
        self._status_dirty = False
        self._rho_published = self.stack.rho_scale
        self.seg.write_status(self.status())

    def latch(self, bits: int, reason: str) -> None:
        """Latch fault ``bits``: safe-stop the backend and drop to idle."""
        if (self.fault & int(bits)) == int(bits) and self.backend.state != BackendState.ACTIVE:
            return  # already latched and safe (a cause that persists, tick after tick)
        self._status_dirty = True
        first = self.fault == 0
        self.fault |= int(bits)
        if first:
            self.last_fault_reason = reason
        self.seg.set_fault(self.fault)
        self.stack.set_mode("idle")
        self._cancel_approach()  # an approach stops like any experiment
        if self.backend.state == BackendState.ACTIVE:
            try:
                self.backend.safe_stop()
            except BackendError:
                pass

    #: ops that may run while a fault is latched
    _FAULT_OK = ("clear_fault", "estop", "sim", "disable", "safety", "approach")

    #: ops whose preparation builds costly objects (plants, stacks, random windows): they go
    #: to the worker thread; everything else is prepared by the loop in its idle time
    _HEAVY_OPS = ("preset", "identify", "nominal")
    _HEAVY_SIM = ("weight", "inject", "environment")

    def _read_command(self) -> tuple[int, dict[str, Any]] | None:
        try:
            return self.seg.poll_command()
        except CommandDecodeError as exc:
            self._ready.append((exc.version, None, ACK_INVALID, str(exc), ()))
            return None

    @classmethod
    def _is_heavy(cls, payload: dict[str, Any]) -> bool:
        ops = payload.get("ops", [payload]) if isinstance(payload, dict) else []
        if not isinstance(ops, list):
            return False
        return any(isinstance(op, dict) and (op.get("op") in cls._HEAVY_OPS or
                                             (op.get("op") == "sim" and op.get("action") in cls._HEAVY_SIM))
                   for op in ops)

    def _prepare_payload(self, version: int, payload: dict[str, Any]) -> None:
        """Validate and prepare one command; queue it (or its refusal) for the tick."""
        shadow = self._shadow
        try:
            actions = self.prepare(payload)
        except CommandError as exc:
            self._shadow = shadow
            self._ready.append((version, None, exc.status, str(exc), ()))
            return
        except BackendError as exc:
            self._shadow = shadow
            self._ready.append((version, None, ACK_REFUSED, f"backend: {exc}", ()))
            return
        ops = payload.get("ops", [payload])
        kinds = tuple(op.get("op") for op in ops)
        self._ready.append((version, actions, ACK_OK, "applied", kinds))

    def poll_and_prepare(self) -> None:
        """Read a new command from the block (if any), prepare it and queue it for the tick."""
        got = self._read_command()
        if got is not None:
            self._prepare_payload(*got)

    def take_command(self) -> None:
        """At the start of a tick: read a new command; prepare it here if it is light and
        nothing is queued before it (it then applies in this tick), else hand it to the
        worker (order is kept)."""
        got = self._read_command()
        if got is None:
            return
        if self._inbox or self._worker_busy or self._is_heavy(got[1]):
            self._inbox.append(got)
            self._wake.set()
        else:
            self._prepare_payload(*got)

    def apply_ready(self) -> None:
        """Apply one prepared command (cheap: objects were built beforehand); queue its ack."""
        version, actions, status, message, kinds = self._ready.popleft()
        if actions is not None and self.fault and any(k not in self._FAULT_OK for k in kinds):
            # a fault latched between preparing and applying: refuse, and re-base the shadow
            status, message = ACK_REFUSED, f"refused: fault latched ({', '.join(fault_names(self.fault))})"
            actions = None
            self._shadow = {"config": self.stack.config, "safety": self.safety}
        if actions is not None:
            try:
                for act in actions:
                    act()
            except BackendError as exc:
                status, message = ACK_REFUSED, f"backend: {exc}"
            else:
                self.cmd_version = version
        self._status_dirty = True
        self._pending_ack = (version, status, message)

    def start_worker(self, poll_s: float = 0.05) -> None:
        """Prepare costly commands (presets, plant changes) in a background thread (used by
        :meth:`run`); light ones, the status and the acks are handled by the loop itself in
        the idle time after each record.

        The thread leaves the loop's CPU (affinity is per thread on Linux).  It shares the
        GIL with the loop, so it must never be preempted while holding it: when the loop runs
        SCHED_FIFO, the worker runs SCHED_FIFO too, ten levels below, on the other CPUs."""
        loop_cpus = os.sched_getaffinity(0)
        try:
            loop_policy = os.sched_getscheduler(0)
            loop_prio = os.sched_getparam(0).sched_priority
        except (OSError, AttributeError):
            loop_policy, loop_prio = None, 0

        def work() -> None:
            try:
                if loop_policy == getattr(os, "SCHED_FIFO", None) and loop_prio > 1:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, loop_prio - 10)))
                else:
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                others = set(range(os.cpu_count() or 1)) - loop_cpus
                if others and len(loop_cpus) == 1:
                    os.sched_setaffinity(0, others)
            except (OSError, AttributeError):
                pass
            # event-driven: the worker takes the GIL only when the loop hands it a costly
            # command to prepare, never on a timer of its own
            while not self._worker_stop.is_set():
                self._wake.wait(poll_s)
                self._wake.clear()
                while True:
                    self._worker_busy = True
                    try:
                        if not self._inbox:
                            break
                        self._prepare_payload(*self._inbox.popleft())
                    finally:
                        self._worker_busy = False

        self._worker_stop.clear()
        self._worker = threading.Thread(target=work, name="sealab-commands", daemon=True)
        self._worker.start()

    def stop_worker(self) -> None:
        self._worker_stop.set()
        self._wake.set()
        if self._worker is not None:
            self._worker.join(timeout=1.0)
            self._worker = None

    # -- the tick ---------------------------------------------------------------------
    def tick(self, lateness_ns: int = 0, wake_ns: int = 0, missed: bool = False) -> None:
        """One control period: commands, then read → guard → update → write → publish.

        Each phase is one method; the hot path stays flat inside them (a method call is
        ~0.1 µs of the 500 µs period).  A fault latched in any phase zeroes the torque from
        that tick on.
        """
        t_start = wake_ns or _clock_ns()
        if missed:
            self.overruns += 1
        self.t_s = self.ticks * self.T
        self._commands()
        rec = self.seg.next_record()
        fb = self._read()
        if fb is None:
            tau_cmd = tau = self._hold()
        elif self._guard(fb):
            tau_cmd, tau = self._update(fb)
            tau = self._write(tau)
        else:
            tau_cmd = tau = 0.0
        self._publish(rec, fb, tau_cmd, tau, t_start, lateness_ns)

    # -- the phases of a tick --------------------------------------------------------------
    def _commands(self) -> None:
        """Take a new command (light ones are prepared here) and swap in what is ready."""
        if self._worker is None:
            self.poll_and_prepare()  # ticked by hand (tests)
        elif self.seg.command_pending():
            self.take_command()  # light commands: prepared here (tens of µs) and applied now
        if self._ready:
            self.apply_ready()

    def _read(self) -> Feedback | None:
        """``backend.read()``; a timeout counts a missed sample (BACKEND_TIMEOUT after
        ``max_missed_feedback`` in a row), any other error latches BACKEND_IO."""
        try:
            fb = self.backend.read()
        except BackendTimeoutError as exc:
            self.missed_feedback += 1
            self._missed_in_row += 1
            if self._missed_in_row >= self.max_missed_feedback and not self.fault & Fault.BACKEND_TIMEOUT:
                self.latch(Fault.BACKEND_TIMEOUT, f"no feedback for {self._missed_in_row} ticks in a row: {exc}")
            return None
        except BackendIOError as exc:
            self.latch(Fault.BACKEND_IO, f"backend I/O: {exc}")
            return None
        except BackendError as exc:
            self.latch(Fault.BACKEND_IO, f"backend: {exc}")
            return None
        except Exception as exc:  # noqa: BLE001 - a bug in a backend (the base faulted it) must stop safely
            self.latch(Fault.BACKEND_IO, f"backend read: {exc!r}")
            return None
        self._missed_in_row = 0
        return fb

    def _hold(self) -> float:
        """No feedback this tick: hold the last torque (zero-order hold) so the device's
        watchdog stays fed and the next read is not delayed by a missing command."""
        b = self.backend
        if b.state != BackendState.ACTIVE or self.fault:
            return 0.0
        tau = self._last_tau
        try:
            b.write(tau)
        except Exception as exc:  # noqa: BLE001 - BackendError, or a bug in the backend
            self.latch(Fault.BACKEND_IO, f"backend write: {exc}")
            return 0.0
        return tau

    def _guard(self, fb: Feedback) -> bool:
        """Check the reading: non-finite angles latch SENSOR_NONFINITE (and skip the
        controller); outside idle, the position and deflection limits latch their faults
        (the controller still runs so its outputs are recorded; the torque is zero)."""
        q, th = fb.q_rad, fb.theta_rad
        self.last_q_rad = q
        self._last_theta_rad = th
        if not (math.isfinite(q) and math.isfinite(th)):
            self.latch(Fault.SENSOR_NONFINITE, "non-finite encoder reading")
            return False
        # the limits guard a running controller; in idle the backend applies no torque (a
        # falling weight may swing past the limits)
        if self.stack.mode != "idle":
            s = self.safety
            if not (s.q_min_rad <= q <= s.q_max_rad):
                self.latch(Fault.POSITION_LIMIT, f"link angle {q:.3f} rad outside [{s.q_min_rad}, {s.q_max_rad}]")
            elif abs(th - q) > s.deflection_max_rad:
                self.latch(Fault.DEFLECTION_LIMIT, f"spring deflection {th - q:.3f} rad beyond ±{s.deflection_max_rad}")
        return True

    def _update(self, fb: Feedback) -> tuple[float, float]:
        """The ρ schedule and ``ControlStack.step``: (commanded, to-apply) torque, N·m; zero
        to apply when faulted or disabled."""
        stack = self.stack
        if self.rho_schedule:
            stack.rho_scale = _schedule_value(self.rho_schedule, self.t_s - self.rho_t0)
            if stack.rho_scale != self._rho_published and self.ticks % self._rho_status_every == 0:
                self._status_dirty = True  # the status follows the schedule (GET /api/status)
        try:
            if self._approach_request is not None:
                self._create_approach(fb)
            if self._approach is not None:
                self._approach_tick(self._approach, fb)
                stack = self.stack
            tau = stack.step(self.t_s - self.ref_t0, fb.q_rad, fb.theta_rad)
            tau_cmd = stack.out.tau_cmd_Nm
            if self._injection is not None:
                tau_cmd = _excitation.inject(self, fb, tau_cmd)
                tau = stack.out.tau_Nm
        except Exception as exc:  # noqa: BLE001 - any controller bug must stop safely
            self.latch(Fault.CONTROLLER_ERROR, f"controller: {exc!r}")
            return 0.0, 0.0
        if not math.isfinite(tau_cmd):
            self.latch(Fault.TORQUE_NONFINITE, "non-finite torque command")
            return tau_cmd, 0.0
        if self.fault or not self.enabled:
            return tau_cmd, 0.0
        return tau_cmd, tau

    def _write(self, tau: float) -> float:
        """``backend.write(tau)`` while the backend is active; the torque applied, N·m."""
        b = self.backend
        if b.state != BackendState.ACTIVE:
            return 0.0
        try:
            b.write(tau)
        except BackendTimeoutError:
            self.missed_feedback += 1
        except Exception as exc:  # noqa: BLE001 - BackendError, or a bug in the backend
            self.latch(Fault.BACKEND_IO, f"backend write: {exc}")
            return 0.0
        return tau

    def _publish(self, rec: Any, fb: Feedback | None, tau_cmd: float, tau: float, t_start: int,
                 lateness_ns: int) -> None:
        """Fill and commit the tick's record (generated from the layout's field sources),
        then, in the idle time after it, the new status and the command's ack (a client that
        sees the ack finds the record and the status updated)."""
        stack = self.stack
        rec.t_ns = t_start
        rec.t_s = self.t_s
        rec.mode = MODE_CODES[stack.mode]
        rec.fault = self.fault
        rec.cmd_version = self.cmd_version
        ap = self._approach
        if ap is None:
            if self._approach_request is not None:
                rec.phase = 1  # move: the approach begins at the next reading
            else:
                rec.phase = 5 if stack.mode != "idle" else 0  # run, idle
            rec.phase_progress = 0.0
        else:
            rec.phase = _PHASE_CODES[ap.phase]
            rec.phase_progress = ap.progress
        if fb is not None:
            _fill_from_feedback(rec, fb)
            rec.tau_s_Nm = stack.k_nom * (fb.theta_rad - fb.q_rad)
        _fill_from_out(rec, stack.out)
        rec.tau_m_Nm = tau_cmd
        rec.tau_m_applied_Nm = tau
        self._last_tau = tau
        rec.lateness_ns = min(lateness_ns, 2**31 - 1)
        rec.overruns = self.overruns
        rec.compute_ns = min(_clock_ns() - t_start, 2**31 - 1)
        self.seg.commit()
        self.ticks += 1
        if self._pending_ack is not None:
            ack = self._pending_ack
            self._pending_ack = None
            self.publish_status()
            self.seg.ack_command(*ack)
        elif self._status_dirty:
            self.publish_status()

    def run(self, *, duration_s: float | None = None, stop: Callable[[], bool] = lambda: False,
            spin_ns: int = DEFAULT_SPIN_NS) -> None:
        """Pace :meth:`tick` on the tick grid until ``stop()`` or ``duration_s``."""
        from server.rt import LoopGc, PeriodicWaiter

        period_ns = int(round(1e9 / self.tick_rate_hz))
        waiter = PeriodicWaiter(period_ns, spin_ns=spin_ns)
        n_max = None if duration_s is None else int(duration_s * self.tick_rate_hz)
        gc_every = int(self.tick_rate_hz)  # collect young garbage once a second, in idle time
        # the command worker must give the GIL back quickly when the loop wakes up
        old_interval = sys.getswitchinterval()
        sys.setswitchinterval(LOOP_SWITCH_INTERVAL_S)
        self.start_worker()
        try:
            with LoopGc() as gcc:
                self.publish_status()
                if self.backend.state == BackendState.CREATED:
                    # open at the last moment: a CAN device's watchdog starts counting here
                    self.backend.open()
                    self.publish_status()
                self.seg.set_state(WriterState.RUNNING)
                waiter.start()
                while not stop():
                    tk = waiter.wait()
                    self.tick(tk.lateness_ns, tk.wake_ns, tk.missed)
                    if n_max is not None and self.ticks >= n_max:
                        break
                    if self.ticks % gc_every == 0:
                        gcc.collect(0)
        finally:
            self.stop_worker()
            sys.setswitchinterval(old_interval)


def _finite(v: Any, name: str) -> float:
    if isinstance(v, bool):
        raise CommandError(f"{name} must be a number, got {v!r}")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise CommandError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise CommandError(f"{name} must be finite, got {v!r}")
    return f


def _validate_schedule(pts: Any) -> tuple[tuple[float, float], ...]:
    if not isinstance(pts, list) or len(pts) > 64:
        raise CommandError("'points' must be a list of at most 64 [t_s, factor] pairs")
    out = []
    for p in pts:
        if not (isinstance(p, (list, tuple)) and len(p) == 2):
            raise CommandError("each point must be [t_s, factor]")
        t, f = _finite(p[0], "t_s"), _finite(p[1], "factor")
        if f < 0 or f > 1000:
            raise CommandError("factor must be in [0, 1000]")
        if out and t <= out[-1][0]:
            raise CommandError("schedule times must increase")
        out.append((t, f))
    return tuple(out)


_PHASE_CODES = PHASE_CODES


HOLD_G_DOB_RAD_S = 150.0
"""The position DOb bandwidth while approaching, rad/s, at most: with the paper's encoders a
lower bandwidth gives far less torque noise for almost the same holding (``sealab sweep
fig4b --set g_dob=100,250,500``), and the approach needs no fast disturbance rejection."""


def _holding_config(cfg: ControllerConfig) -> ControllerConfig:
    """The controller that holds the link during an approach: ``cfg`` with the proposed
    DOb + SMC (sgn) position law and a quiet DOb (:data:`HOLD_G_DOB_RAD_S`); the
    experiment's own law and gains take over at its start, bumplessly (the estimates carry
    on, a Continuous-SMC integral starts from the torque applied)."""
    p = cfg.position
    if p.variant != "proposed" or p.switching != "sgn":
        cfg = replace(cfg, position=replace(p, variant="proposed", switching="sgn"))
    o = cfg.observer
    if o.g_dob_rad_s > HOLD_G_DOB_RAD_S:
        cfg = replace(cfg, observer=replace(o, g_dob_rad_s=HOLD_G_DOB_RAD_S))
    return cfg


# -- process entry point --------------------------------------------------------------

def build_backend(name: str, tick_rate_hz: float, options: Mapping[str, Any] | None = None) -> Backend:
    """Create (not open) the backend ``name`` from its options (:meth:`Backend.from_options`).

    Raises:
        BackendInitError: unknown backend, or its module cannot be imported.
        BackendOptionError: an unknown option or a bad value, named in the message.
    """
    return backend_class(name).from_options(options, tick_rate_hz=tick_rate_hz)


def run_process(*, backend: str = "sim", backend_options: Mapping[str, Any] | None = None,
                rate_hz: float = DEFAULT_TICK_RATE_HZ, shm: str = DEFAULT_SHM_NAME, realtime: bool = True,
                rt_priority: int = 80, cpu: int | None = None, duration_s: float | None = None,
                cpu_latency_us: int | None = 0, spin_us: float = DEFAULT_SPIN_NS / 1000) -> int:
    """The control process (``sealab control``): build the backend, create segment ``shm``,
    run the loop at ``rate_hz`` (Hz) until SIGTERM/SIGINT or ``duration_s`` (s); returns 0.

    ``realtime``: SCHED_FIFO ``rt_priority`` pinned to ``cpu`` (default: the last CPU),
    memory locked, the CPU idle-exit latency limited to ``cpu_latency_us`` (µs; None: no
    limit); what is refused is a warning.  ``spin_us``: busy-wait before each deadline, µs.

    Raises (before anything starts): BackendInitError / BackendOptionError for the backend,
    ValueError for a bad rate or latency.
    """
    from server.rt import collect_and_freeze, configure_realtime, default_loop_cpu, leave_realtime

    rate = float(rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    if cpu_latency_us is not None and cpu_latency_us < 0:
        raise ValueError(f"cpu_latency_us must be >= 0 or None, got {cpu_latency_us!r}")
    be = build_backend(backend, rate, backend_options)  # bad options: refused before anything starts
    stop_flag = {"stop": False}

    def _stop(signum, frame):
        stop_flag["stop"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    from server.ipc.shm import remove_stale_segments

    for removed in remove_stale_segments():  # segments of crashed control processes
        print(f"sealab control: {removed.message()}", file=sys.stderr, flush=True)
    seg = StateSegment.create(shm, tick_rate_hz=rate)
    try:
        # real-time first: threads a backend starts (e.g. the emulated CAN device) inherit the
        # loop's policy and CPU, so they hand the GIL back and forth on one CPU with it
        if realtime:
            collect_and_freeze()  # the full collection while not yet real-time (LoopGc)
            for w in configure_realtime(rt_priority, cpu if cpu is not None else default_loop_cpu(),
                                        cpu_latency_us=cpu_latency_us):
                print(f"sealab control: warning: {w}", file=sys.stderr)
        loop = ControlLoop(be, seg, tick_rate_hz=rate)  # run() opens the backend
        print(f"sealab control: {backend} backend at {rate:g} Hz, shared memory {shm!r}, pid {os.getpid()}",
              file=sys.stderr, flush=True)
        loop.run(duration_s=duration_s, stop=lambda: stop_flag["stop"], spin_ns=int(spin_us * 1000))
    finally:
        try:
            be.close()  # the backend's safe state first, still real-time
        finally:
            if realtime:
                leave_realtime()  # the rest of the exit is no real-time work
            seg.set_state(WriterState.STOPPED)
            seg.close(unlink=True)
    return 0
