"""``sealab bench identify``: the identification experiment's figures.

* the experiment on the real control loop ticked by hand (the simulator, faster than real
  time): its loop time (≤ 30 s at the default excitation), wall time, the tick's compute
  time while the excitation runs against before it;
* the analysis (FRFs + fit + validation) of its records: wall time (≤ 5 s), the fit's
  errors against the simulator's true plant;
* the same experiment paced in real time (``ControlLoop.run``, in this process): the loop's
  lateness before and while it runs.

``--seconds S`` sets the excitation's length (default 24 s, the default experiment); short
runs raise f0 so that the signal holds four of its periods and drop the validation.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

import numpy as np

__all__ = ["bench_identify"]


def _spec(seconds: float | None) -> dict[str, Any]:
    if seconds is None:
        return {}
    s = max(0.5, float(seconds))
    f0 = max(1.0, 4.0 / s)
    return {"excitation": {"duration_s": s, "f0_hz": f0, "fade_s": min(0.25, 0.05 * s)},
            "validation_s": 0.0 if s < 12 else 3.0}


def _errors(fit: dict[str, Any]) -> dict[str, float]:
    from control_core.identification import TwoMassModel
    from control_core.params import PlantParams

    true = PlantParams()
    p = fit["params"]
    res = TwoMassModel(true.J_m, true.J_l_total, true.k).resonance_hz
    return {"k_error_pct": 100 * (p["k"] / true.k - 1), "J_m_error_pct": 100 * (p["J_m"] / true.J_m - 1),
            "J_l_error_pct": 100 * (p["J_l"] / true.J_l_total - 1),
            "resonance_error_pct": 100 * (fit["resonance_hz"] / res - 1)}


def _realtime(spec: dict[str, Any]) -> dict[str, Any]:
    """The experiment paced in real time: lateness before it (1 s of hold) and while it runs."""
    import os

    from server.bench.loop import timing_figures
    from server.ipc.shm import StateSegment
    from server.loop.control import ControlLoop
    from server.testing.kept_state import sim_backend

    seg = StateSegment.create(f"sealab-bident-{os.getpid()}", capacity=2**17)
    b = sim_backend()
    try:
        b.open()
        lp = ControlLoop(b, seg)
        state: dict[str, Any] = {}

        def drive() -> None:
            time.sleep(1.0)
            state["first"] = seg.write_count
            seg.send_command({"op": "identify", "spec": spec})

        from control_core.identification import IdentificationSpec

        total = 1.0 + IdentificationSpec.from_dict(spec).duration_s + 3.0
        th = threading.Thread(target=drive, daemon=True)
        th.start()
        lp.run(duration_s=total, stop=lambda: lp.preset is not None and lp.preset.get("seq0") is not None
               and lp.ticks >= lp.preset["seq0"] + IdentificationSpec.from_dict(spec).duration_s * 2000)
        th.join()
        recs = seg.window(min(lp.ticks, seg.capacity - 1))
        seq0 = (lp.preset or {}).get("seq0") or state.get("first", 0)
        before = recs[recs["seq"] < state.get("first", 0)]
        during = recs[recs["seq"] >= seq0]
        out = {}
        for name, r in (("before", before), ("during", during)):
            if r.size:
                out[name] = timing_figures(r["lateness_ns"], r["compute_ns"])
        return out
    finally:
        try:
            b.close()
        finally:
            seg.close(unlink=True)


def bench_identify(seconds: float | None = None) -> dict[str, Any]:
    """The figures of the module docstring."""
    from server.analysis.identification import analyze_records
    from server.testing.identification import run_identification

    spec = _spec(seconds)
    print("bench identify: the experiment on the loop, faster than real time ...", file=sys.stderr, flush=True)
    run = run_identification(spec, q_start_rad=0.3)
    seq0 = int(run.config["seq0"])
    n = int(round(float(run.config["scenario"]["duration_s"]) * 2000))
    recs = run.records
    exp = recs[(recs["seq"] >= seq0) & (recs["seq"] < seq0 + n)]
    hold = recs[recs["seq"] < seq0]
    started = time.perf_counter()
    res = analyze_records(recs, run.config, 2000.0)
    analysis_s = time.perf_counter() - started
    fit = res["fit"]
    print("bench identify: the same in real time ...", file=sys.stderr, flush=True)
    rt = _realtime(spec)
    return {
        "experiment_loop_s": n / 2000.0,
        "approach_s": float((seq0 - recs["seq"][0]) / 2000.0),
        "experiment_wall_s_hand_ticked": run.loop_s,
        "compute_us_p50_before": float(np.percentile(hold["compute_ns"], 50) / 1e3) if hold.size else None,
        "compute_us_p50_during": float(np.percentile(exp["compute_ns"], 50) / 1e3),
        "compute_us_p99_during": float(np.percentile(exp["compute_ns"], 99) / 1e3),
        "analysis_s": analysis_s,
        "n_averages": res["n_averages"], "resolution_hz": res["resolution_hz"],
        **(_errors(fit) if fit else {"fit_reason": res["fit_reason"]}),
        "vaf": fit.get("vaf") if fit else None, "coulomb_m_Nm": fit["coulomb"].get("coulomb_m_Nm") if fit else None,
        "realtime_lateness": rt,
    }
