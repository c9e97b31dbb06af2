"""``sealab serve``: start (or reattach to) the control process, then the server.

    sealab serve [--backend sim] [--host 127.0.0.1] [--port 8000]

The control process runs in its own session: it keeps running (and keeps the actuator
controlled) if the server dies; a restarted ``sealab serve`` on the same segment name
reattaches to it.  Stopping the server normally (Ctrl-C, SIGTERM) also stops the control
process it started, unless ``--keep-loop``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
from typing import Any

__all__ = ["register", "serve", "start_control_process"]


def _free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def start_control_process(shm: str, backend: str, options: dict[str, Any], *, rate_hz: float = 2000.0,
                          extra: list[str] | None = None) -> subprocess.Popen:
    """Start ``sealab control`` in a new session (it outlives a killed server)."""
    cmd = [sys.executable, "-m", "server.control_process", "--shm", shm, "--backend", backend, "--rate", str(rate_hz)]
    if options:
        cmd += ["--backend-options", json.dumps(options)]
    cmd += extra or []
    return subprocess.Popen(cmd, start_new_session=True)


def backend_options(args: argparse.Namespace) -> dict[str, Any]:
    """Backend constructor options from the command line."""
    opts: dict[str, Any] = json.loads(args.backend_options) if args.backend_options else {}
    for key, attr in (("interface", "can_interface"), ("channel", "can_channel"), ("bitrate", "bitrate")):
        v = getattr(args, attr, None)
        if v is not None:
            opts[key] = v
    return opts


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import Hub, create_app
    from server.shm import SegmentNotFound, StateSegment

    proc = None
    try:
        existing = StateSegment.attach(args.shm)
        running = existing.is_alive(0.5)
        existing.close()
    except (SegmentNotFound, Exception):  # noqa: BLE001 - absent or unreadable: start our own
        running = False
    if running:
        print(f"sealab serve: reattaching to the running control process on {args.shm!r}", file=sys.stderr)
    else:
        proc = start_control_process(args.shm, args.backend, backend_options(args), rate_hz=args.rate)
    hub = Hub(args.shm, backend=args.backend)
    view = None
    viser_port = None
    if not args.no_viser:
        try:
            from server.viser_view import ViserView

            viser_port = args.viser_port or _free_port()
            view = ViserView(hub.client, port=viser_port,
                             set_params=lambda upd: hub.command({"op": "params", "set": upd}),
                             set_human_hold=lambda q: hub.command({"op": "sim", "action": "human_hold", "q_rad": q}))
            view.start()
        except Exception as exc:  # noqa: BLE001 - the 3D view is optional
            print(f"sealab serve: warning: 3D view unavailable: {exc}", file=sys.stderr)
            view, viser_port = None, None
    app = create_app(hub, viser_port=viser_port)
    print(f"sealab serve: panel at http://{args.host}:{args.port}/  (API docs at /docs)", file=sys.stderr, flush=True)
    try:
        uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    finally:
        if view is not None:
            view.stop()
        hub.close()
        if proc is not None and not args.keep_loop:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    return 0


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default="sim", help="sim (default), can, can-emulated")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--shm", default=os.environ.get("SEALAB_SHM", "sealab"), help="shared-memory segment name")
    p.add_argument("--rate", type=float, default=2000.0, help="control tick rate, Hz")
    p.add_argument("--backend-options", default="", help="JSON object of backend options")
    p.add_argument("--can-interface", default=None, help="python-can interface (socketcan, pcan, kvaser, ...)")
    p.add_argument("--can-channel", default=None, help="python-can channel (e.g. can0)")
    p.add_argument("--bitrate", type=int, default=None, help="CAN bitrate, bit/s")
    p.add_argument("--viser-port", type=int, default=None, help="internal port of the 3D view (default: free port)")
    p.add_argument("--no-viser", action="store_true", help="no 3D view")
    p.add_argument("--keep-loop", action="store_true", help="leave the control process running on exit")


def register(sub: Any) -> None:
    p = sub.add_parser("serve", help="start the dashboard (control process + server)")
    add_serve_arguments(p)
    p.set_defaults(func=serve)
