"""Every field of every request body refuses what is not a valid value, and nothing is applied.

The operations come from the app's OpenAPI document (every POST/PUT/PATCH/DELETE with a JSON
body), so a new operation is covered without editing this file.  For each one a valid body is
built from its schema; then, in every field (nested objects, each member of a union, array
items, the values of an object of names), the body is sent as raw JSON text with that field
replaced by ``NaN``, ``Infinity``, ``-Infinity``, ``1e309``, a value of the wrong type, a
100 kB string and a 200 000-element array — and, where the schema bounds it, one item or
character too many.  Each must be answered 422 with every error located in that field (or
413 when the body is over the size limit), never 5xx; the loop's state, configuration and
simulator, the recordings, experiments and the control lease are the same before and after;
the loop keeps its timing.

The body-size limit is checked at the ASGI level (a declared length over the limit, a chunked
body without a length, a length that lies) and through a real HTTP server (a 413 before the
body is sent); a refused body never reaches its route, and the largest legitimate body fits.
"""

from __future__ import annotations

import asyncio
import copy
import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from server.api.app import create_app
from server.api.body_limit import MAX_BODY_BYTES
from server.api.models import MAX_TEXT_CHARS, MAX_TITLE_CHARS
from server.testing.waiting import wait_until
from tests.state_helpers import ApiRig, api_rig, live_status, ok, reset_api_rig

MUTATING = ("post", "put", "patch", "delete")
#: the bad values, as raw JSON text (json.dumps cannot write the first four)
NON_FINITE = ("NaN", "Infinity", "-Infinity", "1e309")
LONG_STRING = json.dumps("x" * 100_000)
LONG_ARRAY = "[" + ",".join(["0"] * 200_000) + "]"
#: a value of each JSON type, to send where the schema takes none of that type
WRONG_TYPES = (("string", '"wrong type"'), ("number", "12345.5"), ("boolean", "true"), ("array", "[]"),
               ("object", "{}"), ("null", "null"))
#: the loop keeps its timing: while the bad bodies are sent it may miss at most this fraction
#: of its deadlines, or twice the fraction it misses in a quiet window just before (a machine
#: loaded by other work makes it miss some anyway: 1.5 % once in CI, with another worker's
#: tests beside it; a loop stalled by the thousand-odd requests misses many more; its
#: punctuality is measured by `sealab bench loop`)
OVERRUN_FRACTION = 0.05
QUIET_WINDOW_S = 2.0
PLACEHOLDER = "\u2603bad-value\u2603"


@pytest.fixture(scope="module")
def api(tmp_path_factory) -> Iterator[ApiRig]:
    """A control process and the app on it (one for the module)."""
    with api_rig(tmp_path_factory.mktemp("body-recordings")) as rig:
        yield rig


@pytest.fixture(autouse=True)
def clean_api(request) -> None:
    """Every test starts from the rig's clean initial state."""
    if "api" in request.fixturenames:
        reset_api_rig(request.getfixturevalue("api"))


# -- the OpenAPI document -------------------------------------------------------------------

