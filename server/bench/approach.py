"""``sealab bench approach``: the safe start of an experiment (control_core.approach) on the
real control loop over the simulator keeping its state, ticked faster than real time.

Figures of the worst start (the link at rest 1.0 rad from fig4b's start, with its weight):
the approach time, the peak motor torque and its largest step per tick, the reference's
peak velocity, acceleration and jerk, and the tick's compute time during the approach
against the experiment's.  Without ``--quick``, also the matrix the safe-start issue asks
for: every preset from −1.0, −0.5, 0, +0.5 and +1.0 rad (force presets against a wall from
their free side and from rest against the wall), each held to the reset simulator's metrics
(see :func:`server.testing.kept_state.reference_band`), with a pass/fail line per run.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

__all__ = ["bench_approach", "start_positions"]


def start_positions(preset: str) -> tuple[float, ...]:
    """The link angles (rad) a preset is started from in the matrix: −1.0 … +1.0, except
    against a wall (only the free side, and at rest against it) and for the "human"
    environment (its spring pulls 20 N·m/rad towards a target near 0: from 1 rad away that
    is beyond the 8 N·m limit whatever the start does, so ±0.5 rad)."""
    from control_core.scenario import get_preset

    env = get_preset(preset).environment
    if env.get("type") == "wall":
        wall = float(env.get("q_wall_rad", 0.0))
        return tuple(q for q in (-1.0, -0.5, 0.0) if q < wall) + (wall,)
    if env.get("type") == "human":
        return (-0.5, 0.0, 0.5)
    return (-1.0, -0.5, 0.0, 0.5, 1.0)


def _worst(out: dict[str, Any]) -> None:
    from server.testing.kept_state import run_preset_from

    run = run_preset_from("fig4b", -1.0)
    a = run.approach
    T = 1.0 / 2000.0
    q_des = a["q_des_rad"].astype(float)
    v = np.gradient(q_des, T)
    acc = np.gradient(v, T)
    jerk = np.gradient(acc, T)
    trim = slice(5, -5)  # the differences' end effects
    out["worst_start_rad"] = -1.0
    out["approach_s"] = round(run.approach_s, 4)
    out["approach_phases"] = " → ".join(run.phases())
    out["approach_peak_torque_Nm"] = round(float(np.abs(a["tau_m_applied_Nm"]).max()), 4)
    out["approach_saturated_ticks"] = int((np.abs(a["tau_m_Nm"]) >= 8.0).sum())
    out["approach_max_torque_step_Nm"] = round(float(np.abs(np.diff(a["tau_m_applied_Nm"])).max()), 4)
    from control_core.approach import ApproachSettings

    eng = ApproachSettings()
    n_eng = int(round(eng.engage_s / T))  # the rate limit's ticks, from idle's zero torque
    steps = np.abs(np.diff(np.r_[0.0, a["tau_m_applied_Nm"][:n_eng]]))
    out["engagement_max_torque_step_Nm"] = round(float(steps.max()), 4)
    out["engagement_rate_limit_step_Nm"] = eng.engage_rate_Nm_s * T
    out["reference_peak_velocity_rad_s"] = round(float(np.abs(v[trim]).max()), 3)
    out["reference_peak_acceleration_rad_s2"] = round(float(np.abs(acc[trim]).max()), 3)
    out["reference_peak_jerk_rad_s3"] = round(float(np.abs(jerk[trim]).max()), 2)
    out["compute_p99_us_approach"] = round(float(np.percentile(a["compute_ns"], 99)) / 1e3, 1)
    out["compute_p99_us_experiment"] = round(float(np.percentile(run.experiment["compute_ns"], 99)) / 1e3, 1)
    out["experiment_rms_error_rad"] = round(run.metrics["rms_error"], 6)


def bench_approach(quick: bool = False) -> dict[str, Any]:
    """The figures above; ``quick``: the worst start only."""
    from control_core.scenario import PRESETS, get_preset
    from server.testing.kept_state import outside_band, reference_band, run_preset_from

    out: dict[str, Any] = {}
    print("approach from the worst start (fig4b, 1.0 rad away) …", file=sys.stderr, flush=True)
    _worst(out)
    if quick:
        return out
    failed = 0
    total = 0
    for name in PRESETS:
        scn = get_preset(name)
        print(f"{name}: reset reference and band …", file=sys.stderr, flush=True)
        ref = run_preset_from(name, scn.q0_rad, reset=True)
        band = reference_band(scn, ref.metrics)
        for q in start_positions(name):
            run = run_preset_from(name, q)
            sat = int((np.abs(run.approach["tau_m_Nm"]) >= scn.controller.tau_max_Nm).sum())
            bad = outside_band(scn, run.metrics, band) if run.metrics else {"started": (0, 1, 1)}
            ok = not bad and sat == 0 and run.fault == 0
            total += 1
            failed += not ok
            key = f"{name}_from_{q:+.1f}"
            out[f"{key}_approach_s"] = round(run.approach_s, 3)
            out[f"{key}_peak_torque_Nm"] = round(float(np.abs(run.approach["tau_m_applied_Nm"]).max()), 3)
            out[f"{key}_saturated_ticks"] = sat
            out[f"{key}_result"] = "pass" if ok else "FAIL " + ", ".join(
                f"{k}={v[0]:.4g} outside [{v[1]:.4g}, {v[2]:.4g}]" for k, v in bad.items())
            print(f"  from {q:+.1f} rad: {out[f'{key}_result']} (approach {run.approach_s:.2f} s)",
                  file=sys.stderr, flush=True)
    out["matrix_runs"] = total
    out["matrix_failed"] = failed
    return out
