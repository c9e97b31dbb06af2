"""Sweeps of the simulated experiments: one point per process, progress on the terminal."""

from __future__ import annotations

import math
import sys
import time
from typing import Any

from control_core.scenario import apply_settings, get_preset, simulate

__all__ = ["progress_bar", "run_one"]


def progress_bar(done: int, total: int, started_s: float, stream=sys.stderr, width: int = 30) -> None:
    """Draw a one-line progress bar with elapsed time and an ETA (only on a terminal or
    when asked; otherwise one line per 10 %)."""
    frac = done / total if total else 1.0
    elapsed = time.monotonic() - started_s
    eta = elapsed / frac - elapsed if frac > 0 else math.nan
    bar = "#" * int(round(frac * width))
    line = f"[{bar:<{width}}] {done}/{total}  {elapsed:5.1f} s elapsed"
    if done < total and math.isfinite(eta):
        line += f", ~{eta:4.0f} s left"
    if stream.isatty():
        stream.write("\r" + line + ("\n" if done == total else ""))
    elif done == total or (total >= 10 and done % max(1, total // 10) == 0) or total < 10:
        stream.write(line + "\n")
    stream.flush()


def run_one(job: tuple[str, dict[str, Any], float | None]) -> dict[str, Any]:
    """One point of a sweep: the preset with ``settings`` simulated for ``duration`` s (None:
    the preset's own); its metrics."""
    preset, settings, duration = job
    scn = apply_settings(get_preset(preset), settings)
    res = simulate(scn, duration_s=duration)
    return res.metrics()
