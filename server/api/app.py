"""The lab's ASGI app: :func:`create_app` builds the :class:`Lab` and assembles the app
around it (lifespan, middleware, error answers, the routers of :mod:`server.api.routers`).

The routers get the lab from :mod:`server.api.deps`, never from here. The calibration
router imports the planners' and the camera's modules, so with the simulated rig (no
camera) it is included just after the address, where stand-ins answered 503 until then.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.middleware.gzip import GZipMiddleware
from starlette.middleware.trustedhost import TrustedHostMiddleware

from server.api import models
from server.api.auth import AuthError
from server.api.errors import GUARD, BodyLimit, responses, unprocessable, with_range
from server.api.guard import STATE_CHANGING, Buckets, RequestGuard
from server.api.lab_state import Lab, ServerConfig
from server.api.recordings import version
from server.api.routers import commands, pages, presets, recordings, roles, status, view, ws
from server.jsonsafe import json_safe
from server.presets import PresetError
from server.runtime import CommandRejected, LoopUnavailable

__all__ = ["Lab", "ServerConfig", "create_app"]

_CALIBRATION = "server.api.routers.calibration"
_CALIBRATION_PATHS = ("/calibration", "/api/calibration", "/api/calibration/{action:path}")


def _stand_ins(app: FastAPI, what: str, paths: tuple[str, ...]) -> list[Any]:
    """Routes at ``paths`` that answer 503 (try again in a second) until
    :func:`_include_late` puts the real ones in their place."""
    message = f"{what} is starting; try again in a moment"

    async def starting() -> JSONResponse:
        return JSONResponse({"detail": message}, status_code=503, headers={"Retry-After": "1"})

    for path in paths:
        app.add_api_route(path, starting, methods=["GET", "POST", "PUT"], include_in_schema=False)
    return app.router.routes[-len(paths) :]


def _include_late(app: FastAPI, stand_ins: list[Any], router: Any) -> None:
    """On the event loop: ``router``'s routes where ``stand_ins`` stood (the first route
    that matches a request answers it, so the place matters)."""
    routes = app.router.routes
    at, end = routes.index(stand_ins[0]), len(routes)
    _declare_guard(router)
    app.include_router(router)
    new = routes[end:]
    del routes[end:]
    routes[at : at + len(stand_ins)] = new
    app.openapi_schema = None  # if /openapi.json was asked for meanwhile


def _declare_guard(router: APIRouter) -> None:
    """RequestGuard's answers, declared on the routes where it can give them (the
    state-changing ones); again for each app, which changes nothing the second time."""
    for route in router.routes:
        inner = getattr(route, "original_router", None)  # a router included in this one
        if inner is not None:
            _declare_guard(inner)
        elif isinstance(route, APIRoute) and route.methods & STATE_CHANGING:
            route.responses = {**responses(*GUARD), **route.responses}


def create_app(config: ServerConfig) -> FastAPI:
    """The lab's ASGI app; the loop process starts with the app's lifespan."""
    lab = Lab(config)

    async def finish_start() -> None:
        """After the address: what the first second does not need (the 3D view, the
        simulated rig's calibration page, the planners' modules), one after the other."""
        try:
            await asyncio.to_thread(lab.wait_scene)
            if stand_ins:
                module = await asyncio.to_thread(importlib.import_module, _CALIBRATION)
                _include_late(app, stand_ins, module.router)
            await asyncio.to_thread(importlib.import_module, "server.commands")  # the first command
        finally:
            lab.start_finished.set()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        lab.loop = asyncio.get_running_loop()
        await asyncio.to_thread(lab.start)
        if config.ready_message:  # the page, the API and STOP work; the 3D view follows
            print(config.ready_message, flush=True)
        lab.start_scene()
        tasks = [asyncio.create_task(lab.housekeeping()), asyncio.create_task(finish_start())]
        try:
            yield
        finally:
            for task in tasks:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await asyncio.to_thread(lab.stop)

    app = FastAPI(
        title="Flying Ball and Beam lab",
        version=version(),
        lifespan=lifespan,
        description="REST and WebSocket API of the lab server. SI units: m, rad, s, N m.",
    )
    app.state.lab = lab
    buckets = Buckets(config.command_rate)
    app.add_middleware(GZipMiddleware, minimum_size=1024, compresslevel=6)
    app.add_middleware(RequestGuard, allowed_hosts=lab.allowed_hosts, buckets=buckets)
    app.add_middleware(BodyLimit)  # before RequestGuard: an oversized body is a 413 first
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=lab.allowed_hosts)  # outermost

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the input, which fails on NaN: name the field only
        errors = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        field, words = models.field_error(exc.errors())
        if request.url.path == "/api/gains" and field != "body":
            field = f"gains.{field}"  # the body is the gains object itself
        body = {"detail": json_safe(errors), "field": field, "message": f"{field}: {words}"}
        return JSONResponse(with_range(body, models.field_range(exc.errors())), 422)

    @app.exception_handler(AuthError)
    async def _auth_error(request: Request, exc: AuthError) -> JSONResponse:
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(PresetError)
    async def _preset_error(request: Request, exc: PresetError) -> JSONResponse:
        return unprocessable(exc.field, exc.message, exc.bounds)

    @app.exception_handler(CommandRejected)
    async def _rejected(request: Request, exc: CommandRejected) -> JSONResponse:
        return unprocessable(exc.field, exc.message)

    @app.exception_handler(LoopUnavailable)
    async def _unavailable(request: Request, exc: LoopUnavailable) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(TimeoutError)
    async def _timeout(request: Request, exc: TimeoutError) -> JSONResponse:
        return JSONResponse({"detail": "the control loop did not answer in time"}, 503)

    # the teacher's camera calibration page; the simulated rig has no camera to calibrate
    # (its page says which command has one), so there it comes just after the address
    stand_ins = []
    if config.rig == "sim":
        stand_ins = _stand_ins(app, "the calibration page", _CALIBRATION_PATHS)
    else:
        calibration = importlib.import_module(_CALIBRATION).router
        _declare_guard(calibration)
        app.include_router(calibration)
    for concern in (status, roles, commands, presets, recordings, view, ws, pages):
        _declare_guard(concern.router)
    for concern in (status, roles, commands, presets, recordings, view, ws):
        app.include_router(concern.router)
    if pages.WEBUI.is_dir():
        app.mount("/static", pages.VersionedStatic(directory=pages.WEBUI), name="static")
    app.include_router(pages.router)
    return app