class Schema:
    """The component schemas of an OpenAPI document, with ``$ref`` resolved."""

    def __init__(self, doc: dict[str, Any]) -> None:
        self.components = doc.get("components", {}).get("schemas", {})

    def resolve(self, s: dict[str, Any]) -> dict[str, Any]:
        while "$ref" in s:
            s = self.components[s["$ref"].rsplit("/", 1)[-1]]
        return s

    def members(self, s: dict[str, Any]) -> list[dict[str, Any]]:
        """The members of a union (without ``null``), or [] if ``s`` is not one."""
        s = self.resolve(s)
        return [self.resolve(m) for m in s.get("oneOf", s.get("anyOf", [])) if self.resolve(m).get("type") != "null"]

    def types(self, s: dict[str, Any]) -> set[str]:
        """The JSON types ``s`` takes."""
        s = self.resolve(s)
        if "oneOf" in s or "anyOf" in s:
            return set().union(*(self.types(m) for m in s.get("oneOf", s.get("anyOf", []))))
        t = s.get("type")
        if t is None:
            return {"object"} if "properties" in s else {"string", "number", "boolean", "array", "object", "null"}
        out = set(t) if isinstance(t, list) else {t}
        return out | ({"number"} if "integer" in out else set())

    def example(self, s: dict[str, Any]) -> Any:
        """A value valid by ``s`` (every property of an object given)."""
        s = self.resolve(s)
        if "examples" in s:
            return copy.deepcopy(s["examples"][0])
        if "const" in s:
            return s["const"]
        if "enum" in s:
            return s["enum"][0]
        if "default" in s and s["default"] is not None:
            return copy.deepcopy(s["default"])
        members = self.members(s)
        if members:
            return self.example(members[0])
        t = s.get("type")
        if t == "object" or "properties" in s:
            out = {k: self.example(v) for k, v in s.get("properties", {}).items()}
            values = self.values(s)
            if values is not None:
                out[self.key(s)] = self.example(values)
            return out
        if t == "array":
            if "prefixItems" in s:
                return [self.example(p) for p in s["prefixItems"]]
            return [self.example(s["items"]) for _ in range(max(1, s.get("minItems", 0)))]
        if t == "string":
            value = "a" * max(1, s.get("minLength", 0))
            assert "pattern" not in s or re.search(s["pattern"], value), f"give {s} an example"
            return value
        if t == "boolean":
            return True
        if t in ("integer", "number"):
            lo = s.get("minimum", s.get("exclusiveMinimum", 0))
            hi = s.get("maximum", s.get("exclusiveMaximum", lo + 2))
            mid = (lo + hi) / 2
            return int(mid) if t == "integer" else float(mid)
        if t == "null":
            return None
        raise AssertionError(f"no example for the schema {s}")

    def values(self, s: dict[str, Any]) -> dict[str, Any] | None:
        """The schema of the values of an object of names (``additionalProperties`` or
        ``patternProperties``), or None."""
        s = self.resolve(s)
        extra = s.get("additionalProperties")
        if isinstance(extra, dict) and extra:
            return extra
        patterns = s.get("patternProperties") or {}
        return next(iter(patterns.values()), None)

    def key(self, s: dict[str, Any], i: int = 0) -> str:
        """A name (the ``i``-th) for an object of names."""
        s = self.resolve(s)
        names = s.get("propertyNames", {})
        key = "a" * max(1, names.get("minLength", 0)) + (str(i) if i else "")
        for pattern in [names.get("pattern"), *(s.get("patternProperties") or {})]:
            assert pattern is None or re.search(pattern, key), (pattern, key)
        return key


