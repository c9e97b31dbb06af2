"""From state records (ring, recording) to the signals and metrics of ``control_core``.

The record layout (``server/protocol/layout.py``) and ``SimResult.signals`` name things differently;
this module is the one mapping, used by tests, experiments and reports.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from control_core.metrics import compute_metrics
from control_core.scenario import Scenario

__all__ = ["signals_from_records", "metrics_from_records"]


def _true_or_measured(records: np.ndarray, true: str, measured: str) -> tuple[np.ndarray, bool]:
    x = np.asarray(records[true], dtype=float)
    if x.size and np.all(np.isfinite(x)):
        return x, True
    return np.asarray(records[measured], dtype=float), False


def signals_from_records(records: np.ndarray, mode: str, *, t0_s: float | None = None) -> dict[str, Any]:
    """Per-tick arrays named like ``SimResult.signals`` (``t_s`` from ``t0_s``, default the
    first record).  On hardware (no truth) the measured signals stand in for the true ones;
    ``"truth"`` says which."""
    t = np.asarray(records["t_s"], dtype=float)
    t0 = float(t[0]) if t0_s is None and t.size else float(t0_s or 0.0)
    q, q_true = _true_or_measured(records, "q_true_rad", "q_rad")
    tau_s, tau_true = _true_or_measured(records, "tau_s_true_Nm", "tau_s_Nm")
    ref = records["q_des_rad"] if mode == "position" else records["tau_s_des_Nm"]
    return {
        "t_s": t - t0,
        "ref": np.asarray(ref, dtype=float),
        "q_true_rad": q,
        "theta_true_rad": np.asarray(records["theta_true_rad"], dtype=float),
        "tau_s_true_Nm": tau_s,
        "tau_m_Nm": np.asarray(records["tau_m_applied_Nm"], dtype=float),
        "tau_cmd_Nm": np.asarray(records["tau_m_Nm"], dtype=float),
        "tau_dis_Nm": np.asarray(records["tau_dis_Nm"], dtype=float),
        "d2_hat": np.asarray(records["d2_hat_rad_s2"], dtype=float),
        "d4_hat": np.asarray(records["d4_hat_rad_s2"], dtype=float),
        "d_force_hat": np.asarray(records["d_force_hat_rad_s2"], dtype=float),
        "truth": q_true if mode == "position" else tau_true,
    }


def metrics_from_records(records: np.ndarray, scenario: Scenario, *, t0_s: float | None = None,
                         tau_max_Nm: float | None = None) -> dict[str, float]:
    """The metrics of ``sealab sim`` for records of ``scenario`` run from ``t0_s`` (default:
    the first record)."""
    s = signals_from_records(records, scenario.mode, t0_s=t0_s)
    t = s["t_s"]
    # the tick rate, rounded: t_s differences carry float noise that would move FFT bins
    fs = round(1.0 / float(np.median(np.diff(t))), 3) if t.size > 1 else math.nan
    lim = scenario.controller.tau_max_Nm if tau_max_Nm is None else tau_max_Nm
    y = s["q_true_rad"] if scenario.mode == "position" else s["tau_s_true_Nm"]
    saturated = np.abs(s["tau_cmd_Nm"]) > lim
    return compute_metrics(t, s["ref"] - y, s["tau_m_Nm"], saturated, fs_hz=fs, window_s=scenario.metrics_window(),
                           step=scenario.step_info(), response=y)
