"""``sealab serve``: start (or reattach to) the control process, then the server.

    sealab serve [--backend sim] [--host 127.0.0.1] [--port 8000] [--foxglove-port PORT | --no-foxglove]

The command line (``server/cli/serve.py``) parses the arguments and calls :func:`serve`.

The control process runs in its own session: it keeps running (and keeps the actuator
controlled) if the server dies; a restarted ``sealab serve`` on the same segment name
reattaches to it.  Stopping the server normally (Ctrl-C, SIGTERM) also stops the control
process it started, unless ``--keep-loop``.

At start it removes the shared-memory segments left by crashed control processes (dead
writer, see :func:`server.ipc.shm.remove_stale_segments`) and says which; at exit it removes the
segment of the control process it started if that process died without removing it.

The web port is bound before anything else starts: a port another process holds is refused
(:class:`WebPortBusy`) with no control process started, which on hardware would have enabled
the actuator for nothing.  Port 0 binds a free port; the panel's address printed at start says
which.  The live Foxglove WebSocket server (:mod:`server.api.foxglove_live`) listens on the
same host, by default on the web port + 1 (on a free port too when the web port is 0); its port
is bound next, also before anything starts.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from server.settings import DEFAULT_SHM_NAME, DEFAULT_TICK_RATE_HZ

__all__ = ["WebPortBusy", "control_process_command", "default_foxglove_port", "serve", "start_control_process"]


class WebPortBusy(OSError):
    """The web port (``--port``) cannot be listened on: another process holds it (``in_use``),
    or the address is not this machine's.  Raised before anything starts."""

    def __init__(self, message: str, in_use: bool) -> None:
        super().__init__(message)
        self.in_use = in_use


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


def default_foxglove_port(port: int) -> int:
    """The Foxglove WebSocket port when none is given: the web port + 1 (8001 for 8000), or 0
    (a free port) when the web port is 0."""
    return port + 1 if port else 0


def _bind_web(host: str, port: int) -> socket.socket:
    """The web server's listening socket on ``host``:``port`` (0: a free port), bound as
    uvicorn binds it (SO_REUSEADDR; IPv6 for an address with a colon).

    Raises:
        WebPortBusy: the address cannot be bound (in use, or not an address of this machine).
    """
    from server.api.security import url_host

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        return socket.create_server((host, port), family=family, backlog=2048)
    except OSError as exc:
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        raise WebPortBusy(f"cannot listen on {url_host(host)}:{port}: {reason}",
                          in_use=exc.errno == errno.EADDRINUSE) from exc


def _bind_foxglove(host: str, port: int, foxglove_port: int | None, token: str | None,
                   cors_origins: Sequence[str]) -> Any:
    """The live Foxglove server's port, bound (not serving yet).  A busy port given
    explicitly raises :class:`~server.api.foxglove_live.PortBusy`; a busy default port only
    turns Foxglove off, with a warning (like the 3D view, it is an extra)."""
    from server.api.foxglove_live import FoxgloveLive, PortBusy

    try:
        return FoxgloveLive(host=host, port=default_foxglove_port(port) if foxglove_port is None else foxglove_port,
                            token=token, cors_origins=tuple(cors_origins))
    except PortBusy as exc:
        if foxglove_port is not None:
            raise
        print(f"sealab serve: warning: Foxglove WebSocket off: {exc} (choose --foxglove-port, or --no-foxglove)",
              file=sys.stderr, flush=True)
        return None


def control_process_command(shm: str, backend: str, options: Mapping[str, Any] | None = None, *,
                            rate_hz: float = DEFAULT_TICK_RATE_HZ, extra: Sequence[str] = ()) -> list[str]:
    """The command line of ``sealab control`` on segment ``shm`` with ``backend`` and its
    ``options`` (constructor keywords, JSON values), at ``rate_hz`` (Hz)."""
    cmd = [sys.executable, "-m", "server.cli", "control", "--shm", shm, "--backend", backend, "--rate", str(rate_hz)]
    if options:
        cmd += ["--backend-options", json.dumps(dict(options))]
    return cmd + list(extra)


def start_control_process(shm: str, backend: str, options: Mapping[str, Any] | None = None, *,
                          rate_hz: float = DEFAULT_TICK_RATE_HZ, extra: Sequence[str] = ()) -> subprocess.Popen:
    """Start ``sealab control`` in a new session (it outlives a killed server)."""
    return subprocess.Popen(control_process_command(shm, backend, options, rate_hz=rate_hz, extra=extra),
                            start_new_session=True)


def loop_running(shm: str) -> bool:
    """Whether a control process runs on segment ``shm``, for ``sealab serve`` to reattach to
    it rather than start its own: its pid lives, it did not stop, and it beat within
    :data:`server.api.hub.STALL_LIMIT_S` (a loop held back for a moment by a loaded machine
    still runs: a second control process started beside it is refused the segment, or after
    1 s without a beat replaces it, and two processes then drive one actuator)."""
    from server.api.hub import STALL_LIMIT_S
    from server.ipc.shm import StateSegment

    try:
        existing = StateSegment.attach(shm)
    except Exception:  # noqa: BLE001 - absent or unreadable: there is none to reattach to
        return False
    try:
        return existing.is_alive(STALL_LIMIT_S)
    finally:
        existing.close()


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


