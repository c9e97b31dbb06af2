"""Recordings: ``/api/recordings`` — list, start, stop, annotate, download, delete
(:class:`server.api.recordings.RecordingManager` does the work)."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse

from server.api.errors import invalid
from server.api.models import AnnotationBody, StartBody
from server.api.recordings import RecordingManager
from server.api.responses import AnnotatedOut, DeletedOut, RecordingListOut, RecordingOut, api_doc

__all__ = ["router"]

router = APIRouter(prefix="/api/recordings", tags=["recordings"])


def get_recordings(request: Request) -> RecordingManager:
    return request.app.state.recordings


RecDep = Annotated[RecordingManager, Depends(get_recordings)]

_MCAP_FILE = {"description": "the MCAP file",
              "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}


@router.get("", summary="list recordings (size, duration, samples, drops)", **api_doc(RecordingListOut))
def list_recordings(m: RecDep) -> dict[str, Any]:
    return {"active": m.active_name, "recordings": m.list()}


@router.post("/start", summary="start recording every sample", **api_doc(RecordingOut, mutating=True))
def start(body: StartBody, m: RecDep) -> dict[str, Any]:
    try:
        return m.start(body.name, body.notes)
    except ValueError as exc:
        raise invalid(("body", "name"), str(exc)) from None
    except RuntimeError as exc:
        raise HTTPException(409, str(exc)) from None


@router.post("/stop", summary="stop the running recording", **api_doc(RecordingOut, mutating=True))
def stop(m: RecDep) -> dict[str, Any]:
    try:
        return m.stop()
    except RuntimeError as exc:
        raise HTTPException(409, str(exc)) from None


@router.post("/annotate", summary="add a note to the running recording", **api_doc(AnnotatedOut, mutating=True))
def annotate(body: AnnotationBody, m: RecDep) -> dict[str, Any]:
    if m.active is None:
        raise HTTPException(409, "not recording")
    m.log_event("annotation", {"text": body.text, "wall_time_s": time.time()})
    return {"ok": True}


@router.get("/{filename}", summary="download a recording (streamed)", response_class=FileResponse,
            **api_doc(None, 400, 404, ok=_MCAP_FILE))
def download(filename: str, m: RecDep) -> FileResponse:
    try:
        p = m.path_of(filename)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    if not p.is_file():
        raise HTTPException(404, f"no recording {filename!r}")
    return FileResponse(p, media_type="application/octet-stream", filename=p.name)


@router.delete("/{filename}", summary="delete a recording", **api_doc(DeletedOut, 400, 404, mutating=True))
def delete(filename: str, m: RecDep) -> dict[str, Any]:
    try:
        m.delete(filename)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    except FileNotFoundError:
        raise HTTPException(404, f"no recording {filename!r}") from None
    except RuntimeError as exc:
        raise HTTPException(409, str(exc)) from None
    return {"deleted": filename}
