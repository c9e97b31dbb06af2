"""The ``sealab`` command line: the only place that parses arguments.

    sealab sim --list | sim PRESET [--set name=value ...] [--duration S] [--json] [--plot F.png]
    sealab sweep PRESET --set name=v1,v2,... [--set ...] [--jobs N] [--json]
    sealab report FILE.mcap [--plot OUT.png] [--json]   |   sealab recover FILE.mcap
    sealab export FILE.mcap --format csv|parquet [--signals a,b] [--from S] [--to S] [-o OUT]
    sealab identify [--url URL] [--kind chirp] [--amplitude A] [--preview] [--use-as-nominal] [--save-as NAME]
    sealab control [--backend NAME] [backend options] [--rate HZ] [--shm NAME] ...
    sealab serve [--backend NAME] [backend options] [--host H] [--port P] ...
    sealab emulated-device --channel HOST:PORT [--listen] ...
    sealab bench WHAT [--seconds S | --quick ...] [--json]      (WHAT: sealab bench --help)

Each subcommand lives in a module of this package (:data:`COMMANDS`) with a function
``configure(name, parser)`` that declares its arguments and sets ``func``; only the module of
the command asked for is imported, so ``sealab sim`` never imports the web server or python-can;
of the backends, only the one the command line names declares its flags
(:func:`server.cli.options.backend_flags_of`), so ``sealab control --backend sim`` never
imports python-can either.
Hidden subcommands (:data:`HIDDEN`) start the processes the product itself runs
(``python -m server.cli _recorder ...``).  The functions they call take typed keyword
arguments; nothing outside this package imports it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["COMMANDS", "HIDDEN", "build_parser", "hidden_parser", "main"]

COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("sim", "run a paper preset in simulation, faster than real time"),
    "sweep": ("sim", "run every combination of parameter values, in parallel"),
    "report": ("recordings", "metrics and the paper-style figure of a recording"),
    "recover": ("recordings", "turn a crashed recording into a valid, indexed file"),
    "export": ("export", "a recording's records as CSV or Parquet"),
    "identify": ("identify", "identify the actuator on a running dashboard: FRFs, fit, use as nominal"),
    "tune": ("tune", "multi-objective tuning of a preset on the simulator (local cores or a Dask cluster)"),
    "profiles": ("tune", "gain and model profiles: list, show, diff, save the live gains, load"),
    "bench": ("bench", "print performance figures"),
    "control": ("control", "run the 2 kHz control process (no server)"),
    "serve": ("serve", "start the dashboard (control process + server)"),
    "emulated-device": ("device", "run the emulated SEA motor driver as a process of its own (CAN over loopback)"),
}
"""Subcommand -> (module of this package, help)."""

HIDDEN: dict[str, tuple[str, str]] = {
    "_recorder": ("record", "the recorder process (started by the server: RecorderProcess)"),
    "_replay": ("replay", "a replay writer process (tests and benchmarks: ReplayWriter)"),
}
"""Subcommands not listed in the help: processes the product and its fixtures start."""


def _configure(name: str, parser: argparse.ArgumentParser, table: dict[str, tuple[str, str]]) -> None:
    module = importlib.import_module(f"{__name__}.{table[name][0]}")
    module.configure(name, parser)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``sealab`` parser; the arguments of ``command`` (or of every command when
    ``command`` is ``"*"``) are declared, the other subcommands only named."""
    p = argparse.ArgumentParser(prog="sealab", description="SEA Lab: experiments on Series Elastic Actuators")
    sub = p.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    for name, (_module, help_) in COMMANDS.items():
        s = sub.add_parser(name, help=help_, description=help_)
        if command in (name, "*"):
            _configure(name, s, COMMANDS)
    return p


def hidden_parser(command: str) -> argparse.ArgumentParser:
    """The parser of the hidden subcommand ``command`` (its arguments, without the name)."""
    p = argparse.ArgumentParser(prog=f"sealab {command}", description=HIDDEN[command][1])
    _configure(command, p, HIDDEN)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``sealab ARGV``; returns the exit status (argparse exits 2 on a usage error)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    first = argv[0] if argv and not argv[0].startswith("-") else None
    if first in HIDDEN:
        args = hidden_parser(first).parse_args(argv[1:])
        return int(args.func(args) or 0)
    from server.cli.options import backend_flags_of, backend_named_in

    command = first if first in COMMANDS else None
    with backend_flags_of(backend_named_in(argv)):  # the named backend's flags, not every one's
        args, left = build_parser(command).parse_known_args(argv)
    if left:  # e.g. a flag of another backend: with every backend's flags, the error names it
        args = build_parser(command).parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
