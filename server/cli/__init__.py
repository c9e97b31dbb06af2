"""The ``sealab`` command line.

    sealab sim --list
    sealab sim PRESET [--set name=value ...] [--duration S] [--json] [--plot FILE.png]
    sealab sweep PRESET --set name=v1,v2,... [--set ...] [--jobs N] [--json]
    sealab bench core [--json]

Later subcommands (the control process, the dashboard, recordings) register themselves in
``SUBCOMMANDS`` below.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from server.analysis.sweep import progress_bar, run_one
from server.analysis.tables import METRIC_COLUMNS, fmt, format_table, print_figures
from server.protocol.strict_json import json_safe

__all__ = ["main", "parse_settings", "progress_bar"]


def parse_settings(items: Sequence[str] | None, *, allow_lists: bool = False) -> dict[str, Any]:
    """``["a=1", "b=x"]`` → ``{"a": "1", "b": "x"}``; with ``allow_lists`` values split on
    commas into lists.  Raises ``ValueError`` for an item without ``=``."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set expects name=value, got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip()
        if not k:
            raise ValueError(f"--set expects name=value, got {item!r}")
        out[k] = [x.strip() for x in v.split(",") if x.strip()] if allow_lists else v.strip()
        if allow_lists and not out[k]:
            raise ValueError(f"--set {k}= needs at least one value")
    return out


