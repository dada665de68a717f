"""The REST API's error answers: their bodies, which codes a route declares, the 413 limit.

Every error but 422 is ``{"detail": "<what went wrong, for the user>"}`` (413 adds the
limit); 422 names the field (:class:`FieldErrorBody`). Routes declare their codes with
:func:`responses`, so the OpenAPI schema lists what each can really return and the
schemathesis fuzz test can check status codes and error bodies against it.
:func:`unprocessable` is the 422 the app's own checks answer; :class:`BodyLimit` refuses
request bodies over a size before the app reads them.
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

MAX_BODY_BYTES = 1024 * 1024  # the largest JSON body is a preset, a few kB


class ErrorBody(BaseModel):
    """An error that is not about one field: what went wrong, in words."""

    model_config = ConfigDict(extra="forbid")
    detail: str


class TooLargeBody(ErrorBody):
    """413: the body was larger than the limit."""

    max_bytes: int = Field(description="the largest body accepted here, bytes")


class FieldProblem(BaseModel):
    model_config = ConfigDict(extra="forbid")
    loc: list[str | int] = Field(description='where: ["body", "d"], ["query", "name"]...')
    msg: str
    type: str


class FieldRange(BaseModel):
    """The allowed range of a number that was out of it, in the API's SI unit."""

    model_config = ConfigDict(extra="forbid")
    min: float
    max: float
    unit: str


class FieldErrorBody(BaseModel):
    """422: the first offending field and a message naming it and its allowed range."""

    model_config = ConfigDict(extra="forbid")
    detail: list[FieldProblem]
    field: str
    message: str
    range: FieldRange | None = Field(None, description="present when a number was out of range")


_ERRORS: dict[int, tuple[type[BaseModel], str]] = {
    400: (ErrorBody, "the body cannot be parsed (e.g. JSON nested too deep)"),
    401: (ErrorBody, "no token (take the lease or log in), or a wrong password"),
    403: (
        ErrorBody,
        "this token's role may not do this, the session expired, or the request "
        "came from another site's page",
    ),
    404: (ErrorBody, "no such preset or recording"),
    409: (ErrorBody, "someone else drives, a recording runs, or the rig is not the sim"),
    413: (TooLargeBody, "the request body is larger than the limit"),
    415: (ErrorBody, "the body's content type is not JSON (or TOML for an import)"),
    422: (FieldErrorBody, "a value is invalid: the field and its allowed range"),
    429: (ErrorBody, "too many failed logins or requests from this address; wait"),
    503: (
        ErrorBody,
        "the control loop or the 3D view is not running or did not answer; no teacher password",
    ),
    507: (ErrorBody, "the data directory's disk is full"),
}

BODY = (400, 413, 422)  # any route that reads a JSON body
COMMAND = (*BODY, 401, 403, 503)  # a command to the loop (driver or teacher)
TEACHER = (401, 403, 422, 503)  # a teacher action that may switch the exercise
GUARD = (403, 415, 429)  # every state-changing route (server.api.guard.RequestGuard)


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route that can answer ``codes`` (model and description)."""
    return {
        code: {"model": _ERRORS[code][0], "description": _ERRORS[code][1]}
        for code in sorted(set(codes))
    }


def too_large(max_bytes: int) -> JSONResponse:
    """The 413 answer naming the limit."""
    size = f"{max_bytes} bytes"
    for scale, unit in ((1 << 20, "MiB"), (1 << 10, "KiB")):
        if max_bytes % scale == 0:
            size = f"{max_bytes // scale} {unit} ({size})"
            break
    detail = f"the request body is larger than the limit of {size}"
    return JSONResponse({"detail": detail, "max_bytes": max_bytes}, status_code=413)


def unprocessable(
    field: str, message: str, bounds: tuple[float, float, str] | None = None
) -> JSONResponse:
    """The 422 answer naming ``field`` (and its allowed range, if given)."""
    body: dict[str, Any] = {
        "detail": [{"loc": ["body", field], "msg": message, "type": "value_error"}],
        "field": field,
        "message": f"{field}: {message}",
    }
    return JSONResponse(with_range(body, bounds), status_code=422)


def with_range(body: dict[str, Any], bounds: tuple[float, float, str] | None) -> dict[str, Any]:
    """A 422 body (or WebSocket error) with the allowed range, which the page shows in its
    own units (mm, deg)."""
    if bounds is not None and math.isfinite(bounds[0]) and math.isfinite(bounds[1]):
        body["range"] = {"min": bounds[0], "max": bounds[1], "unit": bounds[2]}
    return body


class BodyLimit:
    """ASGI middleware: HTTP request bodies over ``max_bytes`` get a 413, never the app.

    A ``Content-Length`` over the limit is refused before any body is read; otherwise
    the body is read here, counting the bytes (chunked bodies have no length), and
    handed on once whole. It holds at most the limit plus one chunk (twice the limit
    for a moment while the chunks are joined). Not FastAPI's own ``max_body_size``
    (0.168): tried, it answers a plain-text "Content Too Large" without the limit and
    reads a chunked body to its end (64 MiB in the test) before answering.
    """

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length", b"")
        if length.isdigit() and int(length) > self.max_bytes:
            await self._refuse(scope, receive, send)
            return
        chunks: list[bytes] = []
        size, more = 0, True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # the client left: the app sees only that
                replay = [message]
                break
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > self.max_bytes:
                await self._refuse(scope, receive, send)
                return
            more = message.get("more_body", False)
        else:
            replay = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

        async def replayed() -> Message:
            return replay.pop(0) if replay else await receive()

        await self.app(scope, replayed, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = too_large(self.max_bytes)
        response.headers["connection"] = "close"  # the unread rest of the body is dropped
        await response(scope, receive, send)
