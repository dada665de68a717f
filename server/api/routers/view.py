"""The 3D view of one lab page: the page's replay moves its own view, no one else's."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from server.api import models
from server.api.deps import LabDep
from server.api.errors import BODY, responses

router = APIRouter()


@router.put(
    "/api/view/replay", response_model=models.ViewReplay, responses=responses(*BODY, 404, 503)
)
async def replay_view(lab: LabDep, body: models.ViewReplay):
    """Show the page's own 3D view (``viewer``, the id in its view's URL) at ``t`` s into
    ``recording``, or live again (``recording: null``). Anyone may ask: it changes only
    what that one view shows (the id is the page's secret), never the rig."""
    if body.recording is not None:
        try:
            lab.recorder.path(body.recording, ".csv")
        except KeyError:
            return JSONResponse({"detail": f"no recording {body.recording!r}"}, 404)
    if lab.scene is None:
        return JSONResponse({"detail": lab.scene_note or "the 3D view is not running"}, 503)
    lab.scene.show_view(body.viewer, body.recording, body.t)
    return body
