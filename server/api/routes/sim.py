"""The simulated actuator (simulator backends only): ``GET /api/sim`` and its controls —
weight, disturbances, environment, the "human" hand, reset."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException

from server.api.hub import Hub, HubDep
from server.api.models import Disturbance, Environment, HumanBody, ResetBody, WeightBody
from server.api.responses import SimOut, api_doc

__all__ = ["router"]

router = APIRouter(prefix="/api/sim", tags=["simulator"])


def _sim(h: Hub, op: dict[str, Any], loc: tuple[str | int, ...] = ("body",)) -> dict[str, Any]:
    h.command({"op": "sim", **op}, loc=loc)
    return h.loop_status().get("sim") or {}


@router.get("", summary="the simulated actuator", **api_doc(SimOut, 409, 503))
def get_sim(h: HubDep) -> dict[str, Any]:
    sim = h.loop_status().get("sim")
    if sim is None:
        raise HTTPException(409, "the backend is not a simulator")
    return sim


@router.put("/weight", summary="the weight on the link", **api_doc(SimOut, mutating=True))
def put_weight(body: WeightBody, h: HubDep) -> dict[str, Any]:
    return _sim(h, {"action": "weight", "weight_kg": body.weight_kg}, ("body", "weight_kg"))


@router.post("/disturbances", summary="inject a disturbance (times from now)", **api_doc(SimOut, mutating=True))
def post_disturbance(disturbance: Annotated[Disturbance, Body()], h: HubDep) -> dict[str, Any]:
    return _sim(h, {"action": "inject", "disturbance": disturbance.model_dump(exclude_unset=True)})


@router.delete("/disturbances", summary="remove every disturbance", **api_doc(SimOut, mutating=True))
def delete_disturbances(h: HubDep) -> dict[str, Any]:
    return _sim(h, {"action": "clear_disturbances"})


@router.put("/environment", summary="free motion, a wall or a human", **api_doc(SimOut, mutating=True))
def put_environment(environment: Annotated[Environment, Body()], h: HubDep) -> dict[str, Any]:
    return _sim(h, {"action": "environment", "environment": environment.model_dump(exclude_unset=True)})


@router.post("/reset", summary="put the simulated actuator at rest at an angle", **api_doc(SimOut, mutating=True))
def post_sim_reset(body: ResetBody, h: HubDep) -> dict[str, Any]:
    return _sim(h, {"action": "reset", "q0_rad": body.q0_rad}, ("body", "q0_rad"))


@router.put("/human", summary="hold the 'human' hand at an angle (null releases)", **api_doc(SimOut, mutating=True))
def put_human(body: HumanBody, h: HubDep) -> dict[str, Any]:
    return _sim(h, {"action": "human_hold", "q_rad": body.q_rad}, ("body", "q_rad"))
