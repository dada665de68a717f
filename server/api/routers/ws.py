"""The WebSocket ``/ws``: state, telemetry and events out; ``auth`` and ``command``
messages in (rate-limited per connection), each answered with an ``ack`` or an ``error``.
A socket that holds the driver's lease releases it when the page closes it; a connection
lost otherwise (Wi-Fi, a page too slow to read) leaves the lease waiting for the page to
reconnect (:attr:`~server.api.auth.Auth.reconnect_grace`)."""

from __future__ import annotations

import json
import time
from typing import Any

from fastapi import APIRouter, WebSocket
from pydantic import TypeAdapter, ValidationError

from server.api import models
from server.api.auth import AuthError
from server.api.deps import LabDep
from server.api.errors import with_range
from server.api.guard import POLICY_CLOSE, origin_allowed
from server.api.lab_state import Lab
from server.presets import PresetError
from server.runtime import CommandRejected, LoopUnavailable

_WS_ADAPTER: TypeAdapter = TypeAdapter(models.WsMessage)
_WS_RATE = 20.0  # messages/s a client may send on average
_WS_BURST = 40.0
_WS_MAX_VIOLATIONS = 100  # over-limit messages before the connection is closed
#: close codes of a page that left (normal closure, going away): its lease ends at once;
#: a connection lost otherwise (1006, or closed here for not reading) may come back
_PAGE_CLOSES = (1000, 1001)

router = APIRouter()


@router.websocket("/ws")
async def ws_endpoint(websocket: WebSocket, lab: LabDep) -> None:
    host = websocket.headers.get("host")
    if not origin_allowed(websocket.headers.get("origin"), host, lab.allowed_hosts):
        await websocket.close(code=POLICY_CLOSE, reason="cross-origin WebSocket refused")
        return
    await websocket.accept()
    address = websocket.client.host if websocket.client else "?"
    client = lab.hub.add(websocket, address)
    lab.hub.send(client, json.dumps({"type": "state", **lab.state()}))
    allowance, stamp, violations = _WS_BURST, time.monotonic(), 0
    closed_by_page = False  # the page said goodbye (tab closed, navigated away)
    try:
        while not client.closed:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                closed_by_page = message.get("code") in _PAGE_CLOSES
                break
            now = time.monotonic()
            allowance = min(_WS_BURST, allowance + (now - stamp) * _WS_RATE)
            stamp = now
            if allowance < 1.0:
                violations += 1
                if violations > _WS_MAX_VIOLATIONS:
                    await websocket.close(code=POLICY_CLOSE, reason="too many messages")
                    break
                _ws_error(lab, client, None, 429, "rate", "too many messages; slow down")
                continue
            allowance -= 1.0
            await _ws_message(lab, client, message)
    finally:
        await lab.hub.remove(client)
        _unbind(lab, client, closed_by_page)


def _ws_error(
    lab: Lab, client: Any, msg_id: Any, status: int, field: str, message: str,
    bounds: tuple[float, float, str] | None = None,
) -> None:  # fmt: skip
    body = {"type": "error", "id": msg_id, "status": status, "field": field, "message": message}
    lab.hub.send(client, json.dumps(with_range(body, bounds)))


def _unbind(lab: Lab, client: Any, closed_by_page: bool = False) -> None:
    """A closed WebSocket that held the lease: when it was the last, the lease ends if the
    page closed it, else it waits for the page to reconnect (a throw or revolve under way
    stops at once either way)."""
    lease = lab.auth.lease
    if lease is None or client.token != lease.token or not lab.auth.unbind():
        return
    if closed_by_page:
        lab.auth.lease = None
        lab.driver_lost("the driver disconnected")
    else:
        lab.driver_detached()


async def _ws_message(lab: Lab, client: Any, message: dict[str, Any]) -> None:
    """Handle one client message; every failure becomes an ``error`` message."""
    if message.get("bytes") is not None:
        _ws_error(lab, client, None, 400, "message", "binary frames are not supported")
        return
    try:
        raw = json.loads(message.get("text") or "")
    except (ValueError, RecursionError):  # RecursionError: nested past the parser's limit
        _ws_error(lab, client, None, 400, "message", "not valid JSON")
        return
    msg_id = raw.get("id") if isinstance(raw, dict) else None
    if not isinstance(msg_id, str | int | None) or isinstance(msg_id, bool):
        msg_id = None
    try:
        msg = _WS_ADAPTER.validate_python(raw)
    except ValidationError as exc:
        field, words = models.field_error(exc.errors(), "message")
        _ws_error(lab, client, msg_id, 422, field, f"{field}: {words}",
                  models.field_range(exc.errors()))  # fmt: skip
        return
    if isinstance(msg, models.AuthMessage):
        if msg.token != client.token:  # a new token: the old one's binding ends
            _unbind(lab, client)
            client.token = msg.token
            if lab.auth.is_driver(msg.token):
                lab.auth.bind()
        if lab.auth.is_driver(msg.token):
            role = "driver"
        else:
            role = "teacher" if lab.auth.is_teacher(msg.token) else "observer"
        lab.hub.send(client, json.dumps({"type": "ack", "id": msg_id, "result": {"role": role}}))
        return
    try:
        result = await lab.command(msg.command, client.token)
    except AuthError as exc:
        _ws_error(lab, client, msg_id, exc.status, "token", exc.message)
    except PresetError as exc:
        _ws_error(lab, client, msg_id, 422, exc.field, f"{exc.field}: {exc.message}", exc.bounds)
    except CommandRejected as exc:
        _ws_error(lab, client, msg_id, 422, exc.field, f"{exc.field}: {exc.message}")
    except (LoopUnavailable, TimeoutError) as exc:
        _ws_error(lab, client, msg_id, 503, "loop", str(exc) or "the loop did not answer")
    else:
        lab.hub.send(client, json.dumps({"type": "ack", "id": msg_id, "result": result}))
