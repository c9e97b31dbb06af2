"""Scripted experiments on the live loop: ``POST /api/experiments``.

An experiment is a paper preset (optionally with settings) or a full configuration (mode,
reference, gains, disturbance schedule, environment, duration).  The runner loads it onto
the loop (the experiment's t = 0 is the tick that applied it), records it if asked, waits
until the loop has run it for its duration (loop time, not wall time), and computes the
metrics — the same names as ``sealab sim --json`` — from every sample (from the recording
when there is one, else from the ring).
"""

from __future__ import annotations

import itertools
import math
import threading
import time
import uuid
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field

from control_core.params import ControllerConfig, ParameterError, flatten, with_updates
from control_core.scenario import PRESETS, Scenario, apply_settings

__all__ = ["ExperimentRunner", "ExperimentSpec", "experiments_router"]


class ExperimentSpec(BaseModel):
    """A preset (``preset`` + ``settings``) or a full configuration."""

    model_config = ConfigDict(extra="forbid")
    preset: str | None = Field(None, description="a paper preset name (see GET /api/presets)")
    settings: dict[str, float | int | bool | str] = Field(default_factory=dict,
                                                          description="overrides, as `sealab sim --set`")
    mode: Literal["position", "force"] | None = None
    reference: dict[str, Any] | None = Field(None, description="reference JSON (docs/api.md)")
    gains: dict[str, float | int | bool | str] = Field(default_factory=dict,
                                                       description="ControllerConfig dotted names")
    disturbances: list[dict[str, Any]] = Field(default_factory=list, max_length=32,
                                               description="disturbance schedule (times from the start)")
    environment: dict[str, Any] | None = None
    duration_s: float | None = Field(None, gt=0, le=3600, allow_inf_nan=False, strict=True)
    record: bool = Field(True, strict=True)
    name: str | None = Field(None, max_length=200, description="recording name (default: preset or 'experiment')")
    notes: str = Field("", max_length=10_000)
    wait: bool = Field(True, strict=True, description="answer when done (else at once, poll GET /api/experiments/{id})")

    def scenario(self) -> Scenario:
        """The scenario to run; raises ParameterError/KeyError naming the problem."""
        if self.preset is not None:
            if self.mode or self.reference or self.gains or self.disturbances or self.environment:
                raise ParameterError("give either a preset (with settings) or a full configuration, not both")
            if self.preset not in PRESETS:
                raise KeyError(f"unknown preset {self.preset!r}; known: {', '.join(PRESETS)}")
            scn = apply_settings(PRESETS[self.preset], dict(self.settings))
        else:
            if self.mode is None or self.reference is None:
                raise ParameterError("a configuration needs at least 'mode' and 'reference' (or give a 'preset')")
            ctrl = with_updates(ControllerConfig(), dict(self.gains)) if self.gains else ControllerConfig()
            scn = Scenario.from_dict({"name": self.name or "experiment", "mode": self.mode, "reference": self.reference,
                                      "controller": flatten(ctrl), "disturbances": self.disturbances,
                                      "environment": self.environment or {"type": "free"},
                                      "duration_s": self.duration_s or 10.0})
            scn = apply_settings(scn, dict(self.settings))
        if self.duration_s is not None:
            scn = apply_settings(scn, {"duration_s": self.duration_s})
        return scn