def _stop_tuning(app: Any) -> None:
    """Stop a tuning study still running when the server stops: its pool processes (or its
    Dask client) end with it, and the study resumes where it stopped."""
    tuning = getattr(app.state, "tuning", None)
    if tuning is None or tuning.running_study() is None:
        return
    try:
        st = tuning.stop(timeout_s=30.0)
        print(f"sealab serve: stopped tuning study {st.get('study')!r} ({st.get('done')} trials)",
              file=sys.stderr, flush=True)
    except Exception as exc:  # noqa: BLE001 - exiting anyway; the study resumes from its database
        print(f"sealab serve: warning: the tuning study did not stop cleanly: {exc}", file=sys.stderr, flush=True)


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


def serve(*, backend: str = "sim", backend_options: Mapping[str, Any] | None = None, host: str = "127.0.0.1",
          port: int = 8000, shm: str = DEFAULT_SHM_NAME, rate_hz: float = DEFAULT_TICK_RATE_HZ,
          viser: bool = True, viser_port: int | None = None, keep_loop: bool = False,
          recordings: str | Path | None = None, token: str | None = None,
          cors_origins: Sequence[str] = (), foxglove: bool = True, foxglove_port: int | None = None) -> int:
    """Run ``sealab serve`` until SIGTERM/SIGINT; returns 0.

    Starts the control process on segment ``shm`` (``backend`` with ``backend_options``:
    constructor keywords, JSON values; at ``rate_hz``, Hz) unless a
    live one runs there (then it reattaches and the backend arguments are unused), the 3D view
    (``viser``, on ``viser_port``; default a free port), and the server on ``host``:``port``.
    ``token`` (default ``SEALAB_TOKEN``) is required for every API call; one is generated
    when ``host`` is not loopback and none is given.  ``recordings``: the recordings folder
    (default :func:`server.settings.recordings_dir`).  ``keep_loop``: leave the control
    process it started running on exit.  ``foxglove``: the live Foxglove WebSocket server on
    ``host``:``foxglove_port`` (default :func:`default_foxglove_port`; same token and origins).

    ``port`` 0: a free port (printed with the panel's address).

    Raises (before anything starts): BackendInitError, or BackendOptionError naming the bad
    option; :class:`WebPortBusy` when ``port`` is taken; :class:`~server.api.foxglove_live.PortBusy`
    when ``foxglove_port`` is taken.
    """
    import uvicorn

    from hardware import backend_class

    backend_class(backend).from_options(backend_options, tick_rate_hz=rate_hz)  # built to check it, then dropped

    from server.api.app import create_app
    from server.api.hub import Hub
    from server.settings import token as token_from_env

    # a SIGTERM during start-up must still stop what was started
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: sys.exit(0))
    proc = view = hub = app = live = web = None
    try:
        web = _bind_web(host, port)
        asked_port, port = port, web.getsockname()[1]
        token = token or token_from_env()
        if not _is_loopback(host) and not token:
            import secrets

            token = secrets.token_urlsafe(24)
            print(f"sealab serve: binding {host} (not loopback): API token required; generated one: {token}",
                  file=sys.stderr)
        if foxglove:
            live = _bind_foxglove(host, asked_port, foxglove_port, token, cors_origins)
        _remove_stale_segments()
        running = loop_running(shm)
        if running:
            print(f"sealab serve: reattaching to the running control process on {shm!r}", file=sys.stderr)
        else:
            proc = start_control_process(shm, backend, backend_options, rate_hz=rate_hz)
        _keep_off_the_loop_cpu(shm, running)
        hub = Hub(shm, backend=backend)
        shown_viser_port = None
        if viser:
            try:
                from server.api.viser_view import ViserView

                shown_viser_port = viser_port or _free_port()
                view = ViserView.for_hub(hub, port=shown_viser_port)  # the wiring tests/server/api/test_viser.py runs
                view.start()
                shown_viser_port = view.port  # viser binds the next port if the asked one is taken
            except Exception as exc:  # noqa: BLE001 - the 3D view is optional
                print(f"sealab serve: warning: 3D view unavailable: {exc}", file=sys.stderr)
                view, shown_viser_port = None, None
        app = create_app(hub, viser_port=shown_viser_port, token=token, cors_origins=tuple(cors_origins),
                         recordings_dir=recordings)
        from server.api.security import url_host

        url = f"http://{url_host(host)}:{port}/" + (f"?token={token}" if token else "")
        print(f"sealab serve: panel at {url}  (API docs at /docs)", file=sys.stderr, flush=True)
        if live is not None:
            live.start(hub, app.state.lease)
            print(f"sealab serve: Foxglove live at {live.url}" + (f"?token={token}" if token else "")
                  + "  (Foxglove: Open connection → Foxglove WebSocket)", file=sys.stderr, flush=True)
        server = _server_class()(uvicorn.Config(app, host=host, port=port, log_level="warning"))
        server.run(sockets=[web])
    finally:
        if web is not None:
            web.close()
        if app is not None:
            _stop_tuning(app)
            _stop_recording(app)
        if view is not None:
            view.stop()
        if live is not None:
            live.stop()
        if hub is not None:
            hub.close()
        if proc is not None and not keep_loop:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc is not None and proc.poll() is not None:
            # it died (crash, kill -9) before it could remove its segment: we reaped it, so
            # its pid is known dead and the heartbeat need not age
            _remove_stale_segments(name=shm, stale_after_s=0.0)
    return 0