def mutating_operations(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(method, path with its parameters filled in, JSON body schema) of every mutating
    operation that takes a body."""
    out = []
    for path, item in doc["paths"].items():
        for method, op in item.items():
            body = op.get("requestBody", {}).get("content", {}).get("application/json")
            if method not in MUTATING or body is None:
                continue
            for p in op.get("parameters", []):
                if p["in"] == "path":
                    value = (p.get("examples") or p.get("schema", {}).get("examples") or ["x"])[0]
                    path = path.replace("{" + p["name"] + "}", str(value))
            out.append((method.upper(), path, body["schema"]))
    return out


def fields(sch: Schema, body: Any, path: list[str | int], s: dict[str, Any],
           loc: list[str | int]) -> Iterator[tuple[Any, list[str | int], dict[str, Any], list[str | int]]]:
    """Every field below ``path`` of ``body``: (the body, the field's path, its schema, the
    location its errors must name), each union member walked with the body holding it."""
    s = sch.resolve(s)
    yield body, path, s, loc
    yield from _inner(sch, body, path, s)


def _inner(sch: Schema, body: Any, path: list[str | int], s: dict[str, Any],
           tag: str | None = None) -> Iterator[Any]:
    members = sch.members(s)
    if members:
        tag = s.get("discriminator", {}).get("propertyName", tag)
        for m in members:
            yield from _inner(sch, with_value(body, path, sch.example(m)), path, m, tag)
        return
    for k, sub in s.get("properties", {}).items():
        # a wrong tag is refused at the union itself: no member to name the field
        yield from fields(sch, body, [*path, k], sub, list(path) if k == tag else [*path, k])
    yield from _items(sch, body, path, s)


def _items(sch: Schema, body: Any, path: list[str | int], s: dict[str, Any]) -> Iterator[Any]:
    values = sch.values(s)
    if values is not None:
        k = sch.key(s)
        yield from fields(sch, body, [*path, k], values, [*path, k])
    if "prefixItems" in s:
        for i, p in enumerate(s["prefixItems"]):
            yield from fields(sch, body, [*path, i], p, [*path, i])
    elif s.get("type") == "array" and "items" in s:
        yield from fields(sch, body, [*path, 0], s["items"], [*path, 0])


def with_value(body: Any, path: list[str | int], value: Any) -> Any:
    """A copy of ``body`` with ``value`` at ``path``."""
    if not path:
        return copy.deepcopy(value)
    out = copy.deepcopy(body)
    node = out
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = copy.deepcopy(value)
    return out


def body_text(body: Any, path: list[str | int], raw: str) -> str:
    """``body`` as JSON text with the raw JSON ``raw`` at ``path``."""
    text = json.dumps(with_value(body, path, PLACEHOLDER))
    assert text.count(json.dumps(PLACEHOLDER)) == 1
    return text.replace(json.dumps(PLACEHOLDER), raw)


def bad_values(sch: Schema, s: dict[str, Any]) -> list[tuple[str, str]]:
    """(what, raw JSON) that the field of schema ``s`` must refuse."""
    out = [(v, v) for v in NON_FINITE]
    takes = sch.types(s)
    kind, wrong = next((k, w) for k, w in WRONG_TYPES if k not in takes)
    out += [(f"wrong type ({kind})", wrong), ("100 kB string", LONG_STRING), ("200 000-element array", LONG_ARRAY)]
    for m in [sch.resolve(s), *sch.members(s)]:  # a bounded member of a union (a nullable number) too
        if m.get("type") == "array" and "maxItems" in m and "items" in m:
            item = json.dumps(sch.example(m["items"]))
            out.append(("one item too many", "[" + ",".join([item] * (m["maxItems"] + 1)) + "]"))
        if m.get("type") == "object" and "maxProperties" in m and sch.values(m) is not None:
            value = sch.example(sch.values(m))
            many = {sch.key(m, i): value for i in range(m["maxProperties"] + 1)}
            out.append(("one entry too many", json.dumps(many)))
        if m.get("type") == "string" and "maxLength" in m:
            out.append(("one character too many", json.dumps("a" * (m["maxLength"] + 1))))
        for bound, step in (("maximum", 1), ("exclusiveMaximum", 0), ("minimum", -1), ("exclusiveMinimum", 0)):
            if m.get("type") in ("number", "integer") and bound in m:
                out.append((f"beyond {bound}", json.dumps(m[bound] + step * max(1, abs(m[bound])))))
    return out


# -- what must not change -------------------------------------------------------------------

def snapshot(rig: ApiRig) -> dict[str, Any]:
    """Everything a request could change (not the motion of the plant): the loop's published
    state and configuration, the simulator, the command count, recordings, runs, the lease."""
    st = rig.hub.loop_status()
    sim = dict(st.get("sim") or {})
    sim.pop("t_s", None)
    return {
        "loop": {k: v for k, v in st.items() if k not in ("sim", "t_s", "rho_scale", "backend_state")},
        "sim": sim, "params": ok(rig.tc.get("/api/params"))["values"],
        # (not "alive": a moment's view of the heartbeat, false for an instant on a loaded machine)
        "status": {k: v for k, v in ok(rig.tc.get("/api/status")).items() if k not in ("timing", "t_s", "alive")},
        "recordings": sorted(p.name for p in rig.recordings_dir.iterdir()),
        "recording": rig.app.state.recordings.active_name, "runs": len(rig.app.state.experiments.runs),
        "lease": rig.app.state.lease.holder,
    }


def loop_timing(rig: ApiRig) -> tuple[int, int]:
    """(ticks written, cumulative missed deadlines) of the loop now."""
    rec = rig.hub.client.latest()
    return int(rig.hub.seg.write_count), int(rec["overruns"])


def quiet_overrun_fraction(rig: ApiRig) -> float:
    """The fraction of its deadlines the loop misses over :data:`QUIET_WINDOW_S` of loop time
    while no request is sent."""
    ticks0, overruns0 = loop_timing(rig)
    n = int(QUIET_WINDOW_S * rig.hub.seg.tick_rate_hz)
    wait_until(lambda: rig.hub.seg.write_count >= ticks0 + n, timeout_s=60.0, what="a quiet window of the loop",
               describe=lambda: loop_timing(rig))
    ticks1, overruns1 = loop_timing(rig)
    return (overruns1 - overruns0) / max(1, ticks1 - ticks0)


def check_refused(r: Any, text: str, loc: list[str | int]) -> str | None:
    """None if ``r`` refused ``text`` as it must (413 over the limit, else 422 with every
    error in the field at ``loc``), else what is wrong."""
    if r.status_code >= 500:
        return f"{r.status_code} (server error): {r.text[:200]}"
    if len(text.encode()) > MAX_BODY_BYTES:
        if r.status_code != 413 or not isinstance(r.json().get("detail"), str):
            return f"{r.status_code} for a body of {len(text)} bytes (over the limit): {r.text[:200]}"
        return None
    if r.status_code != 422:
        return f"{r.status_code}, not 422: {r.text[:200]}"
    detail = r.json()["detail"]
    want = ["body", *loc]
    if not (isinstance(detail, list) and detail and all(d["loc"][:len(want)] == want for d in detail)):
        return f"errors not all at {want}: {[(d['loc'], d['msg']) for d in detail][:4]}"
    return None


async def _send_all(app: Any, method: str, path: str, texts: list[str]) -> list[Any]:
    """Send each JSON text as the body of ``method path`` to ``app``, one after the other;
    the responses (or the exception a request raised), in order."""
    import httpx

    out: list[Any] = []
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://testserver") as client:
        for text in texts:
            try:
                out.append(await client.request(method, path, content=text.encode(),
                                                headers={"content-type": "application/json"}))
            except Exception as exc:  # noqa: BLE001 - reported by the caller
                out.append(exc)
    return out


# -- the tests ------------------------------------------------------------------------------

@pytest.mark.slow
def test_every_field_of_every_body_refuses_non_finite_ill_typed_and_oversized_values(api):
    """test that NaN, ±Infinity, 1e309, a wrong type, a 100 kB string, a 200 000-element array
    and out-of-bound values in every field of every mutating operation's body are refused with 422
    at that field (413 over the size limit), never 5xx, nothing applied, the loop on time"""
    tc = api.tc
    doc = ok(tc.get("/openapi.json"))
    sch = Schema(doc)
    ops = mutating_operations(doc)
    assert {f"{m} {p}" for m, p, _ in ops} >= {
        "PATCH /api/params", "PUT /api/sim/environment", "POST /api/sim/disturbances", "POST /api/experiments",
        "PUT /api/reference", "POST /api/reference/preview", "POST /api/presets/fig4b", "POST /api/recordings/start"}
    quiet = quiet_overrun_fraction(api)
    ticks0, overruns0 = loop_timing(api)
    problems: list[str] = []
    counts: dict[str, int] = {}
    for method, path, schema in ops:
        base = sch.example(schema)
        before = snapshot(api)
        cases = [(body_text(body, field, raw), field, loc, what)
                 for body, field, s, loc in fields(sch, base, [], schema, [])
                 for what, raw in bad_values(sch, s)]
        n = len(cases)
        # sent from the app's own event loop (the test client's portal): the same ASGI
        # requests without a thread hop per request, which would cost most of this test's time
        answers = tc.portal.call(_send_all, api.app, method, path, [text for text, *_ in cases])
        for (text, field, loc, what), r in zip(cases, answers):
            if isinstance(r, BaseException):  # a server error (the transport re-raises it): reported
                problems.append(f"{method} {path} {['body', *field]} {what}: server error {r!r}"[:400])
                continue
            problem = check_refused(r, text, loc)
            if problem:
                problems.append(f"{method} {path} {['body', *field]} {what}: {problem}")
        counts[f"{method} {path}"] = n
        after = snapshot(api)
        if after != before:
            problems.append(f"{method} {path}: state changed: " + str(
                {k: (before[k], after[k]) for k in before if before[k] != after[k]})[:1500])
    ticks1, overruns1 = loop_timing(api)
    print("requests per operation:", counts)
    assert not problems, f"{len(problems)} problems:\n" + "\n".join(problems[:40])
    assert all(n >= 7 for n in counts.values()) and sum(counts.values()) > 1000, counts
    live_status(tc)  # the loop still runs
    allowed = max(20, OVERRUN_FRACTION * (ticks1 - ticks0), 2 * quiet * (ticks1 - ticks0))
    assert overruns1 - overruns0 <= allowed, (
        f"{overruns1 - overruns0} missed deadlines in {ticks1 - ticks0} ticks (quiet: {quiet:.2%} of them)")


def test_the_walk_reaches_nested_fields_union_members_and_array_items(api):
    """test that the field walk of the body test reaches a union member's field, an array
    item inside a tuple, the values of an object of names and a discriminator (so the test
    above exercises them)"""
    doc = ok(api.tc.get("/openapi.json"))
    sch = Schema(doc)
    seen = {}
    for method, path, schema in mutating_operations(doc):
        for _body, field, _s, loc in fields(sch, sch.example(schema), [], schema, []):
            seen[(f"{method} {path}", tuple(field))] = loc
    assert ("PUT /api/reference", ("reference", "points", 0, 1)) in seen
    assert ("PUT /api/sim/environment", ("q_wall_rad",)) in seen and ("PUT /api/sim/environment", ("hold_rad",)) in seen
    assert seen[("PUT /api/sim/environment", ("type",))] == []  # a bad tag is refused at the union
    assert ("POST /api/experiments", ("disturbances", 0, "items", 0, "torque_Nm")) in seen
    assert ("POST /api/presets/fig4b", ("settings", "a")) in seen
    assert ("PATCH /api/params", ("set", "position.rho_Nm")) in seen


def test_every_preset_fits_the_body_models():
    """test that the reference, environment and disturbances of every preset are valid by the
    API's models (a setting that changes one is checked against them)"""
    from pydantic import TypeAdapter

    from control_core.scenario import PRESETS
    from server.api.models import Disturbance, Environment, Reference

    for name, scn in PRESETS.items():
        TypeAdapter(Reference).validate_python(scn.reference)
        TypeAdapter(Environment).validate_python(scn.environment)
        for d in scn.disturbances:
            TypeAdapter(Disturbance).validate_python(d)
        assert scn.environment and scn.reference, name


# -- the body-size limit --------------------------------------------------------------------

async def _asgi_call(app: Any, method: str, path: str, headers: list[tuple[bytes, bytes]],
                     chunks: Iterator[bytes]) -> tuple[int, bytes, int]:
    """Send one HTTP request to ``app`` (ASGI), its body as ``chunks`` (``more_body`` until
    they end); return (status, response body, chunks the app took)."""
    taken = 0
    sent: list[dict[str, Any]] = []
    done = asyncio.Event()

    async def receive() -> dict[str, Any]:
        nonlocal taken
        if done.is_set():
            return {"type": "http.disconnect"}
        chunk = next(chunks, None)
        if chunk is None:
            done.set()
            return {"type": "http.request", "body": b"", "more_body": False}
        taken += 1
        return {"type": "http.request", "body": chunk, "more_body": True}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"testserver"), *headers], "client": ("127.0.0.1", 1), "server": ("testserver", 80)}
    await app(scope, receive, send)
    start = next(m for m in sent if m["type"] == "http.response.start")
    return start["status"], b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body"), taken


