"""The ball-friction (b2) measurement on the teacher's calibration page
(``/api/calibration/ball-friction*``).

The releases run in the loop process (:mod:`server.rig.ball_friction_session`), one
``ball_friction`` command per request, teacher only, as the camera calibration's. Once
the last release is recorded the status call starts their fit here, in a worker thread
(the fit is not for a tick, nor for a request to wait on), once per measurement, and
keeps the figures for the page. Save
writes ``[model] b2`` to the rig config the lab runs on (the emulated rig's: the data
folder's ``emulated-rig.toml``, as the camera calibration) and puts it in use in the
running lab (:func:`_use`); the simulated rig has no rig config, so there the result is
shown and save says so (409).
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter
from pydantic import AfterValidator, Field
from pydantic_core import PydanticCustomError
from starlette.concurrency import run_in_threadpool

from server.api.auth import AuthError
from server.api.deps import Teacher
from server.api.errors import responses
from server.api.lab_state import Lab
from server.api.loop_calls import STATE, WITH_BODY, Body, call
from server.api.models import Number
from server.rig.measure import MAX_TILTS, TILT_MAX, TILT_MIN
from server.runtime import CommandRejected, LoopUnavailable

router = APIRouter()
_COMMAND = "ball_friction"
_FITTING: set[asyncio.Task] = set()  # the fits under way (a task needs a reference)


def _tilt(value: float) -> float:
    if not TILT_MIN <= abs(value) <= TILT_MAX:
        words = (f"must be within [{-TILT_MAX:g}, {TILT_MAX:g}] rad and at least {TILT_MIN:g} "
                 f"rad in size, got {value!r}")  # fmt: skip
        raise PydanticCustomError("out_of_range", words, {"lo": -TILT_MAX, "hi": TILT_MAX,
                                                          "unit": "rad"})  # fmt: skip
    return value


Tilt = Annotated[Number, AfterValidator(_tilt)]


class StartBody(Body):
    tilts: list[Tilt] | None = Field(
        None, min_length=1, max_length=MAX_TILTS,
        description=f"the beam's tilt for each release, rad ({TILT_MIN:g} to {TILT_MAX:g} in "
        "size, either sign; default +-0.04, +-0.07)",
    )  # fmt: skip


async def _status(lab: Lab) -> dict[str, Any]:
    """The loop's status of the measurement; once all releases are in, the fit starts in
    the background (a status call never waits for it) and ``result`` is its figures."""
    status = await call(lab, "status", command=_COMMAND)
    number = status.get("number")
    fit = lab.ball_friction
    if status.get("done") and (fit is None or fit["number"] != number):
        fit = lab.ball_friction = {"number": number, "fitting": True}  # no await before: once
        task = asyncio.create_task(_fit_in_background(lab, number))
        _FITTING.add(task)
        task.add_done_callback(_FITTING.discard)
    mine = fit is not None and fit["number"] == number
    status["fitting"] = mine and bool(fit.get("fitting"))
    status["result"] = fit if mine and not status["fitting"] else None
    return status


async def _fit_in_background(lab: Lab, number: int) -> None:
    try:
        runs = await call(lab, "runs", timeout=10.0, command=_COMMAND)
        fit = await run_in_threadpool(_fit, lab, runs)
    except (AuthError, CommandRejected, LoopUnavailable, TimeoutError) as exc:
        fit = {"error": f"the releases could not be fetched from the loop: {exc}"}
    lab.ball_friction = {"number": number, **fit}
    summary = fit.get("summary") or fit["error"]
    lab.publish_event({"kind": "calibration", "message": f"ball friction: {summary}"})


def _fit(lab: Lab, runs: dict[str, Any]) -> dict[str, Any]:
    """Worker thread: the figures of the fit, or why there are none (``error``)."""
    from server.rig.ball_friction import fit_ball_friction
    from server.rig.ball_friction_session import result_figures, runs_from_lists

    try:
        result = fit_ball_friction(runs_from_lists(runs["runs"]), lab.params)
    except ValueError as exc:  # the ball did not roll, or was not seen
        return {"error": str(exc)}
    return result_figures(result, runs["tilts"])


@router.get("/api/calibration/ball-friction", responses=STATE)
async def ball_friction_status(lab: Teacher) -> dict[str, Any]:
    """The measurement's progress and prompt; its fit (``result``) once it is done."""
    return await _status(lab)


