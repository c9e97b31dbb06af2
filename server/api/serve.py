"""``sealab serve``: start (or reattach to) the control process, then the server.

    sealab serve [--backend sim] [--host 127.0.0.1] [--port 8000]

The control process runs in its own session: it keeps running (and keeps the actuator
controlled) if the server dies; a restarted ``sealab serve`` on the same segment name
reattaches to it.  Stopping the server normally (Ctrl-C, SIGTERM) also stops the control
process it started, unless ``--keep-loop``.

At start it removes the shared-memory segments left by crashed control processes (dead
writer, see :func:`server.ipc.shm.remove_stale_segments`) and says which; at exit it removes the
segment of the control process it started if that process died without removing it.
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


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def start_control_process(shm: str, backend: str, options: dict[str, Any], *, rate_hz: float = 2000.0,
                          extra: list[str] | None = None) -> subprocess.Popen:
    """Start ``sealab control`` in a new session (it outlives a killed server)."""
    cmd = [sys.executable, "-m", "server.loop.control", "--shm", shm, "--backend", backend, "--rate", str(rate_hz)]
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


def _server_class():
    import contextlib

    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn's server, but a SIGTERM/SIGINT only stops it (uvicorn re-raises the signal
        after shutting down, which would skip our clean-up of the control process)."""

        @contextlib.contextmanager
        def capture_signals(self):
            previous = {s: signal.signal(s, self.handle_exit) for s in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for s, h in previous.items():
                    signal.signal(s, h)

    return Server


def _keep_off_the_loop_cpu(shm: str, reattached: bool) -> None:
    """Run this server, its threads (viser, stream) and the recorder it starts on the CPUs
    the control loop does not use: the loop's CPU stays quiet and its cache warm (with 20
    clients + 200 req/s the loop's compute p99 went from 160 to 139 µs once the server and
    the benchmark's clients moved off).  Every thread of this process is moved, and what it starts later inherits."""
    from server.ipc.shm import StateSegment
    from server.rt import default_loop_cpu, keep_off_cpus

    loop_cpus = {default_loop_cpu()}
    if reattached:  # the running loop may have been pinned elsewhere (--cpu)
        try:
            seg = StateSegment.attach(shm)
            try:
                cpus = os.sched_getaffinity(seg.writer_pid)
            finally:
                seg.close()
            if len(cpus) == 1:
                loop_cpus = cpus
        except Exception:  # noqa: BLE001 - gone meanwhile or not ours: keep the default
            pass
    keep_off_cpus(loop_cpus)


def _remove_stale_segments(*, name: str | None = None, stale_after_s: float = 1.0) -> None:
    """Remove segments of dead control processes (:func:`server.ipc.shm.remove_stale_segments`)
    and say which on stderr."""
    from server.ipc.shm import remove_stale_segments

    for removed in remove_stale_segments("" if name else None, name=name, stale_after_s=stale_after_s):
        print(f"sealab serve: {removed.message()}", file=sys.stderr, flush=True)


def _stop_recording(app: Any) -> None:
    """Finish a recording still running when the server stops: the file is completed and the
    recorder process ends before the server does (and before the control process is stopped,
    so it drains every record)."""
    recordings = getattr(app.state, "recordings", None)
    if recordings is None or recordings.active is None:
        return
    try:
        summary = recordings.stop()
        print(f"sealab serve: stopped recording {summary.get('name')!r} ({summary.get('samples')} samples)",
              file=sys.stderr, flush=True)
    except Exception as exc:  # noqa: BLE001 - exiting anyway; the file stays recoverable
        print(f"sealab serve: warning: the recording did not stop cleanly: {exc}", file=sys.stderr, flush=True)


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.api.app import Hub, create_app
    from server.ipc.shm import SegmentNotFound, StateSegment

    # a SIGTERM during start-up must still stop what was started
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: sys.exit(0))
    proc = view = hub = app = None
    try:
        _remove_stale_segments()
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
        _keep_off_the_loop_cpu(args.shm, running)
        hub = Hub(args.shm, backend=args.backend)
        viser_port = None
        if not args.no_viser:
            try:
                from server.api.viser_view import ViserView

                viser_port = args.viser_port or _free_port()
                view = ViserView.for_hub(hub, port=viser_port)  # the wiring tests/test_viser.py runs
                view.start()
                viser_port = view.port  # viser binds the next port if the asked one is taken
            except Exception as exc:  # noqa: BLE001 - the 3D view is optional
                print(f"sealab serve: warning: 3D view unavailable: {exc}", file=sys.stderr)
                view, viser_port = None, None
        token = args.token or os.environ.get("SEALAB_TOKEN") or None
        if not _is_loopback(args.host) and not token:
            import secrets

            token = secrets.token_urlsafe(24)
            print(f"sealab serve: binding {args.host} (not loopback): API token required; generated one: {token}",
                  file=sys.stderr)
        app = create_app(hub, viser_port=viser_port, token=token, cors_origins=tuple(args.cors_origin or ()),
                         recordings_dir=args.recordings)
        url = f"http://{args.host}:{args.port}/" + (f"?token={token}" if token else "")
        print(f"sealab serve: panel at {url}  (API docs at /docs)", file=sys.stderr, flush=True)
        server = _server_class()(uvicorn.Config(app, host=args.host, port=args.port, log_level="warning"))
        server.run()
    finally:
        if app is not None:
            _stop_recording(app)
        if view is not None:
            view.stop()
        if hub is not None:
            hub.close()
        if proc is not None and not args.keep_loop:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc is not None and proc.poll() is not None:
            # it died (crash, kill -9) before it could remove its segment: we reaped it, so
            # its pid is known dead and the heartbeat need not age
            _remove_stale_segments(name=args.shm, stale_after_s=0.0)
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
    p.add_argument("--recordings", default=os.environ.get("SEALAB_RECORDINGS") or None,
                   help="folder of the recordings (default: recordings/ of the checkout)")
    p.add_argument("--token", default=None, help="API token (env SEALAB_TOKEN); required when not on loopback")
    p.add_argument("--cors-origin", action="append", help="allow this browser origin (repeatable; default none)")


def register(sub: Any) -> None:
    p = sub.add_parser("serve", help="start the dashboard (control process + server)")
    add_serve_arguments(p)
    p.set_defaults(func=serve)