class ExperimentRunner:
    """Runs one experiment at a time in a background thread; keeps the history."""

    def __init__(self, hub: Any, recordings: Any) -> None:
        self.hub = hub
        self.recordings = recordings
        self.runs: dict[str, dict[str, Any]] = {}
        self._order = itertools.count(1)
        self._busy = threading.Lock()

    def submit(self, spec: ExperimentSpec) -> dict[str, Any]:
        """Validate and start ``spec``; raises ParameterError/KeyError (bad), RuntimeError (a
        fault is latched, or another experiment is running)."""
        scn = spec.scenario()
        if spec.record is False and scn.duration_s > 30:
            raise ParameterError("without a recording an experiment can last at most 30 s (the ring's length)")
        fault = int(self.hub.seg.fault)
        if fault:
            from server.protocol.commands import fault_names

            raise RuntimeError(f"refused: fault latched ({', '.join(fault_names(fault))}); clear it first")
        if not self._busy.acquire(blocking=False):
            raise RuntimeError("an experiment is already running")
        run_id = f"{next(self._order):04d}-{uuid.uuid4().hex[:6]}"
        run = {"id": run_id, "state": "starting", "progress": 0.0, "preset": spec.preset, "name": spec.name or scn.name,
               "duration_s": scn.duration_s, "mode": scn.mode, "metrics": None, "recording": None, "error": None,
               "started_at": time.time(), "finished_at": None, "scenario": scn.to_dict()}
        self.runs[run_id] = run
        th = threading.Thread(target=self._run, args=(run, spec, scn), daemon=True, name=f"experiment-{run_id}")
        th.start()
        return run

    def _run(self, run: dict[str, Any], spec: ExperimentSpec, scn: Scenario) -> None:
        from server.analysis.records import metrics_from_records

        try:
            self.hub.command({"op": "preset", "scenario": scn.to_dict()}, timeout_s=5.0)
            st = self.hub.loop_status()
            t0_s, seq0 = st["preset"]["t0_s"], st["preset"]["seq0"]
            run["state"] = "running"
            if spec.record:
                rec = self.recordings.start(spec.name or scn.name, spec.notes,
                                            config={"t0_s": t0_s, "seq0": seq0, "scenario": scn.to_dict()},
                                            backlog=True)
                run["recording"] = rec["name"]
            seg = self.hub.seg
            n_total = int(round(scn.duration_s * seg.tick_rate_hz))
            while True:
                done = seg.write_count - seq0
                run["progress"] = min(1.0, done / n_total)
                if done >= n_total:
                    break
                if not self.hub.alive():
                    raise RuntimeError("the control process stopped during the experiment")
                time.sleep(0.05)
            if spec.record:
                # let the recorder drain the last samples before stopping it
                time.sleep(0.3)
                self.recordings.stop()
                from server.analysis.report import report

                rep = report(self.recordings.path_of(run["recording"]))
                run["metrics"] = rep["metrics"]
                run["samples"], run["drops"] = rep.get("samples"), rep.get("drops")
            else:
                # the records from seq0 on (a window sized by an earlier write count would
                # miss the first ones the loop wrote meanwhile)
                recs = seg.since(seq0 - 1, max_records=n_total).records
                recs = recs[(recs["seq"] >= seq0) & (recs["seq"] < seq0 + n_total)]
                run["metrics"] = metrics_from_records(recs, scn)
                run["samples"], run["drops"] = int(recs.size), int(n_total - recs.size)
            run["metrics"] = {k: (v if isinstance(v, float) and math.isfinite(v) else None)
                              for k, v in run["metrics"].items()}
            run["state"] = "done"
            run["progress"] = 1.0
        except Exception as exc:  # noqa: BLE001 - reported through the API
            run["state"] = "failed"
            detail = getattr(exc, "detail", None)  # an HTTPException from the hub: text or field errors
            if isinstance(detail, list):
                detail = "; ".join(str(d.get("msg", d)) if isinstance(d, dict) else str(d) for d in detail)
            run["error"] = str(detail or exc)
            if self.recordings.active is not None and run.get("recording") == self.recordings.active_name:
                try:
                    self.recordings.stop()
                except Exception:  # noqa: BLE001 - already failed; report the run's own error
                    pass
        finally:
            run["finished_at"] = time.time()
            self._busy.release()

    def wait(self, run_id: str, timeout_s: float) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        while self.runs[run_id]["state"] in ("starting", "running") and time.monotonic() < end:
            time.sleep(0.05)
        return self.runs[run_id]


class RunOut(BaseModel):
    """One experiment run."""

    model_config = ConfigDict(extra="forbid")
    id: str
    state: Literal["starting", "running", "done", "failed"]
    progress: float = Field(..., ge=0, le=1, description="fraction of the duration run")
    preset: str | None
    name: str
    duration_s: float
    mode: Literal["position", "force"]
    metrics: dict[str, float | None] | None = Field(..., description="as `sealab sim --json` (when done)")
    recording: str | None
    error: str | None
    started_at: float = Field(..., description="s since the epoch")
    finished_at: float | None
    samples: int | None = None
    drops: int | None = None


def get_runner(request: Request) -> ExperimentRunner:
    return request.app.state.experiments


RunDep = Annotated[ExperimentRunner, Depends(get_runner)]


def _public(run: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in run.items() if k != "scenario"}


def experiments_router() -> APIRouter:
    from server.api.app import api_doc

    r = APIRouter(prefix="/api/experiments", tags=["experiments"])

    @r.post("", summary="run an experiment on the live loop (records it; returns its metrics)",
            **api_doc(RunOut, mutating=True))
    def post_experiment(spec: ExperimentSpec, runner: RunDep) -> dict[str, Any]:
        try:
            run = runner.submit(spec)
        except (ParameterError, ValueError) as exc:
            raise HTTPException(422, [{"loc": ["body"], "msg": str(exc.args[0] if exc.args else exc),
                                       "type": "value_error"}]) from None
        except KeyError as exc:
            raise HTTPException(422, [{"loc": ["body", "preset"], "msg": str(exc.args[0]),
                                       "type": "value_error"}]) from None
        except RuntimeError as exc:
            raise HTTPException(409, str(exc)) from None
        if spec.wait:
            run = runner.wait(run["id"], timeout_s=run["duration_s"] + 60)
        return _public(run)

    @r.get("", summary="all runs of this server, newest first", **api_doc(list[RunOut]))
    def list_experiments(runner: RunDep) -> list[dict[str, Any]]:
        return [_public(r) for r in sorted(runner.runs.values(), key=lambda r: r["id"], reverse=True)]

    @r.get("/{run_id}", summary="one run: state, progress, metrics", **api_doc(RunOut, 404))
    def get_experiment(run_id: str, runner: RunDep) -> dict[str, Any]:
        run = runner.runs.get(run_id)
        if run is None:
            raise HTTPException(404, f"no experiment {run_id!r}")
        return _public(run)

    return r
