"""The SEA Lab server: REST API, WebSocket stream, the web panel and the viser view.

:func:`create_app` builds the FastAPI application around a running control process (found
by its shared-memory segment name).  ``sealab serve`` (:func:`serve`) starts that process if
it is not running yet, then this server.  The API is documented in ``docs/api.md`` and at
``/docs``.

Every mutating call goes through :meth:`Hub.command`: validated here first (field-level
422s), then sent to the loop, which validates again and answers; the call returns after the
loop applied it (or with the loop's error and nothing applied).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, create_model

from control_core.limits import CHOICES, PARAM_LIMITS, check_updates
from control_core.params import NominalModel, ParameterError, PlantParams, SafetyLimits
from control_core.references import MAX_WAYPOINTS, ReferenceError, reference_from_dict
from control_core.scenario import PRESETS
from server import settings
from server.ipc.client import CommandRejected, LoopClient
from server.protocol.commands import ACK_INVALID, fault_names
from server.protocol.frames import STREAM_HEADER, STREAM_MAGIC
from server.protocol.layout import RECORD_FIELDS

__all__ = ["create_app", "Hub"]

log = logging.getLogger("sealab.server")

TOKEN_COOKIE = "sealab_token"


# -- the connection to the control process -------------------------------------------------

class Hub:
    """The server's handle on the control process: reads the ring and the published status,
    sends commands one at a time."""

    def __init__(self, shm_name: str, *, backend: str = "sim", attach_timeout_s: float = 20.0) -> None:
        self.shm_name = shm_name
        self.backend = backend
        self.client = LoopClient.attach(shm_name, timeout_s=attach_timeout_s)
        self._lock = threading.Lock()
        #: called with every applied command (the recorder logs them)
        self.listeners: list[Any] = []
        self._status_cache: tuple[float, dict[str, Any]] | None = None

    @property
    def seg(self):
        return self.client.seg

    def alive(self) -> bool:
        return self.client.alive(0.2)

    def loop_status(self) -> dict[str, Any]:
        """The loop's published state (configuration, mode, fault, preset, sim)."""
        st = self.seg.read_status()
        if st is None:
            raise HTTPException(503, "the control process has not published its state yet")
        return st

    def command(self, payload: dict[str, Any], *, loc: tuple = ("body",), timeout_s: float = 2.0) -> int:
        """Send ``payload`` and wait until applied; map refusals to HTTP errors."""
        if not self.alive():
            raise HTTPException(503, "the control process is not running")
        with self._lock:
            try:
                version = self.client.command(payload, timeout_s=timeout_s)
            except CommandRejected as exc:
                if exc.status == ACK_INVALID:
                    raise HTTPException(422, [{"loc": list(loc), "msg": str(exc), "type": "value_error"}]) from None
                raise HTTPException(409, str(exc)) from None
            except TimeoutError as exc:
                raise HTTPException(503, f"the control process did not answer: {exc}") from None
        self._status_cache = None
        for cb in self.listeners:
            cb({"version": version, **payload})
        return version

    def timing(self, seconds: float = 2.0) -> dict[str, Any]:
        """Loop timing over the last ``seconds``."""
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
        }

    def close(self) -> None:
        self.client.close()


