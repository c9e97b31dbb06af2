"""``sealab control``: the 2 kHz control process alone (``sealab serve`` starts it too)."""

from __future__ import annotations

import argparse
import sys

from server.cli.options import (
    add_backend_arguments,
    add_rate_argument,
    add_shm_argument,
    backend_option_error,
    backend_options,
)
from server.settings import cpu_latency_us_default, spin_us_default

__all__ = ["cmd_control", "configure", "cpu_latency_us"]


def cpu_latency_us(text: str) -> int | None:
    """``--cpu-latency-us``: an integer ≥ 0 (µs), or ``off`` (None: no limit)."""
    if str(text).strip().lower() == "off":
        return None
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0 or 'off', got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0 or 'off', got {v}")
    return v


def cmd_control(args: argparse.Namespace) -> int:
    """Run the control process (:func:`server.loop.control.run_process`) with the parsed options."""
    from hardware import BackendInitError, BackendOptionError
    from server.loop.control import run_process

    try:
        return run_process(backend=args.backend, backend_options=backend_options(args, args.parser),
                           rate_hz=args.rate, shm=args.shm, realtime=not args.no_rt, rt_priority=args.rt_priority,
                           cpu=args.cpu, duration_s=args.duration, cpu_latency_us=args.cpu_latency_us,
                           spin_us=args.spin_us)
    except BackendOptionError as exc:  # raised before anything started
        backend_option_error(args.parser, exc)
    except BackendInitError as exc:
        print(f"sealab control: {exc}", file=sys.stderr)
        return 1
    return 0  # pragma: no cover - parser.error exits


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``sealab control``."""
    add_rate_argument(p)
    add_shm_argument(p)
    p.add_argument("--rt-priority", type=int, default=80, help="SCHED_FIFO priority (if permitted; default 80)")
    p.add_argument("--cpu", type=int, default=None, help="CPU to pin the loop to (default: the last)")
    p.add_argument("--no-rt", action="store_true", help="no real-time scheduling or pinning")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--cpu-latency-us", type=cpu_latency_us, default=cpu_latency_us_default(), metavar="US|off",
                   help="longest CPU idle-exit latency while the loop runs, µs (0: idle CPUs poll, the best "
                        "timing, more power; 'off': no limit; default $SEALAB_CPU_LATENCY_US or 0)")
    p.add_argument("--spin-us", type=float, default=spin_us_default(), metavar="US",
                   help="busy-wait this long before each deadline, µs (more: fewer late wake-ups, more CPU; "
                        "default $SEALAB_SPIN_US or 100)")
    add_backend_arguments(p)
    p.set_defaults(func=cmd_control, parser=p)
