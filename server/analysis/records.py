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

__all__ = ["RECORD_SIGNALS", "metrics_from_records", "records_from_signals", "signals_from_records"]

RECORD_SIGNALS: tuple[tuple[str, str], ...] = (
    # (record field, SimResult.signals name): the one table, read both ways
    ("q_rad", "q_rad"),
    ("q_dot_rad_s", "q_dot_rad_s"),
    ("theta_rad", "theta_rad"),
    ("theta_dot_rad_s", "theta_dot_true_rad_s"),
    ("q_true_rad", "q_true_rad"),
    ("theta_true_rad", "theta_true_rad"),
    ("q_des_rad", "q_des_rad"),
    ("tau_s_des_Nm", "tau_s_des_Nm"),
    ("tau_m_Nm", "tau_cmd_Nm"),
    ("tau_m_applied_Nm", "tau_m_Nm"),
    ("tau_dis_Nm", "tau_dis_Nm"),
    ("tau_s_true_Nm", "tau_s_true_Nm"),
    ("tau_env_Nm", "tau_env_Nm"),
    ("d2_hat_rad_s2", "d2_hat"),
    ("d2_dot_hat_rad_s3", "d2_dot_hat"),
    ("d2_ddot_hat_rad_s4", "d2_ddot_hat"),
    ("d4_hat_rad_s2", "d4_hat"),
    ("d_force_hat_rad_s2", "d_force_hat"),
    ("sigma", "sigma"),
)
"""Record field (``server/protocol/layout.py``) ↔ signal name of ``SimResult.signals`` and
of the plots.  The tick's motor torque *command* is ``tau_m_Nm`` in the record and
``tau_cmd_Nm`` as a signal; the torque *applied* (after the limit) is ``tau_m_applied_Nm``
in the record and ``tau_m_Nm`` as a signal, as in the simulator."""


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
    out: dict[str, Any] = {sig: np.asarray(records[field], dtype=float) for field, sig in RECORD_SIGNALS}
    out["q_true_rad"], q_true = _true_or_measured(records, "q_true_rad", "q_rad")
    out["tau_s_true_Nm"], tau_true = _true_or_measured(records, "tau_s_true_Nm", "tau_s_Nm")
    out["t_s"] = t - t0
    out["ref"] = out["q_des_rad"] if mode == "position" else out["tau_s_des_Nm"]
    out["truth"] = q_true if mode == "position" else tau_true
    return out


def records_from_signals(records: np.ndarray, signals: dict[str, Any]) -> None:
    """Fill ``records`` (a structured array of the record layout) from signals named as in
    :data:`RECORD_SIGNALS`, in place; fields whose signal is missing are left alone."""
    for field, sig in RECORD_SIGNALS:
        if sig in signals:
            records[field] = signals[sig]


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
