"""``sealab bench WHAT``: the benchmarks of ``server/bench`` (every one of them), by name.

Each benchmark is a function of typed keyword arguments returning its figures; the table
:data:`BENCHMARKS` says where it lives and which options it takes.  Its module is imported
only when it runs (by name: the benchmarks drive the product and its test fixtures from
outside, as a user would).
"""

from __future__ import annotations

import argparse
import importlib
from dataclasses import dataclass
from typing import Any

from server.analysis.tables import print_figures

__all__ = ["BENCHMARKS", "Benchmark", "cmd_bench", "configure"]


@dataclass(frozen=True)
class Benchmark:
    """Where a benchmark lives (``server.bench.<module>.<function>``) and the options it takes."""

    module: str
    function: str
    help: str
    takes: tuple[str, ...] = ("seconds",)
    """The option names (``seconds``, ``rt``, ...) passed to the function as keywords."""


BENCHMARKS: dict[str, Benchmark] = {
    "core": Benchmark("loop", "bench_core", "one control tick, a 20 s preset, a 64-variant sweep", ("quick",)),
    "loop": Benchmark("loop", "bench_loop", "the control process's timing on the simulator, with cyclictest"),
    "recorder": Benchmark("recorder", "bench_recorder", "recording: bytes per sample, drain rate, kill -9 loss"),
    "export": Benchmark("export", "bench_export", "export of a long recording (default 600 s) to Parquet and CSV: "
                        "time, size, peak memory"),
    "can": Benchmark("can", "bench_can", "the CAN path at 2 kHz over the emulated bus, and the emulated moteus and "
                     "ODrive", ("seconds", "rt", "drivers")),
    "panel": Benchmark("panel", "bench_panel", "sample-to-browser latency, redraw rate, server CPU (chromium)"),
    "load": Benchmark("load", "bench_load", "the whole system under streams, REST load and a recording",
                      ("seconds", "clients", "rps")),
    "shm": Benchmark("shm", "bench_shm", "shared memory: record write, window read, command round trip"),
    "approach": Benchmark("approach", "bench_approach", "the safe start: approach time, torque and jerk; the "
                          "kept-state matrix of every preset (not with --quick)", ("quick",)),
    "start": Benchmark("start", "bench_start", "a control process starting on the CPU of a running one: the "
                       "running loop's worst lateness meanwhile against the machine's quiet figure", ("quick",)),
    "waiter": Benchmark("waiter", "bench_waiter", "the periodic waiter's wake-up lateness alone",
                        ("seconds", "period_us", "spin_us", "priority", "cpu")),
    "identify": Benchmark("identify", "bench_identify", "the identification experiment: loop time, analysis time "
                          "(FRFs + fit), the fit's errors, the loop's lateness while it runs"),
    "scope": Benchmark("scope", "bench_scope", "the oscilloscope: scroll-back, statistics and spectrum requests, "
                       "trigger to capture shown in the panel and pan/zoom fps on a 60 000-sample "
                       "capture (Chromium), the loop's lateness with a trigger armed", ("seconds", "quick")),
    "tune": Benchmark("tune", "bench_tune", "tuning: fig4b trials/s on the local pool vs a 2-worker Dask cluster on "
                      "loopback (overhead %), a 200-trial study's time (not with --quick)", ("quick",)),
    "foxglove": Benchmark("foxglove", "bench_foxglove", "the live Foxglove stream at full rate: samples lost, "
                          "server and bridge CPU, the loop beside cyclictest"),
}

_FLAGS = {"seconds": "--seconds", "quick": "--quick", "clients": "--clients", "rps": "--rps", "rt": "--rt",
          "period_us": "--period-us", "spin_us": "--spin-us", "priority": "--priority", "cpu": "--cpu",
          "drivers": "--drivers"}


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the benchmark ``args.what`` with the options it takes; print its figures."""
    bench = BENCHMARKS[args.what]
    given = {k for k in _FLAGS if getattr(args, k) is not None and getattr(args, k) is not False}
    extra = sorted(given - set(bench.takes))
    if extra:
        takes = ", ".join(_FLAGS[k] for k in bench.takes) or "none"
        args.parser.error(f"argument {_FLAGS[extra[0]]}: not an option of bench {args.what} (its options: {takes})")
    kwargs: dict[str, Any] = {k: getattr(args, k) for k in bench.takes if k in given}
    fn = getattr(importlib.import_module(f"server.bench.{bench.module}"), bench.function)
    print_figures(fn(**kwargs), as_json=args.json)
    return 0


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``sealab bench``."""
    p.add_argument("what", choices=list(BENCHMARKS), metavar="WHAT",
                   help="; ".join(f"{k}: {b.help}" for k, b in BENCHMARKS.items()).replace("%", "%%"))  # literal
    p.add_argument("--seconds", type=float, default=None, metavar="S",
                   help="duration of the timed runs, s (default: the benchmark's; 60 for loop, recorder, can, "
                        "panel, load, foxglove; 3 for shm; 10 for waiter; the recording's length for export, 600)")
    p.add_argument("--quick", action="store_true", help="core: skip the sweep; approach: the worst start only; "
                   "start: 2 starts, not 5; scope: a tenth of the sizes, no targets")
    p.add_argument("--clients", type=int, default=None, help="load: streaming WebSocket clients (default 20)")
    p.add_argument("--rps", type=float, default=None, help="load: REST requests per second (default 200)")
    p.add_argument("--rt", action="store_true", help="can: run the measuring loop real-time (SCHED_FIFO)")
    p.add_argument("--drivers", default=None, metavar="LIST",
                   help="can: the emulated third-party drivers measured too: moteus,odrive (default), or none")
    p.add_argument("--period-us", type=float, default=None, metavar="US", help="waiter: period, µs (default 500)")
    p.add_argument("--spin-us", type=float, default=None, metavar="US", help="waiter: spin, µs (default 100)")
    p.add_argument("--priority", type=int, default=None, help="waiter: SCHED_FIFO priority (default: none)")
    p.add_argument("--cpu", type=int, default=None, help="waiter: CPU to pin to (default: none)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench, parser=p)
