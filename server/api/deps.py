"""What every router shares: the lab, the caller's token, the teacher check.

The routers reach the app's one :class:`~server.api.lab_state.Lab` (``app.state.lab``)
through :data:`LabDep`, never by importing :mod:`server.api.app`, which imports them.
Every dependency here is ``async``: FastAPI runs a plain ``def`` one in the thread
pool, and STOP must never wait behind it.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from starlette.requests import HTTPConnection

from server.api.lab_state import Lab


async def get_lab(connection: HTTPConnection) -> Lab:
    """The app's lab, for a request or a WebSocket alike."""
    return connection.app.state.lab


async def bearer(request: Request) -> str | None:
    """The request's ``Authorization: Bearer`` token, if it has one."""
    header = request.headers.get("authorization", "")
    return header[7:].strip() or None if header.lower().startswith("bearer ") else None


LabDep = Annotated[Lab, Depends(get_lab)]
Token = Annotated[str | None, Depends(bearer)]


async def teacher_lab(lab: LabDep, token: Token) -> Lab:
    """The lab, once the token is the teacher's (401 / 403 otherwise). FastAPI solves
    dependencies before it validates the body, so this refusal comes before a bad body's
    422; a route whose 422 should not depend on the token checks the role in its body."""
    lab.auth.require_teacher(token)
    return lab


Teacher = Annotated[Lab, Depends(teacher_lab)]
