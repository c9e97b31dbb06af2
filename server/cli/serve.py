"""``sealab serve``: the dashboard (control process + server)."""

from __future__ import annotations

import argparse

from server.cli.options import (
    add_backend_arguments,
    add_rate_argument,
    add_shm_argument,
    backend_option_error,
    backend_options,
)

__all__ = ["cmd_serve", "configure"]


def cmd_serve(args: argparse.Namespace) -> int:
    """Run :func:`server.api.serve.serve` with the parsed options."""
    from hardware import BackendInitError
    from server.api.serve import serve

    try:
        return serve(backend=args.backend, backend_options=backend_options(args, args.parser), host=args.host,
                     port=args.port, shm=args.shm, rate_hz=args.rate, viser=not args.no_viser,
                     viser_port=args.viser_port, keep_loop=args.keep_loop,
                     recordings=args.recordings, token=args.token,
                     cors_origins=tuple(args.cors_origin or ()))
    except BackendInitError as exc:  # bad backend options: refused before anything started
        backend_option_error(args.parser, exc)
    return 0  # pragma: no cover - parser.error exits


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``sealab serve``."""
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    add_shm_argument(p)
    add_rate_argument(p)
    p.add_argument("--viser-port", type=int, default=None, help="internal port of the 3D view (default: free port)")
    p.add_argument("--no-viser", action="store_true", help="no 3D view")
    p.add_argument("--keep-loop", action="store_true", help="leave the control process running on exit")
    p.add_argument("--recordings", default=None, metavar="DIR",
                   help="folder of the recordings (default: $SEALAB_RECORDINGS, or recordings/ of the checkout)")
    p.add_argument("--token", default=None, help="API token (env SEALAB_TOKEN); required when not on loopback")
    p.add_argument("--cors-origin", action="append", help="allow this browser origin (repeatable; default none)")
    add_backend_arguments(p)
    p.set_defaults(func=cmd_serve, parser=p)