def _endless(chunk: bytes) -> Iterator[bytes]:
    while True:
        yield chunk


def test_a_body_over_the_limit_is_refused_unread_and_nothing_runs(api):
    """test that a body over the size limit is answered 413 (JSON) before any route runs: a
    declared length over it (nothing read), a chunked body without a length and one longer
    than its declared length (read only up to the limit), garbage that is not JSON; the
    emergency stop it was sent to is not applied"""
    before = snapshot(api)
    chunk = b"x" * 16384
    limit_chunks = MAX_BODY_BYTES // len(chunk) + 1
    cases = [
        ("declared length over the limit", [(b"content-length", str(MAX_BODY_BYTES + 1).encode())],
         lambda: iter([b"{}"]), 0),
        ("chunked, no length", [(b"transfer-encoding", b"chunked")], lambda: _endless(chunk), limit_chunks),
        ("a length that lies", [(b"content-length", b"100")], lambda: _endless(chunk), limit_chunks),
        ("not JSON, over the limit", [(b"content-type", b"application/json")],
         lambda: iter([b"\x00{[" * 100_000]), 1),
    ]
    for what, headers, chunks, max_taken in cases:
        for method, path in (("POST", "/api/estop"), ("PUT", "/api/sim/environment"),
                             ("POST", "/api/experiments")):
            status, body, taken = asyncio.run(_asgi_call(api.app, method, path, headers, chunks()))
            assert status == 413 and "bytes" in json.loads(body)["detail"], (what, path, status, body[:200])
            assert taken <= max_taken, (what, path, f"{taken} chunks read; at most {max_taken}")
    # under the limit the same garbage is read and refused by the parser (422, not 413)
    status, body, _ = asyncio.run(_asgi_call(api.app, "PUT", "/api/sim/environment",
                                             [(b"content-type", b"application/json")], iter([b"\x00{["])))
    assert status == 422 and json.loads(body)["detail"][0]["type"] == "json_invalid", body[:300]
    assert snapshot(api) == before  # the emergency stop never ran


