"""Scripted experiments on the live loop: the runner behind ``POST /api/experiments``
(the routes are ``server/api/routes/experiments.py``, the body :class:`ExperimentSpec`).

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
from typing import Any

from control_core.scenario import Scenario
from server.api.models import ExperimentSpec, FieldErrors

__all__ = ["ExperimentRunner"]


class ExperimentRunner:
    """Runs one experiment at a time in a background thread; keeps the history."""

    def __init__(self, hub: Any, recordings: Any) -> None:
        self.hub = hub
        self.recordings = recordings
        self.runs: dict[str, dict[str, Any]] = {}
        self._order = itertools.count(1)
        self._busy = threading.Lock()

    def submit(self, spec: ExperimentSpec) -> dict[str, Any]:
        """Validate and start ``spec``; raises :class:`FieldErrors` (bad), RuntimeError (a
        fault is latched, or another experiment is running)."""
        scn = spec.scenario()
        if spec.record is False and scn.duration_s > 30:
            raise FieldErrors([((), "without a recording an experiment can last at most 30 s (the ring's length)")])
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
            self.hub.command({"op": "preset", "scenario": scn.to_dict(), "reset": spec.reset}, timeout_s=5.0)
            st = self._wait_for_start(run)
            t0_s, seq0 = st["preset"]["t0_s"], st["preset"]["seq0"]
            run["state"] = "running"
            if spec.record:
                # the backlog holds the approach too (marked by the records' phase); the
                # metrics count from the experiment's own start (t0_s, seq0)
                rec = self.recordings.start(spec.name or scn.name, spec.notes,
                                            config={"t0_s": t0_s, "seq0": seq0, "scenario": scn.to_dict(),
                                                    "approach": st["preset"].get("approach"),
                                                    "reset": st["preset"].get("reset")},
                                            backlog=True)
                run["recording"] = rec["name"]
            seg = self.hub.seg
            n_total = int(round(scn.duration_s * seg.tick_rate_hz))
            while True:
                done = seg.write_count - seq0
                run["progress"] = min(1.0, done / n_total)
                if done >= n_total:
                    break
                why = self.hub.gone()
                if why:
                    raise RuntimeError(f"stopped during the experiment: {why}")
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

    #: longest an approach may take before the run fails, s (loop time is not needed: the
    #: loop's own settle timeouts end an approach that cannot finish long before)
    APPROACH_TIMEOUT_S = 120.0

    def _wait_for_start(self, run: dict[str, Any]) -> dict[str, Any]:
        """Wait until the loop started the experiment (its approach ended); returns the loop's
        status then.  Raises RuntimeError if the approach failed, a fault latched, or the
        preset was replaced or stopped meanwhile."""
        from server.api.hub import approach_status

        end = time.monotonic() + self.APPROACH_TIMEOUT_S
        while True:
            st = self.hub.loop_status()
            preset = st.get("preset")
            if preset and preset.get("t0_s") is not None:
                if preset.get("approach") is not None:
                    run["approach"] = approach_status(st, None) | {"phase": "run", "progress": 1.0}
                return st
            if st.get("fault"):
                raise RuntimeError(f"fault during the approach: {', '.join(st.get('fault_names', []))}: "
                                   f"{st.get('fault_reason', '')}")
            if preset is None:
                raise RuntimeError("the approach was stopped (mode idle, disable, or another command)")
            ap = approach_status(st, self.hub.client.latest())
            run["state"], run["approach"] = "approaching", ap
            if ap["phase"] == "failed":
                raise RuntimeError(f"the approach to the start failed: {ap['error']}")
            why = self.hub.gone()
            if why:
                raise RuntimeError(f"stopped during the approach: {why}")
            if time.monotonic() > end:
                raise RuntimeError(f"the approach did not end within {self.APPROACH_TIMEOUT_S:g} s")
            time.sleep(0.05)

    def wait(self, run_id: str, timeout_s: float) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        while self.runs[run_id]["state"] in ("starting", "approaching", "running") and time.monotonic() < end:
            time.sleep(0.05)
        return self.runs[run_id]
