"""Identification experiments on the live loop: the runner behind ``POST /api/identify``
(routes in ``server/api/routes/identify.py``), and "use as nominal".

A run is checked first (the preview from the loop's nominal model and limits refuses an
excitation that would hit them: nothing starts), then sent to the loop as one ``identify``
command, recorded (the spec, the nominal model and the hold's gains in the recording's
config), waited for in loop time (progress from the ring), and analysed
(``server/analysis/identification.py``).  It shares the experiment runner's lock: one
experiment or identification at a time; the e-stop, a fault or ``disable`` stop it like
any experiment.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
import uuid
from typing import Any

from control_core.identification import ExcitationError, ExcitationSpec, IdentificationSpec, preview
from control_core.params import NominalModel, PlantParams, SafetyLimits
from server.api.experiments import ExperimentRunner
from server.api.models import FieldErrors, IdentifyBody

__all__ = ["IdentificationRunner", "loop_preview", "nominal_payload"]


_EXCITATION_FIELDS = frozenset(f.name for f in dataclasses.fields(ExcitationSpec))


def _field_errors(exc: ExcitationError) -> FieldErrors:
    """An :class:`ExcitationError` as :class:`FieldErrors` at its field of the body's spec."""
    field = exc.field or ""
    if field.startswith("excitation.") or field in _EXCITATION_FIELDS:
        loc: tuple[str, ...] = ("spec", "excitation", field.removeprefix("excitation."))
    else:
        loc = ("spec", field) if field else ("spec",)
    return FieldErrors([(loc, str(exc))])


def _spec(body_spec: dict[str, Any], tick_rate_hz: float) -> IdentificationSpec:
    """The spec of a validated body; bad combinations (f1 above Nyquist, too short) as
    :class:`FieldErrors` at their field."""
    try:
        spec = IdentificationSpec.from_dict(body_spec)
        spec.excitation.check_rate(tick_rate_hz)
    except ExcitationError as exc:
        raise _field_errors(exc) from None
    return spec


def loop_preview(hub: Any, body_spec: dict[str, Any]) -> tuple[IdentificationSpec, dict[str, Any]]:
    """The spec and its preview against the loop's nominal model, torque limit, safety
    limits and (simulator) weight."""
    fs = float(hub.seg.tick_rate_hz)
    spec = _spec(body_spec, fs)
    status = hub.seg.read_status() or {}
    cfg = status.get("config", {})
    n = NominalModel()
    nominal = NominalModel(J_m=cfg.get("nominal.J_m", n.J_m), J_l=cfg.get("nominal.J_l", n.J_l),
                           k=cfg.get("nominal.k", n.k), b_m=cfg.get("nominal.b_m", n.b_m),
                           b_l=cfg.get("nominal.b_l", n.b_l))
    weight = float((status.get("sim") or {}).get("weight_kg", 0.0) or 0.0)
    safety = {**SafetyLimits().__dict__, **(status.get("safety") or {})}
    gravity = PlantParams(weight_kg=weight).gravity_Nm
    try:  # the plan's own checks (a validation segment too short for f0) at their field
        pv = preview(spec, fs, nominal=nominal, gravity_Nm=gravity, tau_max_Nm=float(cfg.get("tau_max_Nm", 8.0)),
                     deflection_max_rad=float(safety["deflection_max_rad"]),
                     q_limits_rad=(float(safety["q_min_rad"]), float(safety["q_max_rad"])))
    except ExcitationError as exc:
        raise _field_errors(exc) from None
    return spec, pv


def nominal_payload(params: dict[str, Any]) -> dict[str, Any]:
    """The loop's ``nominal`` command for a fitted (or given) model."""
    return {"op": "nominal", "set": {k: float(params[k]) for k in ("J_m", "J_l", "k", "b_m", "b_l") if k in params}}


