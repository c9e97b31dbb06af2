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
    from server.api.foxglove_live import PortBusy
    from server.api.serve import WebPortBusy, serve

    if not 0 <= args.port <= 65535:
        args.parser.error(f"argument --port: {args.port} is not a port (0-65535; 0: a free one)")
    if args.foxglove_port is not None and not 0 <= args.foxglove_port <= 65535:
        args.parser.error(f"argument --foxglove-port: {args.foxglove_port} is not a port (0-65535; 0: a free one)")

    try:
        return serve(backend=args.backend, backend_options=backend_options(args, args.parser), host=args.host,
                     port=args.port, shm=args.shm, rate_hz=args.rate, viser=not args.no_viser,
                     viser_port=args.viser_port, keep_loop=args.keep_loop,
                     recordings=args.recordings, token=args.token,
                     cors_origins=tuple(args.cors_origin or ()), foxglove=not args.no_foxglove,
                     foxglove_port=args.foxglove_port)
    except BackendInitError as exc:  # bad backend options: refused before anything started
        backend_option_error(args.parser, exc)
    except WebPortBusy as exc:  # refused before anything started
        hint = "another sealab serve? choose another port; 0: a free one" if exc.in_use else "see --host"
        args.parser.error(f"argument --port: {exc} ({hint})")
    except PortBusy as exc:  # refused before anything started
        args.parser.error(f"argument --foxglove-port: {exc} (choose another port, or --no-foxglove)")
    return 0  # pragma: no cover - parser.error exits


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``sealab serve``."""
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000,
                   help="port (default 8000; 0: a free one, printed with the panel's address)")
    add_shm_argument(p)
    add_rate_argument(p)
    p.add_argument("--viser-port", type=int, default=None, help="internal port of the 3D view (default: free port)")
    p.add_argument("--no-viser", action="store_true", help="no 3D view")
    p.add_argument("--keep-loop", action="store_true", help="leave the control process running on exit")
    p.add_argument("--recordings", default=None, metavar="DIR",
                   help="folder of the recordings (default: $SEALAB_RECORDINGS, or recordings/ of the checkout)")
    p.add_argument("--token", default=None, help="API token (env SEALAB_TOKEN); required when not on loopback")
    p.add_argument("--cors-origin", action="append", help="allow this browser origin (repeatable; default none)")
    fox = p.add_mutually_exclusive_group()
    fox.add_argument("--foxglove-port", type=int, default=None, metavar="PORT",
                     help="port of the live Foxglove WebSocket server, on --host (default: --port + 1, i.e. 8001; "
                          "0: a free port; same token and origin rules as the API; docs/foxglove.md)")
    fox.add_argument("--no-foxglove", action="store_true", help="no Foxglove WebSocket server")
    add_backend_arguments(p)
    p.set_defaults(func=cmd_serve, parser=p)
