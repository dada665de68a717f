"""Commands to the loop over REST: reference, gains, mode, STOP, the open-loop drop, the
ball placed on the presented tip and the simulated rig's reset, push and sensor settings
(the WebSocket's ``command`` messages do the same)."""

from __future__ import annotations

from fastapi import APIRouter

from server.api import models
from server.api.deps import LabDep, Token
from server.api.errors import BODY, COMMAND, responses

router = APIRouter()


@router.put("/api/reference", responses=responses(*COMMAND))
async def put_reference(body: models.ReferenceCommand, lab: LabDep, token: Token):
    return {"ok": True, "result": await lab.command(body, token)}


@router.put("/api/gains", responses=responses(*COMMAND))
async def put_gains(body: models.GainValues, lab: LabDep, token: Token):
    cmd = models.GainsCommand(values=body)
    return {"ok": True, "result": await lab.command(cmd, token)}


@router.post("/api/mode", responses=responses(*COMMAND))
async def post_mode(body: models.ModeCommand, lab: LabDep, token: Token):
    return {"ok": True, "result": await lab.command(body, token)}


@router.post("/api/stop", responses=responses(*BODY, 503))
async def post_stop(lab: LabDep, body: models.StopCommand | None = None):
    return {"ok": True, "result": await lab.command(body or models.StopCommand(), None)}


@router.post("/api/sim/reset", responses=responses(*COMMAND, 409))
async def sim_reset(body: models.SimResetCommand, lab: LabDep, token: Token):
    return {"ok": True, "result": await lab.command(body, token)}


@router.post("/api/sim/push", responses=responses(*COMMAND, 409))
async def sim_push(body: models.SimPushCommand, lab: LabDep, token: Token):
    return {"ok": True, "result": await lab.command(body, token)}


@router.put("/api/sim/sensor", responses=responses(*COMMAND))
async def sim_sensor(body: models.SensorCommand, lab: LabDep, token: Token):
    return {"ok": True, "result": await lab.command(body, token)}


@router.post("/api/drop", responses=responses(*COMMAND))
async def post_drop(body: models.DropCommand, lab: LabDep, token: Token):
    """Thesis Fig. 5.6 on this rig, from hold: the ball at rest at ``d`` on the level beam
    (the simulated and emulated rigs put it there; on a real rig the camera must see it
    there), the motor off, and the model run from the same measured start beside it
    (``theta_twin``, ``d_twin``). Recorded as ``drop`` unless a recording runs already."""
    result = await lab.command(body, token)
    what = "the open-loop drop (Fig. 5.6)"
    recording = lab.start_timed_run("drop", result["duration"] + 0.2, what)
    return {"ok": True, "result": result, "recording": recording}


@router.post("/api/place_tip", responses=responses(*COMMAND))
async def post_place_tip(body: models.PlaceTipCommand, lab: LabDep, token: Token):
    """The simulated or emulated rig's hand puts the ball at ``alpha`` on the tip of the
    right end while balance_round waits for it (phase ``wait_ball``); balancing starts
    when the camera sees it there. A real rig refuses it: a person places the ball."""
    return {"ok": True, "result": await lab.command(body, token)}