class IdentificationRunner(ExperimentRunner):
    """Runs one identification at a time in a background thread; keeps the history."""

    def __init__(self, hub: Any, recordings: Any, experiments: ExperimentRunner) -> None:
        super().__init__(hub, recordings)
        self._busy = experiments._busy  # one experiment or identification at a time
        self.results: dict[str, dict[str, Any]] = {}

    def submit_identify(self, body: IdentifyBody) -> dict[str, Any]:  # noqa: D102 - see the class
        spec, pv = loop_preview(self.hub, body.spec.model_dump())
        if not pv["ok"]:
            raise FieldErrors([(("spec", *k.split(".")), v) for k, v in pv["problems"].items()])
        fault = int(self.hub.seg.fault)
        if fault:
            from server.protocol.commands import fault_names

            raise RuntimeError(f"refused: fault latched ({', '.join(fault_names(fault))}); clear it first")
        if not body.record and spec.duration_s > 30:
            raise FieldErrors([(("record",), "without a recording an identification can last at most 30 s")])
        if not self._busy.acquire(blocking=False):
            raise RuntimeError("an experiment is already running")
        run_id = f"id{next(self._order):04d}-{uuid.uuid4().hex[:6]}"
        run = {"id": run_id, "state": "starting", "progress": 0.0, "name": body.name or "identify",
               "duration_s": spec.duration_s, "injection": spec.injection, "spec": spec.to_dict(), "preview": pv,
               "recording": None, "error": None, "result": None, "started_at": time.time(), "finished_at": None}
        self.runs[run_id] = run
        threading.Thread(target=self._run_identify, args=(run, body, spec), daemon=True,
                         name=f"identify-{run_id}").start()
        return run

    def _run_identify(self, run: dict[str, Any], body: IdentifyBody, spec: IdentificationSpec) -> None:
        from server.analysis.identification import analyze_records

        try:
            self.hub.command({"op": "identify", "spec": spec.to_dict()}, loc=("body", "spec"), timeout_s=10.0)
            st = self._wait_for_start(run)
            preset = st["preset"]
            config = {"t0_s": preset["t0_s"], "seq0": preset["seq0"], "scenario": preset["scenario"],
                      "identification": preset["identification"], "hold_gains": preset.get("hold_gains"),
                      "approach": preset.get("approach"), "mode": preset["scenario"]["mode"]}
            run["state"] = "running"
            if body.record:
                rec = self.recordings.start(body.name or "identify", body.notes, config=config, backlog=True)
                run["recording"] = rec["name"]
            seg = self.hub.seg
            seq0 = int(preset["seq0"])
            n_total = int(run["preview"]["samples"])  # the plan's length (its parts rounded to ticks)
            while True:
                done = seg.write_count - seq0
                run["progress"] = min(1.0, done / n_total)
                if done >= n_total:
                    break
                fault = int(seg.fault)
                if fault:
                    from server.protocol.commands import fault_names

                    raise RuntimeError(f"stopped: fault latched ({', '.join(fault_names(fault))})")
                status = self.hub.loop_status()
                if (status.get("preset") or {}).get("seq0") != seq0:
                    raise RuntimeError("stopped: the identification was replaced or ended (mode, reference, "
                                       "disable or another experiment)")
                why = self.hub.gone()
                if why:
                    raise RuntimeError(f"stopped during the identification: {why}")
                time.sleep(0.05)
            run["state"] = "analysing"
            if body.record:
                time.sleep(0.3)  # let the recorder drain the last samples
                self.recordings.stop()
                from server.recording.mcap_io import load_recording

                rec = load_recording(self.recordings.path_of(run["recording"]))
                records = rec.records
            else:
                records = seg.since(seq0 - 1, max_records=n_total).records
            result = _finite(analyze_records(records, config, float(seg.tick_rate_hz)))
            self.results[run["id"]] = result
            run["result"] = _summary(result)
            run["state"] = "done"
            run["progress"] = 1.0
        except Exception as exc:  # noqa: BLE001 - reported through the API
            detail = getattr(exc, "detail", None)
            if isinstance(detail, list):
                detail = "; ".join(str(d.get("msg", d)) if isinstance(d, dict) else str(d) for d in detail)
            if self.recordings.active is not None and run.get("recording") == self.recordings.active_name:
                try:  # the recording is complete (readable) before the run says it failed
                    self.recordings.stop()
                except Exception:  # noqa: BLE001 - already failed; report the run's own error
                    pass
            run["error"] = str(detail or exc)
            run["state"] = "failed"
        finally:
            run["finished_at"] = time.time()
            self._busy.release()

    def wait(self, run_id: str, timeout_s: float) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        while self.runs[run_id]["state"] in ("starting", "approaching", "running", "analysing") \
                and time.monotonic() < end:
            time.sleep(0.05)
        return self.runs[run_id]


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (an interval the data does not bound, a VAF of
    nothing) as None: JSON has no NaN or infinity."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _summary(result: dict[str, Any]) -> dict[str, Any]:
    """What a run shows without its curves: the fit (None when the data does not determine
    the model, ``fit_reason`` says why), bandwidths, averages, timing."""
    clean = {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in
             result["bandwidths_hz"].items()}
    return {"fit": result.get("fit"), "fit_reason": result.get("fit_reason"), "bandwidths_hz": clean,
            "n_averages": result["n_averages"],
            "resolution_hz": result["resolution_hz"], "band_hz": result["band_hz"], "samples": result["samples"],
            "analysis_s": result["analysis_s"], "warnings": result["warnings"]}
