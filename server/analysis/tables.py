"""Text tables and figure lines of metrics and benchmarks (``sealab sim``/``sweep``/``bench``)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

from server.protocol.strict_json import json_safe

__all__ = ["METRIC_COLUMNS", "fmt", "format_table", "print_figures"]


METRIC_COLUMNS = ("rms_error", "max_error", "rms_error_window", "rms_error_quiet", "hf_torque_rms",
                  "torque_tv", "peak_torque", "saturated_fraction", "overshoot", "rise_time", "settling_time")


def fmt(v: Any) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4g}"
    return str(v)


def format_table(rows: list[dict[str, Any]], columns: Sequence[str]) -> str:
    """A plain aligned text table."""
    cells = [[str(c) for c in columns]] + [[fmt(r.get(c, math.nan)) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(row, widths)) for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# -- sim --------------------------------------------------------------------------------


def print_figures(figures: dict[str, Any], *, as_json: bool = False) -> None:
    """A benchmark's figures: one strict-JSON object, or a name/value line each."""
    if as_json:
        print(json.dumps(json_safe(figures)))
    else:
        for k, v in figures.items():
            print(f"  {k:36s} {fmt(v)}")