def cmd_sim(args: argparse.Namespace) -> int:
    from control_core.params import ParameterError
    from control_core.scenario import PRESETS, apply_settings, get_preset, simulate

    if args.list or not args.preset:
        for name, scn in PRESETS.items():
            print(f"{name:7s} {scn.mode:8s} {scn.description}")
        return 0
    try:
        scn = apply_settings(get_preset(args.preset), parse_settings(args.set))
        if args.duration is not None:
            scn = apply_settings(scn, {"duration_s": args.duration})
    except (KeyError, ValueError, ParameterError) as exc:
        print(f"sealab sim: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    started = time.monotonic()
    show = (lambda f: progress_bar(int(f * 100), 100, started)) if (sys.stderr.isatty() and not args.json) else None
    result = simulate(scn, progress=show)
    wall = time.monotonic() - started
    metrics = result.metrics()
    if args.plot:
        from server.analysis.plotting import plot_run

        plot_run(result.signals, mode=scn.mode, title=f"{scn.name}: {scn.description}", path=args.plot,
                 window_s=scn.metrics_window(),
                 metrics={k: metrics[k] for k in ("rms_error", "hf_torque_rms", "peak_torque")})
    if args.json:
        print(json.dumps(json_safe({"preset": args.preset, "params": scn.params(), "metrics": metrics})))
    else:
        print(f"{scn.name}: {scn.description}")
        print(f"paper's claim: {scn.claim}")
        print(f"simulated {scn.duration_s:g} s in {wall:.2f} s ({scn.duration_s / wall:.1f}x real time)")
        unit = "rad" if scn.mode == "position" else "N·m"
        units = {"rms_error": unit, "max_error": unit, "rms_error_window": unit, "rms_error_quiet": unit,
                 "hf_torque_rms": "N·m", "torque_tv": "N·m/s", "peak_torque": "N·m", "saturated_fraction": "",
                 "overshoot": "", "rise_time": "s", "settling_time": "s"}
        for k, v in metrics.items():
            print(f"  {k:20s} {fmt(v):>12s} {units.get(k, '')}")
        if args.plot:
            print(f"figure: {args.plot}")
    return 0


# -- sweep ------------------------------------------------------------------------------

def cmd_sweep(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from control_core.params import ParameterError
    from control_core.scenario import apply_settings, get_preset

    try:
        grid = parse_settings(args.set, allow_lists=True)
        if not grid:
            raise ValueError("give at least one --set name=v1,v2,...")
        base = get_preset(args.preset)
        names = list(grid)
        combos = [dict(zip(names, values)) for values in itertools.product(*(grid[n] for n in names))]
        for c in combos:  # validate everything before starting anything
            apply_settings(base, c)
    except (KeyError, ValueError, ParameterError) as exc:
        print(f"sealab sweep: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    jobs = args.jobs or os.cpu_count() or 1
    started = time.monotonic()
    results: list[dict[str, Any] | None] = [None] * len(combos)
    progress_bar(0, len(combos), started)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(run_one, (args.preset, c, args.duration)): i for i, c in enumerate(combos)}
        for done, fut in enumerate(as_completed(futures), 1):
            results[futures[fut]] = fut.result()
            progress_bar(done, len(combos), started)
    wall = time.monotonic() - started
    rows = [{**c, **(m or {})} for c, m in zip(combos, results)]
    if args.json:
        print(json.dumps(json_safe({"preset": args.preset, "grid": grid, "wall_s": wall,
                                      "runs": [{"settings": c, "metrics": m} for c, m in zip(combos, results)]})))
    else:
        cols = names + [c for c in METRIC_COLUMNS if any(math.isfinite(r.get(c, math.nan)) for r in rows)]
        print(format_table(rows, cols))
        print(f"{len(combos)} runs of {args.preset} in {wall:.1f} s on {jobs} processes")
    return 0


# -- bench ------------------------------------------------------------------------------

def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "core":
        from server.bench.loop import bench_core

        figures = bench_core(sweep=not args.quick)
    else:
        import importlib

        module = "loop" if args.what == "loop" else args.what.replace("-", "_")
        try:
            fn = getattr(importlib.import_module(f"server.bench.{module}"), f"bench_{module}")
        except (ImportError, AttributeError):
            print(f"sealab bench: unknown benchmark {args.what!r}; known: {', '.join(BENCHMARKS)}", file=sys.stderr)
            return 2
        figures = fn(args)
    print_figures(figures, as_json=args.json)
    return 0


BENCHMARKS = ("core", "loop", "recorder", "can", "panel", "load")


# -- recordings -------------------------------------------------------------------------

def cmd_report(args: argparse.Namespace) -> int:
    from server.analysis.report import plot_report, report
    from server.recording.mcap_io import RecordingError

    try:
        rep = report(args.file)
        if args.plot:
            plot_report(args.file, args.plot)
    except (RecordingError, OSError, ValueError) as exc:
        print(f"sealab report: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(json_safe(rep)))
    else:
        print(f"{args.file}: {rep.get('name', '')} ({rep.get('mode')}, {rep.get('samples')} samples, "
              f"{rep.get('drops')} dropped)")
        for w in rep.get("warnings", []):
            print(f"  warning: {w}")
        for k, v in rep["metrics"].items():
            print(f"  {k:20s} {fmt(v):>12s}")
        if args.plot:
            print(f"figure: {args.plot}")
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from server.recording.mcap_io import RecordingError, recover

    try:
        info = recover(args.file, args.output)
    except (RecordingError, OSError) as exc:
        print(f"sealab recover: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(json_safe(info)) if args.json else
          f"recovered {info.get('samples')} samples into {info.get('path')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sealab", description="SEA Lab: experiments on Series Elastic Actuators")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="run a paper preset in simulation, faster than real time")
    s.add_argument("preset", nargs="?", help="preset name (see --list)")
    s.add_argument("--list", action="store_true", help="list the presets")
    s.add_argument("--set", action="append", metavar="NAME=VALUE", help="override a parameter (repeatable)")
    s.add_argument("--duration", type=float, metavar="S", help="simulated duration, s")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--plot", metavar="FILE.png", help="draw the paper-style figure")
    s.set_defaults(func=cmd_sim)

    w = sub.add_parser("sweep", help="run every combination of parameter values, in parallel")
    w.add_argument("preset")
    w.add_argument("--set", action="append", metavar="NAME=V1,V2,...", help="values to sweep (repeatable)")
    w.add_argument("--duration", type=float, metavar="S")
    w.add_argument("--jobs", type=int, default=0, help="worker processes (default: all cores)")
    w.add_argument("--json", action="store_true")
    w.set_defaults(func=cmd_sweep)

    r = sub.add_parser("report", help="metrics and the paper-style figure of a recording")
    r.add_argument("file", help="a .mcap recording")
    r.add_argument("--plot", metavar="OUT.png")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_report)

    rc = sub.add_parser("recover", help="turn a crashed recording into a valid, indexed file")
    rc.add_argument("file")
    rc.add_argument("-o", "--output", default=None, help="output path (default: FILE.recovered.mcap)")
    rc.add_argument("--json", action="store_true")
    rc.set_defaults(func=cmd_recover)

    b = sub.add_parser("bench", help="print performance figures")
    b.add_argument("what", help=" | ".join(BENCHMARKS))
    b.add_argument("--seconds", type=float, default=60.0, help="duration of timed runs, s")
    b.add_argument("--quick", action="store_true", help="skip the slow parts")
    b.add_argument("--clients", type=int, default=20, help="load: streaming WebSocket clients")
    b.add_argument("--rps", type=float, default=200.0, help="load: REST requests per second")
    b.add_argument("--rt", action="store_true", help="can: run the measuring loop real-time (SCHED_FIFO)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)

    for register in _registered():
        register(sub)
    return p


def _registered() -> list[Callable[[Any], None]]:
    """Subcommands defined in other modules (imported here, so `sealab sim` stays light)."""
    from server.api import serve
    from server.loop import control

    return [control.register, serve.register, *SUBCOMMANDS]


#: Functions ``register(subparsers)`` that add further subcommands.
SUBCOMMANDS: list[Callable[[Any], None]] = []


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
