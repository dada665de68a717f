"""The teacher's camera calibration page and its endpoints (``/api/calibration/*``).

The camera and the motor belong to the loop process: every endpoint is one
``calibration`` command over the runtime's queues (see
:mod:`server.rig.calibration_session`), answered between ticks. Teacher login is needed
for everything but the page itself. Bad input is a 422 naming the field and its range;
a request that does not fit the calibration's state (a rig without camera images, no
calibration started, the lab not in hold, steps missing) is a 409 saying why.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse, Response
from pydantic import Field
from starlette.concurrency import run_in_threadpool

from server import tomlio
from server.api.auth import AuthError
from server.api.deps import Teacher
from server.api.errors import responses
from server.api.loop_calls import STATE, WITH_BODY, Body, call
from server.api.models import bounded
from server.api.routers import ball_friction
from server.api.routers.pages import WEBUI
from server.limits import Limit
from server.rig.calibration import Calibration, save_calibration
from server.rig.calibration_session import (
    MAX_FRAMES,
    SETTING_LIMITS,
    SETTLE_TIMEOUT,
    STEPS,
)
from server.runtime import CommandRejected

_POLL = 0.1  # s between status polls while a capture runs

router = APIRouter()
# the ball-friction measurement's endpoints live beside the camera's, on the same page
router.include_router(ball_friction.router)
JPEG = {200: {"content": {"image/jpeg": {}}, "description": "the camera view"}}


def _setting(name: str) -> Any:
    """A slider's number, refused in the words (and range) the calibration session uses."""
    low, high = SETTING_LIMITS[name]
    return bounded(Limit(low, high)) | None


class SettingsBody(Body):
    threshold: _setting("threshold") = Field(None, description="detector threshold, grey levels")
    red_gain: _setting("red_gain") = Field(
        None, description="white balance: red gain relative to green"
    )
    blue_gain: _setting("blue_gain") = Field(
        None, description="white balance: blue gain relative to green"
    )


class StepBody(Body):
    step: int = Field(ge=1, le=STEPS, strict=True, description=f"marker step, 1..{STEPS}")


@router.get("/calibration", response_class=HTMLResponse, include_in_schema=False)
async def calibration_page() -> FileResponse:
    return FileResponse(WEBUI / "calibration.html", media_type="text/html")


@router.get("/api/calibration", responses=STATE)
async def calibration_status(lab: Teacher) -> dict[str, Any]:
    """The calibration's state (``active`` false before it starts)."""
    return await call(lab, "status")


@router.post("/api/calibration/start", responses=STATE)
async def calibration_start(lab: Teacher) -> dict[str, Any]:
    """Start calibrating (the lab must be in hold or stop; the program stops)."""
    return await call(lab, "start")


@router.get("/api/calibration/frame.jpg", response_class=Response, responses={**JPEG, **STATE})
async def calibration_frame(lab: Teacher) -> Response:
    """The newest camera frame, 240 px, upright, the detection mask tinted green."""
    view = await call(lab, "view")
    if view.get("jpeg") is None:
        raise AuthError(409, "camera: no frame has arrived yet")
    return Response(view["jpeg"], media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.put("/api/calibration/settings", responses=WITH_BODY)
async def calibration_settings(body: SettingsBody, lab: Teacher) -> dict[str, Any]:
    """Detector threshold and white balance (the running detector uses them at once)."""
    return await call(lab, "settings", **body.model_dump(exclude_none=True))


@router.post("/api/calibration/move", responses=WITH_BODY)
async def calibration_move(body: StepBody, lab: Teacher) -> dict[str, Any]:
    """Turn the beam to the step's angle (hold mode only) and hold it there."""
    return await call(lab, "move", step=body.step)


@router.post("/api/calibration/capture", responses=WITH_BODY)
async def calibration_capture(body: StepBody, lab: Teacher) -> dict[str, Any]:
    """Measure the step's marker: waits for the beam to settle and the detections."""
    await call(lab, "capture", step=body.step)
    frame_period = lab.preset.sensor["frame_period"]
    end = time.monotonic() + SETTLE_TIMEOUT + 2 * MAX_FRAMES * frame_period + 2.0
    while True:
        status = await call(lab, "status")
        if not status.get("active"):
            raise AuthError(409, "action: the calibration ended during the capture")
        if status["capture"] is None:
            break
        if time.monotonic() > end:
            raise AuthError(409, f"step: the capture of step {body.step} did not finish")
        await asyncio.sleep(_POLL)
    if status["failure"]:
        raise CommandRejected("step", status["failure"])
    return status


@router.post("/api/calibration/fit", responses=STATE)
async def calibration_fit(lab: Teacher) -> dict[str, Any]:
    """Fit the homography to the 12 steps; the reprojection error in mm per step."""
    return await call(lab, "fit")


@router.post("/api/calibration/save", responses={**STATE, **responses(507)})
async def calibration_save(lab: Teacher) -> dict[str, Any]:
    """Use the fitted calibration in the running rig and write it, with the detector
    settings, to the rig config."""
    status = await call(lab, "apply")
    tables = status.pop("calibration")
    path = lab.config.saved_config()

    def write() -> None:
        save_calibration(path, Calibration.from_table(tables["camera"]))
        tomlio.update_table(path, "detector", tables["detector"])

    try:
        await run_in_threadpool(write)
    except OSError as exc:  # disk full or gone: the old file stays (tomlio writes atomically)
        raise AuthError(507, f"cannot save the calibration to {path}: {exc}") from None
    camera = tables["camera"]
    message = f"camera calibration saved to {path} (RMS {camera['rms_mm']:.2f} mm)"
    lab.publish_event({"kind": "calibration", "message": message})
    saved = {key: camera[key] for key in ("date", "rms_mm", "max_mm")}
    return {**status, "saved": {"path": str(path), **saved}}


@router.post("/api/calibration/finish", responses=STATE)
async def calibration_finish(lab: Teacher) -> dict[str, Any]:
    """End calibrating: the beam goes back to level (the emulated rig's ball comes back)."""
    return await call(lab, "finish")
