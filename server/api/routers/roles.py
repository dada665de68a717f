"""Who may do what: the driver's lease (take, release, idle time) and the teacher's login."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Request

from server.api import models
from server.api.deps import LabDep, Token
from server.api.errors import BODY, responses

router = APIRouter()


@router.post("/api/driver", responses=responses(*BODY, 409))
async def take_lease(
    request: Request, lab: LabDep, body: models.DriverRequest | None = None
) -> dict[str, Any]:
    """Take the lease; ``name`` is how the class sees the driver (else their address)."""
    address = request.client.host if request.client else "someone"
    name = body.name.strip() if body is not None and body.name else f"a student at {address}"
    token = lab.auth.acquire(f"driver at {address}", name=name)
    lab.publish_event({"kind": "driver", "message": f"{name} drives", "driver": name})
    return {"token": token, "expires_in": lab.auth.lease_timeout}


@router.delete("/api/driver", responses=responses(403))
async def release_lease(lab: LabDep, token: Token) -> dict[str, Any]:
    released = lab.auth.release(token)
    if released:
        lab.driver_lost("the driver lease was released")
    return {"released": released}


@router.put("/api/driver/idle", responses=responses(*BODY, 401, 403))
async def set_lease_idle(body: models.LeaseIdle, lab: LabDep, token: Token):
    """Teacher: a lease ends after this many minutes without a command (even while
    its WebSocket stays open)."""
    lab.auth.require_teacher(token)
    lab.auth.idle_timeout = body.minutes * 60.0
    return {"ok": True, "minutes": body.minutes}


@router.post("/api/login", responses=responses(*BODY, 401, 429, 503))
async def login(body: models.LoginBody, request: Request, lab: LabDep) -> dict[str, Any]:
    client = request.client.host if request.client else "?"
    token = await asyncio.to_thread(lab.auth.login, body.password, client)
    return {"token": token, "expires_in": lab.auth.session_ttl}


@router.delete("/api/login")
async def logout(lab: LabDep, token: Token) -> dict[str, Any]:
    lab.auth.logout(token or "")
    return {"ok": True}