def _strict(obj: Any) -> Any:
    """Non-finite floats → their repr (so an error can quote a NaN input in strict JSON)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


_NON_FINITE = object()


def non_finite_location(body: bytes) -> list[str | int] | None:
    """Where the first NaN or infinity is in a JSON body (``NaN``, ``Infinity``, or a number
    too large for a float), as a path of keys and indices; None if there is none or the body
    is not JSON (the request's own parsing then answers)."""
    if not body:
        return None
    try:
        doc = json.loads(body, parse_constant=lambda _name: _NON_FINITE)
    except (ValueError, RecursionError):
        return None
    stack: list[tuple[Any, list[str | int]]] = [(doc, [])]
    while stack:
        obj, path = stack.pop()
        if obj is _NON_FINITE or (isinstance(obj, float) and not math.isfinite(obj)):
            return path
        if isinstance(obj, dict):
            stack.extend((v, [*path, k]) for k, v in reversed(list(obj.items())))
        elif isinstance(obj, list):
            stack.extend((v, [*path, i]) for i, v in reversed(list(enumerate(obj))))
    return None


def record_to_dict(rec: np.void) -> dict[str, Any]:
    """A record as JSON-able ``{field: value}`` (NaN → None)."""
    out: dict[str, Any] = {}
    for f in RECORD_FIELDS:
        v = rec[f.name].item()
        out[f.name] = None if isinstance(v, float) and not math.isfinite(v) else v
    return out


# -- request / response models --------------------------------------------------------------

class Model(BaseModel):
    """A request body: unknown fields are refused; number fields are strict (``true`` or
    ``"0.3"`` is not a number)."""

    model_config = ConfigDict(extra="forbid")


class ParamsPatch(Model):
    set: dict[str, float | int | bool | str] = Field(..., description="dotted parameter name → value")


class ModeBody(Model):
    mode: Literal["idle", "position", "force"]


class ReferenceBody(Model):
    kind: Literal["position", "force"] = "position"
    reference: dict[str, Any] = Field(..., description="a reference in its JSON form (docs/api.md)")


class PreviewBody(ReferenceBody):
    duration_s: float | None = Field(None, gt=0, le=600, strict=True, description="preview length, s")


class PresetBody(Model):
    settings: dict[str, float | int | bool | str] = Field(default_factory=dict)


class WeightBody(Model):
    weight_kg: float = Field(..., ge=0, le=10, allow_inf_nan=False, strict=True)


class ResetBody(Model):
    q0_rad: float = Field(0.0, ge=-math.pi, le=math.pi, allow_inf_nan=False, strict=True)


class HumanBody(Model):
    q_rad: float | None = Field(..., ge=-math.pi, le=math.pi, allow_inf_nan=False, strict=True)


# -- response models ------------------------------------------------------------------------
# They document each answer in the OpenAPI schema (``response_model=None``: the handlers'
# dicts are sent as they are, not filtered); tests/test_fuzz.py checks every 2xx answer
# against them, so the schema and the answers cannot drift apart.

Scalar = float | int | bool | str


class ErrorOut(Model):
    detail: str = Field(..., description="what was refused and why")


#: the error answers an operation may give (422 has FastAPI's field-level schema)
ERROR_RESPONSES: dict[int, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "not a valid name, or a body that is not JSON"},
    401: {"model": ErrorOut, "description": "a token is required (server started with one)"},
    403: {"model": ErrorOut, "description": "cross-origin request refused"},
    404: {"model": ErrorOut, "description": "no such item"},
    409: {"model": ErrorOut, "description": "refused in the current state (a fault is latched, another panel "
                                            "holds control, one already running, ...)"},
    503: {"model": ErrorOut, "description": "the control process is not running or not ready"},
}


def api_doc(model: Any, *errors: int, mutating: bool = False, ok: dict[str, Any] | None = None) -> dict[str, Any]:
    """Route keyword arguments: ``model`` documents the 200 answer (or ``ok``, an OpenAPI
    response object, e.g. for a file); ``errors`` (and, for a mutating call,
    400/403/409/422/503) the error answers; 401 is on every ``/api`` route."""
    codes = {401, *errors} | ({400, 403, 409, 422, 503} if mutating else set())
    responses: dict[int | str, dict[str, Any]] = {200: ok or {"model": model, "description": "OK"}}
    for code in sorted(codes):
        if code == 422:
            responses[422] = {"model": HTTPValidationErrorOut, "description": "invalid input (field-level)"}
        else:
            responses[code] = ERROR_RESPONSES[code]
    return {"response_model": None, "responses": responses}


class ValidationErrorOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    loc: list[str | int]
    msg: str
    type: str


class HTTPValidationErrorOut(BaseModel):
    detail: list[ValidationErrorOut]


class Out(BaseModel):
    """A response body whose fields are all documented."""

    model_config = ConfigDict(extra="forbid")


class FaultOut(Out):
    bits: int = Field(..., description="latched fault bits (0: none)")
    names: list[str]
    reason: str


class TimingOut(Out):
    window_s: float
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    compute_p50_us: float
    compute_p99_us: float
    overruns: int
    missed_window: int


class NoTimingOut(Out):
    """No records yet."""


class PresetRunOut(Out):
    name: str
    t0_s: float = Field(..., description="loop time the preset started at, s")
    seq0: int = Field(..., description="seq of its first record")


class StatusOut(Out):
    alive: bool
    backend: str
    tick_rate_hz: float
    mode: Literal["idle", "position", "force"]
    enabled: bool
    fault: FaultOut
    timing: TimingOut | NoTimingOut
    cmd_version: int
    t_s: float = Field(..., description="loop time of the newest record, s")
    preset: PresetRunOut | None
    rho_scale: float


def _state_field(f: Any) -> tuple[Any, Any]:
    kind = (float | None) if np.dtype(f.dtype).kind == "f" else int  # NaN is sent as null
    return kind, Field(..., description=f"{f.doc} ({f.unit})" if f.unit else f.doc)


#: ``GET /api/state``: every record field
StateOut = create_model("StateOut", __base__=Out, **{f.name: _state_field(f) for f in RECORD_FIELDS})


class SignalOut(Out):
    name: str
    unit: str
    doc: str


class LimitOut(Out):
    min: float
    max: float
    step: float
    unit: str
    label: str
    group: str
    log: bool


