"""``sealab report`` and ``sealab recover``: what a recording holds, and a crashed one mended."""

from __future__ import annotations

import argparse
import json
import sys

from server.analysis.tables import fmt
from server.protocol.strict_json import json_safe

__all__ = ["cmd_recover", "cmd_report", "configure"]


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


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``sealab report`` or ``sealab recover``."""
    if name == "report":
        p.add_argument("file", help="a .mcap recording")
        p.add_argument("--plot", metavar="OUT.png")
        p.add_argument("--json", action="store_true")
        p.set_defaults(func=cmd_report)
    else:
        p.add_argument("file")
        p.add_argument("-o", "--output", default=None, help="output path (default: FILE.recovered.mcap)")
        p.add_argument("--json", action="store_true")
        p.set_defaults(func=cmd_recover)
