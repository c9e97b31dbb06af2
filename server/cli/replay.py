"""``sealab _replay`` (hidden): a replay writer process, the control-process stand-in of the
tests and benchmarks (:class:`server.testing.replay.ReplayWriter` starts it)."""

from __future__ import annotations

import argparse

from server.cli.options import add_shm_argument, positive_float

__all__ = ["cmd_replay", "configure"]


def cmd_replay(args: argparse.Namespace) -> int:
    """Run :func:`server.testing.replay.run_replay` with the parsed options."""
    from server.testing.replay import run_replay

    try:
        return run_replay(shm=args.shm, records=args.records, rate_hz=args.rate, tick_rate_hz=args.tick_rate,
                          capacity=args.capacity, go=args.go, loop=args.loop, stamp_now=args.stamp_now)
    except ValueError as exc:
        args.parser.error(str(exc))
    return 0  # pragma: no cover - parser.error exits


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of the replay writer."""
    add_shm_argument(p)
    p.add_argument("--records", required=True, help=".npy file of RECORD_DTYPE records")
    p.add_argument("--rate", type=positive_float, default=2000.0, help="records per second")
    p.add_argument("--tick-rate", type=positive_float, default=2000.0, help="declared in the header, Hz")
    p.add_argument("--capacity", type=int, default=65536)
    p.add_argument("--go", action="store_true", help="wait for a line on stdin before writing")
    p.add_argument("--loop", action="store_true", help="cycle the records forever")
    p.add_argument("--stamp-now", action="store_true", help="t_ns = the commit time")
    p.set_defaults(func=cmd_replay, parser=p)