class ParamsOut(Out):
    values: dict[str, Scalar]
    limits: dict[str, LimitOut]
    choices: dict[str, list[Scalar]]


class ReferenceAppliedOut(Out):
    applied: bool
    kind: Literal["position", "force"]
    reference: dict[str, Any]


class PreviewOut(Out):
    kind: Literal["position", "force"]
    duration_s: float
    t_s: list[float]
    value: list[float]
    velocity: list[float]
    acceleration: list[float]
    torque_Nm: list[float]
    peak_velocity: float
    peak_acceleration: float
    peak_torque_Nm: float
    warnings: list[str]


class PresetOut(Out):
    name: str
    mode: Literal["position", "force"]
    description: str
    claim: str
    duration_s: float


class EnvironmentOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    type: Literal["free", "wall", "human"]


class DisturbanceOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    type: str


class SimOut(Out):
    t_s: float = Field(..., description="simulated time, s")
    weight_kg: float
    environment: EnvironmentOut
    disturbances: list[DisturbanceOut]


class ControlOut(Out):
    holder: str | None
    since: float | None
    you: str | None
    you_hold: bool


# -- the app --------------------------------------------------------------------------------

def get_hub(request: Request) -> Hub:
    return request.app.state.hub


HubDep = Annotated[Hub, Depends(get_hub)]


def _validate_reference(body: ReferenceBody) -> Any:
    ref = body.reference
    if ref.get("type") == "waypoints":
        pts = ref.get("points")
        if isinstance(pts, list) and len(pts) > MAX_WAYPOINTS:
            raise HTTPException(422, [{"loc": ["body", "reference", "points"], "type": "value_error",
                                       "msg": f"at most {MAX_WAYPOINTS} waypoints, got {len(pts)}"}])
    try:
        return reference_from_dict(ref)
    except ReferenceError as exc:
        loc = ["body", "reference"] + ([exc.field] if exc.field else [])
        raise HTTPException(422, [{"loc": loc, "msg": str(exc), "type": "value_error"}]) from None


