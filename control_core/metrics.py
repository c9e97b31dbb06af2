"""Experiment metrics, computed on the true (not measured) signals.

Names and units (SI: rad or N·m for errors and torques, s for times):

``rms_error``, ``max_error``   tracking error after ``t_start_s`` (default 1 s)
``rms_error_window``           RMS error inside the disturbance window (NaN if none)
``rms_error_quiet``            RMS error from ``t_start_s`` to the window start (NaN if none)
``hf_torque_rms``              RMS of the motor torque's content above 50 Hz, N·m
``torque_tv``                  total variation of the motor torque per second, N·m/s
``peak_torque``                max |τ_m|, N·m
``saturated_fraction``         fraction of ticks whose command hit the torque limit
``overshoot``                  (steps) peak beyond the final value / step size (fraction)
``rise_time``                  (steps) 10 % → 90 % of the step, s
``settling_time``              (steps) from the step until the error stays within 2 %, s
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["METRIC_NAMES", "STEP_METRIC_NAMES", "compute_metrics", "hf_rms", "step_metrics"]

METRIC_NAMES = ("rms_error", "max_error", "rms_error_window", "rms_error_quiet", "hf_torque_rms",
                "torque_tv", "peak_torque", "saturated_fraction")
STEP_METRIC_NAMES = ("overshoot", "rise_time", "settling_time")


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def hf_rms(x: np.ndarray, fs_hz: float, cutoff_hz: float = 50.0) -> float:
    """RMS of the content of ``x`` above ``cutoff_hz`` (ideal high-pass by FFT)."""
    x = np.asarray(x, dtype=float)
    if x.size < 4:
        return math.nan
    spec = np.fft.rfft(x - x.mean())
    f = np.fft.rfftfreq(x.size, 1.0 / fs_hz)
    spec[f < cutoff_hz] = 0.0
    return _rms(np.fft.irfft(spec, x.size))


def step_metrics(t: np.ndarray, y: np.ndarray, t_step_s: float, y0: float, y1: float,
                 t_end_s: float | None = None, band: float = 0.02) -> dict[str, float]:
    """Overshoot (fraction), 10–90 % rise time and 2 % settling time (s) of ``y`` for a
    step from ``y0`` to ``y1`` at ``t_step_s``, looking until ``t_end_s``.

    Textbook definitions, relative to the response's own final value y_f (the mean of the
    last 0.5 s before ``t_end_s``): a steady-state error (e.g. from a stiffness mismatch)
    shows in ``rms_error``, not here.  NaN where undefined (no step, response never moved).
    """
    out = {"overshoot": math.nan, "rise_time": math.nan, "settling_time": math.nan}
    sel = (t >= t_step_s) & (t < (t_end_s if t_end_s is not None else np.inf))
    ts, yr = t[sel], y[sel]
    if ts.size < 4 or y1 == y0:
        return out
    tail = ts >= ts[-1] - 0.5
    y_final = float(np.mean(yr[tail]))
    size = y_final - y0
    if abs(size) < 0.1 * abs(y1 - y0):
        return out  # the response did not follow the step
    ys = (yr - y0) / size  # normalised: 0 → 1
    out["overshoot"] = float(max(0.0, ys.max() - 1.0))
    if np.any(ys >= 0.1) and np.any(ys >= 0.9):
        out["rise_time"] = float(ts[np.argmax(ys >= 0.9)] - ts[np.argmax(ys >= 0.1)])
    outside = np.nonzero(np.abs(ys - 1.0) > band)[0]
    if outside.size == 0:
        out["settling_time"] = 0.0
    elif outside[-1] < ts.size - 1:
        out["settling_time"] = float(ts[outside[-1] + 1] - t_step_s)
    return out


def compute_metrics(t: np.ndarray, error: np.ndarray, tau_Nm: np.ndarray, saturated: np.ndarray, *,
                    fs_hz: float, window_s: tuple[float, float] | None = None, t_start_s: float = 1.0,
                    step: dict[str, Any] | None = None, response: np.ndarray | None = None) -> dict[str, float]:
    """All metrics of one run.  ``error`` = reference − true response; ``step`` =
    ``{"t_s", "y0", "y1"}`` for step references, with ``response`` the true signal."""
    t = np.asarray(t, dtype=float)
    err = np.asarray(error, dtype=float)
    tau = np.asarray(tau_Nm, dtype=float)
    sat = np.asarray(saturated, dtype=bool)
    sel = t >= t_start_s
    e = err[sel]
    m: dict[str, float] = {
        "rms_error": _rms(e),
        "max_error": float(np.max(np.abs(e))) if e.size else math.nan,
        "rms_error_window": math.nan,
        "rms_error_quiet": math.nan,
        "hf_torque_rms": hf_rms(tau[sel], fs_hz),
        "torque_tv": (float(np.sum(np.abs(np.diff(tau[sel]))) / max(t[sel][-1] - t[sel][0], 1e-12))
                      if e.size > 1 else math.nan),
        "peak_torque": float(np.max(np.abs(tau[sel]))) if e.size else math.nan,
        "saturated_fraction": float(np.mean(sat[sel])) if e.size else math.nan,
    }
    if window_s is not None:
        w0, w1 = window_s
        inside = (t >= max(w0, t_start_s)) & (t < w1)
        before = (t >= t_start_s) & (t < w0)
        m["rms_error_window"] = _rms(err[inside])
        m["rms_error_quiet"] = _rms(err[before])
    if step is not None and response is not None:
        t_end = window_s[0] if window_s is not None and window_s[0] > step["t_s"] else None
        m.update(step_metrics(t, np.asarray(response, dtype=float), step["t_s"], step["y0"], step["y1"], t_end))
    return m
