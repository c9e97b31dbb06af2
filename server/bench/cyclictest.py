"""Measure this machine's wake-up latency with ``cyclictest`` (Debian/Ubuntu package ``rt-tests``).

``cyclictest`` only prints min/avg/max unless asked for a histogram; :func:`run_cyclictest`
runs it with ``--histogram`` and :func:`parse_histogram` turns the output into percentiles,
so the timing panel can show what the kernel itself achieves next to what the Python loop
achieves.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from typing import Any

__all__ = ["APT_PACKAGE", "combine", "parse_histogram", "run_cyclictest"]

APT_PACKAGE = "rt-tests"
"""Debian/Ubuntu package that provides ``/usr/bin/cyclictest``."""

_SUMMARY = re.compile(
    r"^# (Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows):(.*)$"
)
_BIN = re.compile(r"^(\d+)((?:\s+\d+)+)\s*$")


def parse_histogram(text: str, *, threshold_us: float = 100.0) -> dict[str, Any]:
    """Parse ``cyclictest --histogram`` output (any thread count) into latency statistics, µs.

    Bins of all threads are summed. Bin ``b`` holds latencies in [b, b+1) µs; latencies past
    the histogram are counted as overflows, and a percentile that falls among them is
    reported as the maximum latency (flag ``percentile_in_overflow``).

    Returns:
        dict with ``samples``, ``threads``, ``min_us``, ``avg_us``, ``p50_us``, ``p99_us``,
        ``p999_us``, ``max_us``, ``overflows``, ``threshold_us``, ``above_threshold``
        (samples with latency > ``threshold_us``), ``histogram_us`` (number of bins),
        ``percentile_in_overflow`` and ``bins`` ({µs: count}, for :func:`combine`).

    Raises:
        ValueError: the text holds no histogram or no summary (not cyclictest -h output).
    """
    bins: dict[int, int] = {}
    summary: dict[str, list[int]] = {}
    threads = 0
    for line in text.splitlines():
        line = line.strip()
        m = _BIN.match(line)
        if m:
            counts = [int(c) for c in m.group(2).split()]
            threads = max(threads, len(counts))
            b = int(m.group(1))
            bins[b] = bins.get(b, 0) + sum(counts)
            continue
        m = _SUMMARY.match(line)
        if m:
            summary[m.group(1)] = [int(v) for v in m.group(2).split()]
    if not bins or "Max Latencies" not in summary:
        raise ValueError("no cyclictest histogram and summary found in the text")
    overflows = sum(summary.get("Histogram Overflows", [0]))
    in_bins = sum(bins.values())
    samples = in_bins + overflows
    max_us = float(max(summary["Max Latencies"]))
    min_us = float(min(summary.get("Min Latencies", [0])))
    if samples == 0:
        raise ValueError("cyclictest recorded no samples")
    avgs = summary.get("Avg Latencies", [])
    totals = summary.get("Total", [])
    if avgs and len(avgs) == len(totals) and sum(totals) > 0:
        avg_us = sum(a * t for a, t in zip(avgs, totals)) / sum(totals)
    else:
        avg_us = float(sum(b * c for b, c in bins.items())) / max(in_bins, 1)
    out = _stats(bins, overflows, threshold_us=threshold_us, min_us=min_us, max_us=max_us, avg_us=float(avg_us))
    out["threads"] = threads
    return out


def combine(results: list[dict[str, Any]]) -> dict[str, Any]:
    """One set of statistics from several :func:`parse_histogram`/:func:`run_cyclictest`
    results (e.g. runs before and after a measurement): bins and overflows summed, the
    percentiles recomputed over all samples.

    Raises:
        ValueError: no results, or results with different thresholds.
    """
    if not results:
        raise ValueError("nothing to combine")
    thresholds = {r["threshold_us"] for r in results}
    if len(thresholds) != 1:
        raise ValueError(f"results differ in threshold_us: {sorted(thresholds)}")
    bins: dict[int, int] = {}
    for r in results:
        for b, c in r["bins"].items():
            bins[b] = bins.get(b, 0) + c
    n = sum(r["samples"] for r in results)
    out = _stats(bins, sum(r["overflows"] for r in results), threshold_us=thresholds.pop(),
                 min_us=min(r["min_us"] for r in results), max_us=max(r["max_us"] for r in results),
                 avg_us=sum(r["avg_us"] * r["samples"] for r in results) / n)
    out["threads"] = max(r["threads"] for r in results)
    for key in ("interval_us",):
        if all(key in r for r in results):
            out[key] = results[0][key]
    if all("duration_s" in r for r in results):
        out["duration_s"] = sum(r["duration_s"] for r in results)
    return out


def _stats(bins: dict[int, int], overflows: int, *, threshold_us: float, min_us: float, max_us: float,
           avg_us: float) -> dict[str, Any]:
    n_bins = max(bins) + 1
    samples = sum(bins.values()) + overflows
    in_overflow = False

    def percentile(p: float) -> float:
        nonlocal in_overflow
        rank = math.ceil(p / 100.0 * samples)
        cum = 0
        for b in range(n_bins):
            cum += bins.get(b, 0)
            if cum >= rank:
                return float(b)
        in_overflow = True
        return max_us

    above = sum(c for b, c in bins.items() if b > threshold_us)
    if threshold_us < n_bins:
        above += overflows
    return {
        "samples": samples,
        "min_us": min_us,
        "avg_us": float(avg_us),
        "p50_us": percentile(50.0),
        "p99_us": percentile(99.0),
        "p999_us": percentile(99.9),
        "max_us": max_us,
        "overflows": overflows,
        "threshold_us": float(threshold_us),
        "above_threshold": above,
        "histogram_us": n_bins,
        "percentile_in_overflow": in_overflow,
        "bins": dict(bins),
    }


def run_cyclictest(
    duration_s: float = 10.0,
    *,
    interval_us: int = 500,
    threshold_us: float = 100.0,
    priority: int = 80,
    threads: int = 1,
    cpu: int | None = None,
    histogram_us: int = 10_000,
    executable: str = "cyclictest",
) -> tuple[dict[str, Any] | None, str]:
    """Run ``cyclictest`` for ``duration_s`` s at ``interval_us`` µs and parse the result.

    Args:
        duration_s: measurement length, s (converted to a loop count).
        interval_us: wake-up interval, µs (500 = the 2 kHz loop).
        threshold_us: latency above which samples are counted in ``above_threshold``, µs.
        priority: SCHED_FIFO priority of the measuring thread.
        threads: number of measuring threads.
        cpu: pin the threads to this CPU, or None.
        histogram_us: histogram size, µs; longer latencies count as overflows.
        executable: name or path of the cyclictest binary.

    Returns:
        ``(stats, "")`` with the dict of :func:`parse_histogram` plus ``interval_us`` and
        ``duration_s``; or ``(None, reason)`` if cyclictest is not installed (install the
        ``rt-tests`` package), not permitted to run, or failed.

    Raises:
        ValueError: ``duration_s`` or ``interval_us`` not positive.
    """
    if not duration_s > 0 or interval_us <= 0:
        raise ValueError("duration_s and interval_us must be positive")
    exe = shutil.which(executable)
    if exe is None:
        return None, f"{executable} not found: install the {APT_PACKAGE!r} package"
    loops = max(1, round(duration_s * 1e6 / interval_us))
    cmd = [
        exe, "--quiet", "--mlockall", f"--priority={priority}", f"--interval={interval_us}",
        f"--loops={loops}", f"--histogram={histogram_us}", f"--threads={threads}",
    ]  # fmt: skip
    if cpu is not None:
        cmd.append(f"--affinity={cpu}")
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=duration_s * 2 + 10, check=False
        )
    except subprocess.TimeoutExpired:
        return None, f"cyclictest did not finish within {duration_s * 2 + 10:.0f} s"
    except OSError as exc:
        return None, f"cyclictest could not start: {exc}"
    if proc.returncode != 0:
        err = (proc.stderr or proc.stdout).strip().splitlines()
        detail = err[-1] if err else f"exit status {proc.returncode}"
        return None, f"cyclictest failed (not permitted without SCHED_FIFO rights?): {detail}"
    try:
        stats = parse_histogram(proc.stdout, threshold_us=threshold_us)
    except ValueError as exc:
        return None, f"cyclictest output not understood: {exc}"
    stats["interval_us"] = interval_us
    stats["duration_s"] = loops * interval_us / 1e6
    return stats, ""
