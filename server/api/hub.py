"""The server's connection to the control process: :class:`Hub`.

Every mutating call goes through :meth:`Hub.command`: the request was validated by its model
first (field-level 422s), then the command is sent to the loop, which validates again and
answers; the call returns after the loop applied it (or with the loop's error and nothing
applied).  Routes get the hub with the :data:`HubDep` dependency.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, HTTPException, Request

from server.api.errors import field_error
from server.ipc.client import CommandRejected, LoopClient
from server.ipc.shm import WriterState, pid_alive
from server.protocol.commands import ACK_INVALID, fault_names

__all__ = ["STALL_LIMIT_S", "Hub", "HubDep", "approach_status", "get_hub"]

STALL_LIMIT_S = 2.0
"""How long the control process may go without a heartbeat before a command or a run counts it
gone, s.  A loaded machine can hold a live loop back for a few hundred ms (the status shows it
as not alive meanwhile, after 0.2 s); a process that exited is seen at once by its pid."""


def approach_status(loop_status: dict[str, Any], latest: Any) -> dict[str, Any]:
    """The start phase for the API: the phase and its progress from the newest record (they
    move every tick), the target and the reason of a failure from the loop's status."""
    from control_core.approach import PHASES

    ap = loop_status.get("approach") or {}
    out: dict[str, Any] = {"phase": "idle", "progress": 0.0, "target": ap.get("target"),
                           "start_force_Nm": ap.get("start_force_Nm"), "needs_contact": ap.get("needs_contact"),
                           "error": ap.get("error", "")}
    if latest is not None:
        code = int(latest["phase"])
        out["phase"] = PHASES[code] if 0 <= code < len(PHASES) else "idle"
        p = float(latest["phase_progress"])
        out["progress"] = min(1.0, max(0.0, p)) if p == p else 0.0
    elif ap:
        out["phase"], out["progress"] = ap.get("phase", "idle"), float(ap.get("progress", 0.0))
    return out


class Hub:
    """The server's handle on the control process: reads the ring and the published status,
    sends commands one at a time."""

    def __init__(self, shm_name: str, *, backend: str = "sim", attach_timeout_s: float = 20.0) -> None:
        self.shm_name = shm_name
        self.backend = backend
        self.client = LoopClient.attach(shm_name, timeout_s=attach_timeout_s)
        self._lock = threading.Lock()
        #: called with every applied command (the recorder logs them)
        self.listeners: list[Callable[[dict[str, Any]], None]] = []
        self._status_cache: tuple[float, dict[str, Any]] | None = None

    @property
    def seg(self) -> Any:
        """The shared-memory segment (reader side)."""
        return self.client.seg

    def alive(self) -> bool:
        """Whether the control process beat within the last 0.2 s (the status's ``alive``)."""
        return self.client.alive(0.2)

    def gone(self) -> str | None:
        """Why the control process counts as gone for a command or a run (None while it runs):
        it exited or stopped (seen at once), or it has not beaten for :data:`STALL_LIMIT_S`."""
        seg = self.seg
        if seg.state == WriterState.STOPPED or not pid_alive(seg.writer_pid):
            return "the control process is not running"
        age_s = (time.monotonic_ns() - seg.heartbeat_ns) / 1e9
        if age_s > STALL_LIMIT_S:
            return f"the control process is not running (no heartbeat for {age_s:.1f} s)"
        return None

    def loop_status(self) -> dict[str, Any]:
        """The loop's published state (configuration, mode, fault, preset, sim)."""
        st = self.seg.read_status()
        if st is None:
            raise HTTPException(503, "the control process has not published its state yet")
        return st

    def command(self, payload: dict[str, Any], *, loc: tuple[str | int, ...] = ("body",),
                timeout_s: float = 2.0) -> int:
        """Send ``payload`` and wait until applied; map refusals to HTTP errors (the loop's
        ``invalid`` to a 422 at ``loc``, its ``refused`` to a 409)."""
        why = self.gone()
        if why:
            raise HTTPException(503, why)
        with self._lock:
            try:
                version = self.client.command(payload, timeout_s=timeout_s)
            except CommandRejected as exc:
                if exc.status == ACK_INVALID:
                    raise HTTPException(422, [field_error(loc, str(exc))]) from None
                raise HTTPException(409, str(exc)) from None
            except TimeoutError as exc:
                raise HTTPException(503, f"the control process did not answer: {exc}") from None
        self._status_cache = None
        for cb in self.listeners:
            cb({"version": version, **payload})
        return version

    def timing(self, seconds: float = 2.0) -> dict[str, Any]:
        """Loop timing over the last ``seconds``: lateness and compute percentiles, µs."""
        n = int(self.seg.tick_rate_hz * seconds)
        w = self.client.window(n)
        if w.size == 0:
            return {}
        lat = w["lateness_ns"] / 1e3
        comp = w["compute_ns"] / 1e3
        period_us = 1e6 / self.seg.tick_rate_hz
        return {
            "window_s": seconds,
            "lateness_p50_us": float(np.percentile(lat, 50)), "lateness_p99_us": float(np.percentile(lat, 99)),
            "lateness_max_us": float(lat.max()),
            "compute_p50_us": float(np.percentile(comp, 50)), "compute_p99_us": float(np.percentile(comp, 99)),
            "overruns": int(w["overruns"][-1]), "missed_window": int(np.sum(lat > period_us / 2)),
        }

    def status(self, max_age_s: float = 0.1) -> dict[str, Any]:
        """The body of ``GET /api/status``; computed at most every ``max_age_s`` (shared by
        every client: timing statistics over 2 s of records are not free)."""
        now = time.monotonic()
        cached = self._status_cache
        if cached is not None and now - cached[0] < max_age_s and cached[1]["alive"] == self.alive():
            return cached[1]
        st = self._status()
        self._status_cache = (now, st)
        return st

    def _status(self) -> dict[str, Any]:
        alive = self.alive()
        st = self.seg.read_status() or {}
        latest = self.client.latest()
        fault = int(st.get("fault", self.seg.fault))
        return {
            "alive": alive,
            "backend": st.get("backend", self.backend),
            "tick_rate_hz": self.seg.tick_rate_hz,
            "mode": st.get("mode", "idle"),
            "enabled": st.get("enabled", False),
            "fault": {"bits": fault, "names": fault_names(fault), "reason": st.get("fault_reason", "")},
            "timing": self.timing(),
            "cmd_version": st.get("cmd_version", 0),
            "t_s": float(latest["t_s"]) if latest is not None else 0.0,
            "preset": ({k: v for k, v in st["preset"].items() if k != "scenario"} if st.get("preset") else None),
            "rho_scale": st.get("rho_scale", 1.0),
            "approach": approach_status(st, latest),
            "simulator": st.get("sim") is not None,
        }

    def close(self) -> None:
        self.client.close()


def get_hub(request: Request) -> Hub:
    """The app's hub (a FastAPI dependency)."""
    return request.app.state.hub


HubDep = Annotated[Hub, Depends(get_hub)]