def test_the_largest_legitimate_bodies_fit_the_limit(api):
    """test that a reference with the maximum number of waypoints at full precision is accepted
    (previewed), and that an experiment body with every list and text at its maximum, escaped
    as Python's json writes it, fits the limit and is read (refused by its content, not its size)"""
    from control_core.params import ControllerConfig, flatten
    from control_core.references import MAX_WAYPOINTS

    tc = api.tc
    points = [[i * 0.0123456789012345 - 1e-5 / 3, -0.123456789012345678 + i * 1e-7] for i in range(MAX_WAYPOINTS)]
    ref = {"type": "waypoints", "points": points, "period_s": 0.0}
    p = ok(tc.post("/api/reference/preview", json={"kind": "position", "reference": ref}))
    assert p["duration_s"] == pytest.approx(points[-1][0] + 0.5)
    disturbance = {"type": "random", "t0_s": 1.0000000000000002, "t1_s": 5.000000000000001,
                   "rms_Nm": 0.30000000000000004, "bandwidth_hz": 4.000000000000001, "edge_s": 0.25000000000000006,
                   "seed": 4294967295, "sample_hz": 1000.0000000000001}
    spec = {"preset": "fig4b", "mode": "position", "reference": ref, "disturbances": [disturbance] * 32,
            "environment": {"type": "human", "amplitudes_rad": [0.1234567890123456] * 16,
                            "frequencies_hz": [1.234567890123456] * 16, "phases_rad": [0.1234567890123456] * 16},
            "settings": {f"controller.position.rho_Nm{i:02d}": "s" * 100 for i in range(64)},
            "gains": flatten(ControllerConfig()),
            "name": "\U0001f600" * MAX_TITLE_CHARS, "notes": "\U0001f600" * MAX_TEXT_CHARS, "duration_s": 0.5}
    text = json.dumps(spec)  # ensure_ascii: each emoji is 12 bytes
    assert len(text) <= 200_000 < MAX_BODY_BYTES, f"{len(text)} bytes"  # as docs/api.md says
    r = tc.post("/api/experiments", content=text.encode(), headers={"content-type": "application/json"})
    assert r.status_code == 422 and "not both" in r.text, r.text[:300]  # read and parsed, then refused


