"""Field-level errors: the 422 answers of the API, in one shape.

Every invalid input is answered ``422 {"detail": [{"loc": [...], "msg": ..., "type": ...}]}``
(FastAPI's shape).  ``loc`` is the place in the request: ``["body", <keys and indices into the
JSON document>]`` (or ``["header", name]``, ``["path", name]``).  Pydantic names the member of a
tagged union in its locations (``["body", "wall", "q_wall_rad"]``); :func:`document_loc` takes
such names out, so a location always walks the document the client sent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from fastapi import HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

__all__ = ["field_error", "invalid", "document_loc", "strict_json", "validation_error_handler"]

#: echoed inputs longer than this (characters, or items) are shortened in an error
ECHO_MAX = 200


def field_error(loc: Sequence[str | int], msg: str, type_: str = "value_error") -> dict[str, Any]:
    """One entry of a 422's ``detail``."""
    return {"loc": list(loc), "msg": msg, "type": type_}


def invalid(loc: Sequence[str | int], msg: str) -> HTTPException:
    """A 422 naming one field."""
    return HTTPException(422, [field_error(loc, msg)])


def document_loc(loc: Sequence[str | int], body: Any) -> list[str | int]:
    """``loc`` of a body error as a path into ``body``: the tag of a discriminated union's
    member is dropped, and so is a union member's type name below a scalar; a missing
    field's name is kept.  Other locations (headers, a body that is not a JSON document)
    are returned as they are."""
    loc = list(loc)
    if not loc or loc[0] != "body" or not isinstance(body, (dict, list)):
        return loc
    out: list[str | int] = ["body"]
    node: Any = body
    for part in loc[1:]:
        if isinstance(node, dict) and isinstance(part, str) and part in node:
            node = node[part]
        elif isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node):
            node = node[part]
        elif isinstance(node, dict) and node.get("type") == part:
            continue  # the member chosen by the "type" tag
        elif isinstance(node, (dict, list)):
            out.append(part)  # a missing field: named, nothing below it
            break
        else:
            break  # below a scalar only a union member's type name follows
        out.append(part)
    return out


def strict_json(obj: Any) -> Any:
    """Non-finite floats → their repr (so that an error can quote a NaN input in strict JSON)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    return obj


def _echo(value: Any) -> Any:
    """An input as quoted in an error: long strings and containers shortened."""
    if isinstance(value, str) and len(value) > ECHO_MAX:
        return value[:ECHO_MAX] + f"… ({len(value)} characters)"
    if isinstance(value, (list, tuple, dict)) and len(value) > 20:
        return f"<{type(value).__name__} of {len(value)} items>"
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>"
    return value


async def validation_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """422 for a request that fails its model: locations as paths into the document, inputs
    quoted in strict JSON (FastAPI's own handler fails on an echoed NaN)."""
    assert isinstance(exc, RequestValidationError)
    body = getattr(exc, "body", None)
    errors = []
    for e in exc.errors():
        e = dict(e)
        e["loc"] = document_loc(e.get("loc", ()), body)
        if isinstance(e.get("input"), (bytes, bytearray)) and e["loc"] == ["body"]:
            e["msg"] = "send the body as JSON (Content-Type: application/json)"  # not read as JSON
        if "input" in e:
            e["input"] = _echo(e["input"])
        e.pop("url", None)
        errors.append(e)
    return JSONResponse(status_code=422, content={"detail": strict_json(jsonable_encoder(errors))})