def preview_reference(body: PreviewBody, status: dict[str, Any] | None) -> dict[str, Any]:
    """Sample a reference and estimate what it asks of the actuator (nothing applied)."""
    ref = _validate_reference(body)
    r = body.reference
    if body.duration_s is not None:
        dur = body.duration_s
    elif r.get("type") == "waypoints":
        dur = float(r["points"][-1][0]) + 0.5
        if float(r.get("period_s", 0) or 0) > 0:
            dur = 2 * float(r["period_s"])
    elif r.get("type") == "sine":
        f = float(r.get("frequency_hz", 1.0))
        dur = min(20.0, 3.0 / f) if f > 0 else 5.0
    elif r.get("type") == "step":
        dur = float(r.get("t0_s", 0.0)) + float(r.get("rise_s", 0.0)) + 1.0
    else:
        dur = 5.0
    n = int(min(4000, max(200, dur * 500)))
    t = np.linspace(0.0, dur, n)
    v = ref.sample(t)
    cfg = (status or {}).get("config", {})
    nom = NominalModel(J_m=cfg.get("nominal.J_m", NominalModel().J_m), J_l=cfg.get("nominal.J_l", NominalModel().J_l),
                       k=cfg.get("nominal.k", NominalModel().k))
    sim = (status or {}).get("sim") or {}
    weight = float(sim.get("weight_kg", 0.0) or 0.0)
    tau_max = float(cfg.get("tau_max_Nm", PlantParams().tau_max_Nm))
    warnings: list[str] = []
    if body.kind == "position":
        mgl = replace(PlantParams(), weight_kg=weight).gravity_Nm  # the plant's own m·g·l
        # τ_m ≈ (J_l + J_m) q̈ + J_m J_l q⁗ / k + m g l cos q   (nominal model, spring quasi-static)
        torque = (nom.J_l + nom.J_m) * v[2] + nom.J_m * nom.J_l * v[4] / nom.k + mgl * np.cos(v[0])
        safety = (status or {}).get("safety", {})
        lo, hi = safety.get("q_min_rad", SafetyLimits().q_min_rad), safety.get("q_max_rad", SafetyLimits().q_max_rad)
        if v[0].min() < lo or v[0].max() > hi:
            warnings.append(f"the trajectory leaves the position limits [{lo}, {hi}] rad")
    else:
        # τ_m ≈ τ_s,des + J_m θ̈_des with the link at rest (θ̈_des = τ̈_s,des/k)
        torque = v[0] + nom.J_m * v[2] / nom.k
    peak_torque = float(np.max(np.abs(torque)))
    if peak_torque > tau_max:
        warnings.append(f"needs about {peak_torque:.2f} N·m, more than the {tau_max:g} N·m limit: it will saturate")
    if r.get("type") == "step" and float(r.get("rise_s", 0.0) or 0.0) == 0.0:
        warnings.append("a sharp step: the sliding mode reaches it at a fixed rate αρ (slow with a small ρ); "
                        "give rise_s > 0 for a smooth step")
    step = max(1, n // 1000)
    return {
        "kind": body.kind, "duration_s": dur,
        "t_s": t[::step].tolist(), "value": v[0][::step].tolist(), "velocity": v[1][::step].tolist(),
        "acceleration": v[2][::step].tolist(), "torque_Nm": torque[::step].tolist(),
        "peak_velocity": float(np.max(np.abs(v[1]))), "peak_acceleration": float(np.max(np.abs(v[2]))),
        "peak_torque_Nm": peak_torque, "warnings": warnings,
    }


class ControlLease:
    """Which panel holds control.  Panels identify themselves with the ``X-SEALab-Client``
    header (and ``?client=`` on the stream); while one holds control, mutating calls from
    other panels are refused (409) until they take over explicitly.  The emergency stop is
    never refused.  Requests without the header (scripts) are not subject to the lease.
    The lease ends when its panel releases it or closes its stream."""

    def __init__(self) -> None:
        self.holder: str | None = None
        self.since: float = 0.0
        self._lock = threading.Lock()
        self._streams: dict[str, int] = {}

    def check(self, client: str | None) -> str | None:
        """None if ``client`` may act (claiming a free lease), else the refusal text."""
        if client is None:
            return None
        with self._lock:
            if self.holder is None:
                self.holder, self.since = client, time.time()
                return None
            if self.holder == client:
                return None
            return (f"another panel holds control (since {time.strftime('%H:%M:%S', time.localtime(self.since))}); "
                    "take over explicitly (POST /api/control/take) to act")

    def take(self, client: str) -> None:
        with self._lock:
            self.holder, self.since = client, time.time()

    def release(self, client: str) -> None:
        with self._lock:
            if self.holder == client:
                self.holder = None

    def stream_opened(self, client: str) -> None:
        with self._lock:
            self._streams[client] = self._streams.get(client, 0) + 1

    def stream_closed(self, client: str) -> None:
        """A panel's stream closed: its lease ends unless it has another stream open (a
        reconnect, a second tab of the same panel)."""
        with self._lock:
            n = self._streams.get(client, 0) - 1
            if n > 0:
                self._streams[client] = n
                return
            self._streams.pop(client, None)
            if self.holder == client:
                self.holder = None

    def describe(self, client: str | None) -> dict[str, Any]:
        return {"holder": self.holder, "since": self.since if self.holder else None,
                "you": client, "you_hold": client is not None and client == self.holder}


_CLIENT_RE = __import__("re").compile(r"^[A-Za-z0-9_-]{4,64}$")


def _client_id(value: str | None) -> str | None:
    return value if value and _CLIENT_RE.fullmatch(value) else None


def _same_origin(origin: str, host: str | None) -> bool:
    from urllib.parse import urlsplit

    try:
        return urlsplit(origin).netloc == (host or "")
    except ValueError:
        return False


def create_app(hub: Hub, *, viser_port: int | None = None, web_dir: Path | None = None,
               recordings_dir: str | Path | None = None, token: str | None = None,
               cors_origins: tuple[str, ...] = ()) -> FastAPI:
    """The FastAPI application for ``hub``'s control process; recordings go to
    ``recordings_dir`` (default ``recordings/`` of the checkout).

    Security: with a ``token`` every ``/api`` call and the stream need it (``Authorization:
    Bearer …`` or ``?token=…``); mutating calls and the stream from another origin are
    refused unless listed in ``cors_origins`` (CORS is closed by default); one panel holds
    control at a time (:class:`ControlLease`)."""
    import hmac

    from server.api.experiments import ExperimentRunner, experiments_router
    from server.api.recordings import RecordingManager, recordings_router

    app = FastAPI(title="SEA Lab", version="0.1.0",
                  description="Live position and force control experiments on a Series Elastic Actuator. "
                              "See docs/api.md.")
    app.state.hub = hub
    app.state.token = token
    app.state.lease = ControlLease()
    app.state.cors_origins = tuple(cors_origins)
    if cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(cors_origins), allow_methods=["*"],
                           allow_headers=["Authorization", "Content-Type", "X-SEALab-Client"])

    def token_ok(headers: Any, query: Any, cookies: Any = None) -> bool:
        if not token:
            return True
        auth = headers.get("authorization", "")
        given = auth[7:] if auth.lower().startswith("bearer ") else (
            query.get("token") or (cookies or {}).get(TOKEN_COOKIE, ""))
        return hmac.compare_digest(given.encode(), token.encode())

    app.state.token_ok = token_ok

    @app.middleware("http")
    async def guard(request: Request, call_next):
        path = request.url.path
        if path.startswith("/api") or path.startswith("/viser"):
            if not token_ok(request.headers, request.query_params, request.cookies):
                return JSONResponse(status_code=401, content={"detail": "a valid token is required "
                                                              "(Authorization: Bearer <token> or ?token=)"},
                                    headers={"WWW-Authenticate": "Bearer"})
            mutating = request.method not in ("GET", "HEAD", "OPTIONS")
            origin = request.headers.get("origin")
            if mutating and origin and not _same_origin(origin, request.headers.get("host")) \
                    and origin not in app.state.cors_origins:
                return JSONResponse(status_code=403, content={"detail": f"cross-origin request from {origin} refused"})
            if mutating and path.startswith("/api") and not path.startswith("/api/control") and path != "/api/estop":
                refusal = app.state.lease.check(_client_id(request.headers.get("x-sealab-client")))
                if refusal:
                    return JSONResponse(status_code=409, content={"detail": refusal})
            ctype = request.headers.get("content-type", "")
            if mutating and path.startswith("/api") and (not ctype or "json" in ctype):  # FastAPI reads both as JSON
                # NaN and infinity are not JSON: refused in every body, also in free-form
                # objects that no model types (environments, disturbances, settings)
                where = non_finite_location(await request.body())
                if where is not None:
                    return JSONResponse(status_code=422, content={"detail": [{
                        "loc": ["body", *where], "type": "value_error",
                        "msg": "must be a finite number (NaN and infinity are not JSON)"}]})
            if token and path.startswith("/viser") and request.query_params.get("token"):
                # the 3D view's own client loads assets and opens its websocket without the
                # query string: hand it the token as a same-site cookie
                response = await call_next(request)
                response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict", path="/viser")
                return response
        return await call_next(request)

    app.state.recordings = RecordingManager(hub, recordings_dir or settings.recordings_dir())
    app.state.experiments = ExperimentRunner(hub, app.state.recordings)
    hub.listeners.append(lambda cmd: app.state.recordings.log_event("command", cmd))
    api = APIRouter(prefix="/api")

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's default handler echoes the input, which fails on NaN/inf: make it strict JSON
        return JSONResponse(status_code=422, content={"detail": _strict(jsonable_encoder(exc.errors()))})

    # -- state ---------------------------------------------------------------------
    @api.get("/status", tags=["state"], summary="mode, fault, loop timing", **api_doc(StatusOut))
    def get_status(h: HubDep) -> dict[str, Any]:
        return h.status()

    @api.get("/state", tags=["state"], summary="the newest state record", **api_doc(StateOut, 503))
    def get_state(h: HubDep) -> dict[str, Any]:
        rec = h.client.latest()
        if rec is None:
            raise HTTPException(503, "no sample yet")
        return record_to_dict(rec)

    @api.get("/signals", tags=["state"], summary="the record fields, with units", **api_doc(list[SignalOut]))
    def get_signals() -> list[dict[str, str]]:
        return [{"name": f.name, "unit": f.unit, "doc": f.doc} for f in RECORD_FIELDS]

    # -- parameters ------------------------------------------------------------------
    @api.get("/params", tags=["parameters"], summary="tunable parameters, their values and limits",
             **api_doc(ParamsOut, 503))
    def get_params(h: HubDep) -> dict[str, Any]:
        cfg = h.loop_status()["config"]
        names = [*PARAM_LIMITS, *CHOICES]
        return {"values": {k: cfg.get(k) for k in names},
                "limits": {k: v.to_dict() for k, v in PARAM_LIMITS.items()},
                "choices": {k: list(v) for k, v in CHOICES.items()}}

    @api.patch("/params", tags=["parameters"], summary="change parameters (all or nothing)",
               **api_doc(ParamsOut, mutating=True))
    def patch_params(body: ParamsPatch, h: HubDep) -> dict[str, Any]:
        errors = check_updates(body.set)
        if errors:
            raise HTTPException(422, [{"loc": ["body", "set", k], "msg": m, "type": "value_error"}
                                      for k, m in errors.items()])
        h.command({"op": "params", "set": body.set}, loc=("body", "set"))
        return get_params(h)

    # -- mode and safety -------------------------------------------------------------
    @api.put("/mode", tags=["control"], summary="idle, position or force control", **api_doc(StatusOut, mutating=True))
    def put_mode(body: ModeBody, h: HubDep) -> dict[str, Any]:
        h.command({"op": "mode", "mode": body.mode}, loc=("body", "mode"))
        return h.status()

    @api.post("/enable", tags=["control"], summary="re-arm a disabled backend", **api_doc(StatusOut, mutating=True))
    def enable(h: HubDep) -> dict[str, Any]:
        h.command({"op": "enable"})
        return h.status()

    @api.post("/disable", tags=["control"], summary="zero torque, no fault", **api_doc(StatusOut, mutating=True))
    def disable(h: HubDep) -> dict[str, Any]:
        h.command({"op": "disable"})
        return h.status()

    @api.post("/estop", tags=["control"], summary="emergency stop: latch a fault, zero torque",
              **api_doc(StatusOut, mutating=True))
    def estop(h: HubDep) -> dict[str, Any]:
        h.command({"op": "estop"})
        return h.status()

    @api.post("/fault/clear", tags=["control"], summary="clear latched faults", **api_doc(StatusOut, mutating=True))
    def clear_fault(h: HubDep) -> dict[str, Any]:
        h.command({"op": "clear_fault"})
        return h.status()

    # -- reference -------------------------------------------------------------------
    @api.put("/reference", tags=["reference"], summary="apply a reference (t = 0 is now)",
             **api_doc(ReferenceAppliedOut, mutating=True))
    def put_reference(body: ReferenceBody, h: HubDep) -> dict[str, Any]:
        _validate_reference(body)
        h.command({"op": "reference", "kind": body.kind, "reference": body.reference}, loc=("body", "reference"))
        return {"applied": True, "kind": body.kind, "reference": body.reference}

    @api.post("/reference/preview", tags=["reference"], summary="sample a reference, peaks and torque (not applied)",
              **api_doc(PreviewOut, mutating=True))
    def post_preview(body: PreviewBody, h: HubDep) -> dict[str, Any]:
        return preview_reference(body, h.seg.read_status())

    # -- presets and simulator -----------------------------------------------------------
    @api.get("/presets", tags=["presets"], summary="the paper's experiments", **api_doc(list[PresetOut]))
    def get_presets() -> list[dict[str, Any]]:
        return [{"name": s.name, "mode": s.mode, "description": s.description, "claim": s.claim,
                 "duration_s": s.duration_s} for s in PRESETS.values()]

    @api.post("/presets/{name}", tags=["presets"], summary="load a preset onto the live loop, starting now",
              **api_doc(StatusOut, 404, mutating=True))
    def load_preset(name: str, h: HubDep, body: PresetBody | None = Body(None)) -> dict[str, Any]:
        if name not in PRESETS:
            raise HTTPException(404, f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
        settings = body.settings if body else {}
        h.command({"op": "preset", "name": name, "settings": settings}, loc=("body", "settings"))
        return h.status()

    def _sim(h: Hub, op: dict[str, Any], loc=("body",)) -> dict[str, Any]:
        h.command({"op": "sim", **op}, loc=loc)
        return h.loop_status().get("sim") or {}

    @api.get("/sim", tags=["simulator"], summary="the simulated actuator", **api_doc(SimOut, 409, 503))
    def get_sim(h: HubDep) -> dict[str, Any]:
        sim = h.loop_status().get("sim")
        if sim is None:
            raise HTTPException(409, "the backend is not a simulator")
        return sim

    @api.put("/sim/weight", tags=["simulator"], summary="the weight on the link", **api_doc(SimOut, mutating=True))
    def put_weight(body: WeightBody, h: HubDep) -> dict[str, Any]:
        return _sim(h, {"action": "weight", "weight_kg": body.weight_kg})

    @api.post("/sim/disturbances", tags=["simulator"], summary="inject a disturbance (times from now)",
              **api_doc(SimOut, mutating=True))
    def post_disturbance(h: HubDep, disturbance: dict[str, Any] = Body(...)) -> dict[str, Any]:
        from control_core.disturbances import disturbance_from_dict

        try:
            disturbance_from_dict(disturbance)
        except (ValueError, TypeError) as exc:
            raise HTTPException(422, [{"loc": ["body"], "msg": str(exc), "type": "value_error"}]) from None
        return _sim(h, {"action": "inject", "disturbance": disturbance})

    @api.delete("/sim/disturbances", tags=["simulator"], summary="remove every disturbance",
                **api_doc(SimOut, mutating=True))
    def delete_disturbances(h: HubDep) -> dict[str, Any]:
        return _sim(h, {"action": "clear_disturbances"})

    @api.put("/sim/environment", tags=["simulator"], summary="free motion, a wall or a human",
             **api_doc(SimOut, mutating=True))
    def put_environment(h: HubDep, environment: dict[str, Any] = Body(...)) -> dict[str, Any]:
        from control_core.scenario import environment_from_dict

        try:
            environment_from_dict(environment)
        except (ParameterError, ValueError, TypeError) as exc:
            raise HTTPException(422, [{"loc": ["body"], "msg": str(exc), "type": "value_error"}]) from None
        return _sim(h, {"action": "environment", "environment": environment})

    @api.post("/sim/reset", tags=["simulator"], summary="put the simulated actuator at rest at an angle",
              **api_doc(SimOut, mutating=True))
    def post_sim_reset(body: ResetBody, h: HubDep) -> dict[str, Any]:
        return _sim(h, {"action": "reset", "q0_rad": body.q0_rad})

    @api.put("/sim/human", tags=["simulator"], summary="hold the 'human' hand at an angle (null releases)",
             **api_doc(SimOut, mutating=True))
    def put_human(body: HumanBody, h: HubDep) -> dict[str, Any]:
        return _sim(h, {"action": "human_hold", "q_rad": body.q_rad})

    @api.get("/control", tags=["control"], summary="which panel holds control", **api_doc(ControlOut))
    def get_control(request: Request) -> dict[str, Any]:
        return request.app.state.lease.describe(_client_id(request.headers.get("x-sealab-client")))

    @api.post("/control/take", tags=["control"], summary="take control from another panel",
              **api_doc(ControlOut, 403, 422))
    def take_control(request: Request) -> dict[str, Any]:
        client = _client_id(request.headers.get("x-sealab-client"))
        if client is None:
            raise HTTPException(422, [{"loc": ["header", "x-sealab-client"], "type": "value_error",
                                       "msg": "send X-SEALab-Client: <4–64 letters, digits, _ or ->"}])
        request.app.state.lease.take(client)
        return request.app.state.lease.describe(client)

    @api.post("/control/release", tags=["control"], summary="give control up", **api_doc(ControlOut, 403, 422))
    def release_control(request: Request) -> dict[str, Any]:
        client = _client_id(request.headers.get("x-sealab-client"))
        if client is not None:
            request.app.state.lease.release(client)
        return request.app.state.lease.describe(client)

    app.include_router(api)
    app.include_router(recordings_router())
    app.include_router(experiments_router())

    # -- live stream -------------------------------------------------------------------
    @app.websocket("/ws/stream")
    async def stream(ws: WebSocket) -> None:
        origin = ws.headers.get("origin")
        if not token_ok(ws.headers, ws.query_params, ws.cookies) or (
                origin and not _same_origin(origin, ws.headers.get("host")) and origin not in app.state.cors_origins):
            await ws.close(code=1008)  # policy violation: no token or a foreign origin
            return
        await ws.accept()
        client = _client_id(ws.query_params.get("client"))
        if client is not None:
            app.state.lease.stream_opened(client)
        try:
            await Streamer(app.state.hub, ws).run()
        finally:
            if client is not None:
                app.state.lease.stream_closed(client)

    # -- viser ---------------------------------------------------------------------------
    if viser_port is not None:
        try:
            from server.api.viser_proxy import viser_proxy_router

            app.include_router(viser_proxy_router(viser_port))
        except Exception as exc:  # noqa: BLE001 - the 3D view is optional
            log.warning("viser proxy unavailable: %s", exc)

    # -- the panel -----------------------------------------------------------------------
    web_dir = web_dir or settings.web_dir()
    uplot = web_dir / "node_modules" / "uplot" / "dist"  # a checkout; a wheel carries vendor/uplot
    if not uplot.is_dir():
        uplot = web_dir / "vendor" / "uplot"
    if uplot.is_dir():
        app.mount("/vendor/uplot", StaticFiles(directory=uplot), name="uplot")
    if web_dir.is_dir():
        app.mount("/", StaticFiles(directory=web_dir, html=True), name="web")
    return app


# -- the stream -----------------------------------------------------------------------------

class Streamer:
    """One WebSocket client: subscription, decimation with min/max per bucket, pacing.

    At most ``max_backlog_s`` of unsent data is kept: a client that falls further behind
    skips ahead (``lost`` in the frame header), so a slow client costs bounded memory and
    never touches the loop.
    """

    FIELDS = {f.name for f in RECORD_FIELDS if np.dtype(f.dtype).kind in "fiu"}
    #: signals computed per record before the min/max (so a bucket's extremes are exact)
    DERIVED = {
        "e_q_rad": lambda r: r["q_des_rad"] - r["q_rad"],
        "e_q_true_rad": lambda r: r["q_des_rad"] - r["q_true_rad"],
        "e_tau_s_Nm": lambda r: r["tau_s_des_Nm"] - r["tau_s_Nm"],
        "e_tau_s_true_Nm": lambda r: r["tau_s_des_Nm"] - r["tau_s_true_Nm"],
    }

    def __init__(self, hub: Hub, ws: WebSocket, *, max_backlog_s: float = 1.0) -> None:
        self.hub = hub
        self.ws = ws
        self.signals: list[str] = []
        self.rate_hz = 30.0
        self.ticks_per_bucket = 5
        self.max_backlog = int(hub.seg.tick_rate_hz * max_backlog_s)
        self.seq = hub.seg.write_count
        self.lost = 0
        self._history_backlog = 0

    def subscribe(self, msg: Any) -> str | None:
        """Apply a subscription message; return an error text or None."""
        if not isinstance(msg, dict):
            return "subscription must be a JSON object"
        sig = msg.get("signals", self.signals)
        if not isinstance(sig, list) or not sig or len(sig) > 64 or not all(isinstance(s, str) for s in sig):
            return "signals must be a non-empty list of at most 64 field names"
        unknown = [s for s in sig if s not in self.FIELDS and s not in self.DERIVED]
        if unknown:
            return f"unknown signals {unknown}; see GET /api/signals"
        rate = msg.get("rate_hz", self.rate_hz)
        bps = msg.get("buckets_per_s", self.hub.seg.tick_rate_hz / self.ticks_per_bucket)
        for name, v, lo, hi in (("rate_hz", rate, 1, 120), ("buckets_per_s", bps, 1, self.hub.seg.tick_rate_hz)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                return f"{name} must be a number in [{lo}, {hi:g}]"
        hist = msg.get("history_s", 0)
        if (isinstance(hist, bool) or not isinstance(hist, (int, float)) or not math.isfinite(hist)
                or not 0 <= hist <= 30):
            return "history_s must be a number in [0, 30]"
        self.signals = list(sig)
        self.rate_hz = float(rate)
        self.ticks_per_bucket = max(1, int(round(self.hub.seg.tick_rate_hz / float(bps))))
        w = self.hub.seg.write_count
        back = min(int(hist * self.hub.seg.tick_rate_hz), w, self.hub.seg.capacity - 4096)
        self.seq = w - back
        # the first frame may carry the history: allow it past the backlog limit once
        self._history_backlog = back
        return None

    def frame(self) -> bytes | None:
        """Everything new since the last frame, as one binary frame (None if nothing)."""
        seg = self.hub.seg
        w = seg.write_count
        limit = max(self.max_backlog, self._history_backlog)
        self._history_backlog = 0
        if w - self.seq > limit:
            self.lost += w - limit - self.seq
            self.seq = w - limit
        k = self.ticks_per_bucket
        nb = (w - self.seq) // k
        if nb <= 0 or not self.signals:
            return None
        res = seg.since(self.seq, max_records=nb * k)
        recs = res.records
        self.lost += res.lost
        nb = recs.size // k
        if nb == 0:
            return None
        recs = recs[: nb * k]
        self.seq = int(recs["seq"][-1]) + 1
        t = recs["t_s"][::k].astype("<f8")
        header = STREAM_HEADER.pack(STREAM_MAGIC, len(self.signals), nb, k, int(recs["seq"][-1]), self.lost)
        parts = [header, t.tobytes()]
        self.lost = 0
        for name in self.signals:
            src = self.DERIVED[name](recs) if name in self.DERIVED else recs[name]
            x = src.astype("<f4").reshape(nb, k)
            parts.append(np.nanmin(x, axis=1).tobytes() if k > 1 else x[:, 0].tobytes())
            parts.append(np.nanmax(x, axis=1).tobytes() if k > 1 else x[:, 0].tobytes())
        return b"".join(parts)

    async def _receive(self) -> None:
        while True:
            msg = await self.ws.receive()
            if msg.get("type") == "websocket.disconnect":
                return
            text = msg.get("text")
            if text is None or len(text) > 65536:
                await self.ws.send_text(json.dumps({"type": "error", "detail": "send subscriptions as JSON text "
                                                    "(at most 64 KiB)"}))
                continue
            try:
                sub = json.loads(text)
            except json.JSONDecodeError:
                await self.ws.send_text(json.dumps({"type": "error", "detail": "not JSON"}))
                continue
            err = self.subscribe(sub)
            if err:
                await self.ws.send_text(json.dumps({"type": "error", "detail": err}))

    async def run(self) -> None:
        recv = asyncio.create_task(self._receive())
        next_status = 0.0
        was_alive = True
        try:
            while not recv.done():
                t0 = time.monotonic()
                alive = self.hub.alive()
                if alive != was_alive:  # a dead (or restarted) control process is shown at once
                    was_alive = alive
                    next_status = 0.0
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN buckets (no truth)
                    data = self.frame()
                if data is not None:
                    await asyncio.wait_for(self.ws.send_bytes(data), timeout=5.0)
                if t0 >= next_status:
                    next_status = t0 + 0.5
                    st = await asyncio.to_thread(self.hub.status)
                    await asyncio.wait_for(self.ws.send_text(json.dumps({"type": "status", **st})), timeout=5.0)
                await asyncio.sleep(max(0.0, 1.0 / self.rate_hz - (time.monotonic() - t0)))
        except (TimeoutError, WebSocketDisconnect, RuntimeError):
            pass
        finally:
            recv.cancel()
            try:
                await recv
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - closing anyway: how the receiver ended is moot
                pass