@router.post("/api/calibration/ball-friction/start", responses=WITH_BODY)
async def ball_friction_start(lab: Teacher, body: StartBody | None = None) -> dict[str, Any]:
    """Start measuring b2 (the lab must be in hold; the program stops): the beam is held
    at each tilt and the ball let go at its high end."""
    tilts = body.tilts if body is not None else None
    return await call(lab, "start", command=_COMMAND, tilts=tilts)


@router.post("/api/calibration/ball-friction/cancel", responses=STATE)
async def ball_friction_cancel(lab: Teacher) -> dict[str, Any]:
    """Cancel a running measurement (the beam goes level), or forget a finished one."""
    return await call(lab, "cancel", command=_COMMAND)


@router.post("/api/calibration/ball-friction/save", responses={**STATE, **responses(507)})
async def ball_friction_save(lab: Teacher) -> dict[str, Any]:
    """Write the fitted b2 to the rig config's ``[model]`` (its other values and
    comments kept) and put it in use in the running lab, which must be in hold or stop
    (409 otherwise: press hold first); ``saved.in_use``: the b2 the loop's model uses."""
    status = await _status(lab)
    fit = status["result"]
    if fit is None or "b2" not in fit:
        why = (
            fit["error"]
            if fit
            else "b2 is still being fitted: a moment"
            if status["fitting"]
            else "no measured b2 yet: run the measurement first"
        )
        raise AuthError(409, f"result: {why}")
    if lab.config.rig == "sim":
        raise AuthError(409, f"rig: the simulated rig has no rig config to write (b2 = "
                        f"{fit['b2']:.4e} N m s/rad is shown only); on a real rig it goes to "
                        "the rig config the lab was started with")  # fmt: skip
    mode = lab.runtime.status.get("mode") if lab.runtime else None
    if mode not in ("hold", "stop"):  # the loop checks again when it takes it
        raise AuthError(409, f"mode: b2 is saved and goes into use in hold or stop (the lab "
                        f"is in {mode}): press hold first")  # fmt: skip
    from server.rig.ball_friction import save_b2

    path = lab.config.saved_config()
    try:
        await run_in_threadpool(save_b2, path, fit["b2"])
    except OSError as exc:  # disk full or gone: the old file stays (tomlio writes atomically)
        raise AuthError(507, f"cannot save b2 to {path}: {exc}") from None
    message = f"ball friction b2 = {fit['b2']:.4e} N m s/rad saved to {path} ([model] b2)"
    lab.publish_event({"kind": "calibration", "message": message})
    try:
        in_use = await _use(lab, fit["b2"])
    except AuthError as exc:
        raise AuthError(exc.status, f"{exc.message} (b2 was written to {path}; the lab "
                        "uses it once saved again in hold)") from None  # fmt: skip
    return {**status, "saved": {"path": str(path), "b2": fit["b2"], "in_use": in_use}}


async def _use(lab: Lab, b2: float) -> float:
    """Put ``b2`` in use in the running lab without a restart: the active exercise's
    throws and revolve are planned for it here, in a worker thread (the revolve's plans
    may take minutes to solve; every page hears how far they are) and its controllers
    designed, then the loop rebuilds its model from them between two ticks, designing
    nothing. Returns the b2 the loop uses."""
    params = lab.params.replace(b2=b2)
    command = {"type": "preset", "preset": lab.preset.to_dict()}
    planned = await lab.plan_preset(command, params)
    used = await call(lab, "use", timeout=10.0, command=_COMMAND, b2=b2,
                      plans=planned["plans"], revolve=planned["revolve"],
                      designs=planned["designs"], preset=lab.preset.name)  # fmt: skip
    lab.params = params  # the web side's planners and fits as the loop's model
    return used["b2"]
