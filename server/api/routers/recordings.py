"""Recordings: list, start and stop one, and download its CSV and its JSON results."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse, JSONResponse

from server.api import models
from server.api.deps import LabDep, Token
from server.api.errors import BODY, responses, unprocessable
from server.api.lab_state import Lab

router = APIRouter()


@router.get("/api/recordings")
async def list_recordings(lab: LabDep) -> list[dict[str, Any]]:
    return lab.recorder.list()


@router.post("/api/recordings", responses=responses(*BODY, 401, 403, 409, 507))
async def start_recording(lab: LabDep, token: Token, body: models.RecordingStart | None = None):
    lab.auth.require_command(token)
    if lab.recorder.active:
        return JSONResponse({"detail": f"recording {lab.recorder.active} is running"}, 409)
    try:
        rec_id = lab.recorder.start(body.name if body else None, lab.recording_meta())
    except OSError as exc:  # the data dir's disk is full or gone
        return JSONResponse({"detail": f"cannot start a recording: {exc}"}, 507)
    lab.publish_event({"kind": "recording", "message": f"recording {rec_id} started"})
    return {"id": rec_id}


@router.post("/api/recordings/stop", responses=responses(401, 403, 507))
async def stop_recording(lab: LabDep, token: Token):
    lab.auth.require_command(token)
    rec_id = lab.recorder.active
    try:
        lab.recorder.stop()
    except OSError as exc:  # the disk filled up: what reached it is kept
        lab.publish_event({"kind": "error", "message": f"recording stopped: {exc}"})
        return JSONResponse({"detail": f"recording {rec_id} stopped, not all saved: {exc}"},
                            507)  # fmt: skip
    if rec_id:
        lab.publish_event({"kind": "recording", "message": f"recording {rec_id} stopped"})
    return {"id": rec_id}


def _recording_file(lab: Lab, rec_id: str, suffix: str, media: str):
    try:
        path = lab.recorder.path(rec_id, suffix)
    except ValueError as exc:
        return unprocessable("id", str(exc).removeprefix("recording id: "))
    except KeyError:
        return JSONResponse({"detail": f"no recording {rec_id!r}"}, 404)
    return FileResponse(path, media_type=media, filename=path.name)


@router.get("/api/recordings/{rec_id}.csv", responses=responses(404, 422))
async def recording_csv(rec_id: str, lab: LabDep):
    return _recording_file(lab, rec_id, ".csv", "text/csv")


@router.get("/api/recordings/{rec_id}.json", responses=responses(404, 422))
async def recording_json(rec_id: str, lab: LabDep):
    return _recording_file(lab, rec_id, ".json", "application/json")