@pytest.fixture
def http_server(api, tmp_path) -> Iterator[tuple[str, int]]:
    """The app on the module's loop served by uvicorn on a free port."""
    import uvicorn

    n_listeners = len(api.hub.listeners)
    app = create_app(api.hub, recordings_dir=tmp_path / "recordings")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: server.started, timeout_s=20.0, what="uvicorn started")
        yield "127.0.0.1", port
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        del api.hub.listeners[n_listeners:]  # the second app's recorder hook
        assert not thread.is_alive(), "uvicorn did not stop"


def test_over_http_a_declared_length_over_the_limit_is_answered_before_the_body_is_sent(api, http_server):
    """test that through a real HTTP server a request declaring a body over the limit gets its 413
    while the client has sent only the headers, and an endless chunked upload is cut off with a 413
    near the limit; neither reaches its route"""
    host, port = http_server
    before = snapshot(api)
    with socket.create_connection((host, port), timeout=10) as s:
        s.sendall(f"POST /api/estop HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
                  f"Content-Length: {MAX_BODY_BYTES * 4}\r\n\r\n".encode())
        answer = _read_until_closed(s)
    assert answer.startswith(b"HTTP/1.1 413") and b'"detail"' in answer, answer[:300]
    chunk = b"x" * 32768
    with socket.create_connection((host, port), timeout=10) as s:
        s.sendall(f"PUT /api/sim/environment HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
                  "Transfer-Encoding: chunked\r\n\r\n".encode())
        sent = 0
        answer = b""
        s.settimeout(0.05)
        t_end = time.monotonic() + 30
        while not answer and time.monotonic() < t_end:
            try:
                s.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
                sent += len(chunk)
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                pass
            try:
                answer = s.recv(65536)
            except TimeoutError:
                pass
            except ConnectionResetError:
                break
        answer += _read_until_closed(s)
    assert answer.startswith(b"HTTP/1.1 413"), (sent, answer[:300])
    assert sent <= MAX_BODY_BYTES + 64 * len(chunk), f"{sent} bytes sent before the 413"
    assert snapshot(api) == before


def _read_until_closed(s: socket.socket, timeout_s: float = 10.0) -> bytes:
    """What the server sends until it closes the connection (or ``timeout_s``)."""
    s.settimeout(timeout_s)
    data = b""
    try:
        while part := s.recv(65536):
            data += part
    except (TimeoutError, ConnectionResetError):
        pass
    return data
