"""The teacher pages' commands to the loop (the camera calibration's, the ball
friction's): one command over the runtime's queues, answered between ticks; a refusal
about the state (the rig, the action, the mode, the steps) is a 409, a bad value a 422."""

from __future__ import annotations

import asyncio
from typing import Any

from pydantic import BaseModel, ConfigDict

from server.api.auth import AuthError
from server.api.errors import BODY, responses
from server.api.lab_state import Lab
from server.jsonsafe import json_safe
from server.runtime import CommandRejected, LoopUnavailable

#: fields whose refusal means "not now" (409) rather than "bad value" (422)
_STATE_FIELDS = ("rig", "action", "mode", "steps")
STATE = responses(401, 403, 409, 503)  # what a teacher's page command can answer
WITH_BODY = responses(*BODY, 401, 403, 409, 503)


class Body(BaseModel):
    """A teacher page's request body: no unknown fields, finite numbers."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


async def call(
    lab: Lab, action: str, timeout: float = 2.0, command: str = "calibration", **args: Any
) -> Any:
    """One calibration-page command (``command``: its type) to the loop; a refusal about
    the state becomes a 409."""
    if lab.runtime is None:
        raise LoopUnavailable("the control loop is not running")
    fut = lab.runtime.submit({"type": command, "action": action, **args})
    try:
        result = await asyncio.wait_for(asyncio.wrap_future(fut), timeout)
    except CommandRejected as exc:
        if exc.field in _STATE_FIELDS:
            raise AuthError(409, f"{exc.field}: {exc.message}") from None
        raise
    return result if action == "view" else json_safe(result)  # the view holds bytes
