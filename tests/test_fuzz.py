"""A schema-driven fuzzer (schemathesis) over the OpenAPI of the server: no 5xx, and no state
change from any rejected (4xx) request."""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402

from server.api.app import Hub, create_app  # noqa: E402

from .loop_helpers import control_process  # noqa: E402


@pytest.fixture(scope="module")
def fuzz_target(tmp_path_factory):
    with control_process() as (proc, client):
        hub = Hub(client.seg.name)
        app = create_app(hub, recordings_dir=tmp_path_factory.mktemp("fuzz-recordings"))
        yield app, hub
        hub.close()


def snapshot(hub: Hub, app) -> dict:
    """What only a successful command may change (not the plant's motion or a latched fault)."""
    st = hub.seg.read_status() or {}
    sim = st.get("sim") or {}
    return {
        "config": st.get("config"), "safety": st.get("safety"), "reference": st.get("reference"),
        "enabled": st.get("enabled"), "preset": (st.get("preset") or {}).get("t0_s"),
        "weight": sim.get("weight_kg"), "environment": sim.get("environment"),
        "disturbances": len(sim.get("disturbances") or []), "cmd_version": st.get("cmd_version"),
        "recordings": sorted(p.name for p in app.state.recordings.root.glob("*")),
        "recording": app.state.recordings.active_name,
    }


def test_no_server_error_and_no_change_from_rejected_requests(fuzz_target):
    """test that fuzzed requests to every operation never get a 5xx and a rejected one changes nothing"""
    from hypothesis import given

    app, hub = fuzz_target
    # experiments run for up to an hour each: they are tested by hand (tests/test_api.py)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app).exclude(path_regex="^/api/experiments")
    seen = []
    for result in schema.get_all_operations():
        op = result.ok()

        @given(case=op.as_strategy())
        @settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                  database=None)
        def check(case):
            before = snapshot(hub, app)
            response = case.call()
            assert response.status_code < 500, (case.method, case.formatted_path, response.text[:300])
            if 400 <= response.status_code < 500:
                assert snapshot(hub, app) == before, (case.method, case.formatted_path, response.status_code,
                                                      response.text[:300])
            if app.state.recordings.active is not None:
                app.state.recordings.stop()
            if hub.seg.fault:
                hub.command({"op": "clear_fault"})

        check()
        seen.append(f"{op.method.upper()} {op.path}")
    assert len(seen) >= 20, seen
