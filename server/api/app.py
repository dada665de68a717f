"""The FastAPI app: REST and WebSocket on top of the loop process, roles and recordings.

:func:`create_app` wires the web side's state, :class:`~server.api.lab_state.Lab`, to
routes.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gzip
import hashlib
import importlib
import json
import re
import time
import tomllib
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from pydantic import TypeAdapter, ValidationError
from starlette.middleware.gzip import GZipMiddleware
from starlette.middleware.trustedhost import TrustedHostMiddleware

from server.api import models
from server.api.auth import AuthError
from server.api.deps import bearer
from server.api.errors import (
    BODY,
    COMMAND,
    GUARD,
    TEACHER,
    BodyLimit,
    responses,
    too_large,
    unprocessable,
    with_range,
)
from server.api.guard import (
    STATE_CHANGING,
    Buckets,
    RequestGuard,
    origin_allowed,
)
from server.api.lab_state import Lab, ServerConfig
from server.api.recordings import version
from server.jsonsafe import json_safe
from server.presets import CRITERIA, PresetError
from server.runtime import (
    CommandRejected,
    LoopUnavailable,
)

WEBUI = Path(__file__).resolve().parents[2] / "webui"
_WS_ADAPTER: TypeAdapter = TypeAdapter(models.WsMessage)
_WS_RATE = 20.0  # messages/s a client may send on average
_WS_BURST = 40.0
_WS_MAX_VIOLATIONS = 100  # over-limit messages before the connection is closed
_IMPORT_MAX_BYTES = 64 * 1024  # a preset file is a few kB
TELEMETRY_STALE = 1.0  # s without a batch from the loop (30 a second) before healthz fails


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
    app.include_router(router)
    new = routes[end:]
    del routes[end:]
    routes[at : at + len(stand_ins)] = new
    app.openapi_schema = None  # if /openapi.json was asked for meanwhile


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

    token_dep = Depends(bearer)
    # the teacher's camera calibration page; the simulated rig has no camera to calibrate
    # (its page says which command has one), so there it comes just after the address
    stand_ins = []
    if config.rig == "sim":
        stand_ins = _stand_ins(app, "the calibration page", _CALIBRATION_PATHS)
    else:
        app.include_router(importlib.import_module(_CALIBRATION).router)

    # -- status -----------------------------------------------------------------------
    @app.get("/healthz")
    async def healthz() -> dict[str, Any]:
        """``ok`` only while the loop runs and its telemetry is fresh (a batch within
        ``TELEMETRY_STALE`` s): a stuck reader or a frozen loop shows here."""
        running = bool(lab.runtime and lab.runtime.running)
        age = time.monotonic() - lab.runtime.last_batch if lab.runtime else None
        fresh = age is not None and age < TELEMETRY_STALE
        return {"ok": running and fresh, "loop": running, "telemetry_fresh": fresh,
                "telemetry_age": age, "batches": lab.batches}  # fmt: skip

    @app.get("/api/state")
    async def get_state() -> dict[str, Any]:
        return lab.state()

    @app.get("/api/loop")
    async def loop_timing() -> dict[str, Any]:
        """Loop timing: tick and missed-deadline counts, recent lateness (s) for benchmarks."""
        return {
            **lab.loop_counts,
            "period": lab.runtime.period if lab.runtime else None,
            "pid": lab.runtime.pid if lab.runtime else None,
            "slow_clients_dropped": lab.hub.disconnected_slow,
            "lateness": list(lab.lateness),
        }

    @app.get("/api/events")
    async def get_events() -> list[dict[str, Any]]:
        return list(lab.events)

    # -- roles ------------------------------------------------------------------------
    @app.post("/api/driver", responses=responses(409))
    async def take_lease(request: Request) -> dict[str, Any]:
        owner = request.client.host if request.client else "someone"
        token = lab.auth.acquire(f"driver at {owner}")
        lab.publish_event({"kind": "driver", "message": f"{owner} drives", "driver": owner})
        return {"token": token, "expires_in": lab.auth.lease_timeout}

    @app.delete("/api/driver", responses=responses(403))
    async def release_lease(token: str | None = token_dep) -> dict[str, Any]:
        released = lab.auth.release(token)
        if released:
            lab.driver_lost("the driver lease was released")
        return {"released": released}

    @app.put("/api/driver/idle", responses=responses(*BODY, 401, 403))
    async def set_lease_idle(body: models.LeaseIdle, token: str | None = token_dep):
        """Teacher: a lease ends after this many minutes without a command (even while
        its WebSocket stays open)."""
        lab.auth.require_teacher(token)
        lab.auth.idle_timeout = body.minutes * 60.0
        return {"ok": True, "minutes": body.minutes}

    @app.post("/api/login", responses=responses(*BODY, 401, 429, 503))
    async def login(body: models.LoginBody, request: Request) -> dict[str, Any]:
        client = request.client.host if request.client else "?"
        token = await asyncio.to_thread(lab.auth.login, body.password, client)
        return {"token": token, "expires_in": lab.auth.session_ttl}

    @app.delete("/api/login")
    async def logout(token: str | None = token_dep) -> dict[str, Any]:
        lab.auth.logout(token or "")
        return {"ok": True}

    # -- commands ---------------------------------------------------------------------
    @app.put("/api/reference", responses=responses(*COMMAND))
    async def put_reference(body: models.ReferenceCommand, token: str | None = token_dep):
        return {"ok": True, "result": await lab.command(body, token)}

    @app.put("/api/gains", responses=responses(*COMMAND))
    async def put_gains(body: models.GainValues, token: str | None = token_dep):
        cmd = models.GainsCommand(values=body)
        return {"ok": True, "result": await lab.command(cmd, token)}

    @app.post("/api/mode", responses=responses(*COMMAND))
    async def post_mode(body: models.ModeCommand, token: str | None = token_dep):
        return {"ok": True, "result": await lab.command(body, token)}

    @app.post("/api/stop", responses=responses(*BODY, 503))
    async def post_stop(body: models.StopCommand | None = None):
        return {"ok": True, "result": await lab.command(body or models.StopCommand(), None)}

    @app.post("/api/sim/reset", responses=responses(*COMMAND, 409))
    async def sim_reset(body: models.SimResetCommand, token: str | None = token_dep):
        return {"ok": True, "result": await lab.command(body, token)}

    @app.post("/api/sim/push", responses=responses(*COMMAND, 409))
    async def sim_push(body: models.SimPushCommand, token: str | None = token_dep):
        return {"ok": True, "result": await lab.command(body, token)}

    @app.put("/api/sim/sensor", responses=responses(*COMMAND))
    async def sim_sensor(body: models.SensorCommand, token: str | None = token_dep):
        return {"ok": True, "result": await lab.command(body, token)}

    # -- presets ----------------------------------------------------------------------
    @app.get("/api/presets")
    async def list_presets() -> dict[str, Any]:
        return {
            "active": lab.preset.name,
            "presets": {n: p.to_dict() for n, p in sorted(lab.store.presets.items())},
            "errors": lab.store.errors,
            "criteria_kinds": {k: {"unit": u, "compare": how} for k, (u, how) in CRITERIA.items()},
        }

    @app.get("/api/presets/{name}.toml", responses=responses(404, 422))
    async def export_preset(name: str):
        """The preset as a TOML file (what ``POST /api/presets/import`` reads back)."""
        if name not in lab.store.presets:
            return JSONResponse({"detail": f"no preset named {name!r}"}, 404)
        disposition = {"Content-Disposition": f'attachment; filename="{name}.toml"'}
        text = lab.store.get(name).to_toml()
        return Response(text, media_type="application/toml", headers=disposition)

    @app.post("/api/presets/import", responses=responses(*TEACHER, 413, 507))
    async def import_preset(
        request: Request, name: str | None = None, token: str | None = token_dep
    ):
        """Store a preset from a TOML file's text (the body); ``name`` overrides its own."""
        lab.auth.require_teacher(token)
        raw = await request.body()
        if len(raw) > _IMPORT_MAX_BYTES:
            return too_large(_IMPORT_MAX_BYTES)
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise PresetError("toml", "the file is not UTF-8 text") from None
        except tomllib.TOMLDecodeError as exc:
            raise PresetError("toml", f"not valid TOML: {exc}") from None
        except RecursionError:  # tomllib recurses per nesting level (~500 is too many)
            raise PresetError("toml", "not valid TOML: nested too deep") from None
        if name is not None:
            data["name"] = name
        if not isinstance(data.get("name"), str):
            raise PresetError("name", 'give the preset a name: name = "..." in the file or ?name=')
        return await _store_preset(data["name"], data)

    @app.get("/api/presets/{name}", responses=responses(404, 422))
    async def get_preset(name: str) -> dict[str, Any]:
        if name not in lab.store.presets:
            return JSONResponse({"detail": f"no preset named {name!r}"}, 404)
        return lab.store.get(name).to_dict()

    @app.put("/api/presets/{name}", responses=responses(*TEACHER, *BODY, 507))
    async def put_preset(
        name: str, body: dict[str, Any], restart: bool = False, token: str | None = token_dep
    ):
        """Store a preset; the active one's edit applies to the running exercise at once
        (``restart=true``: the exercise starts afresh with it)."""
        lab.auth.require_teacher(token)
        return await _store_preset(name, body, restart)

    async def _store_preset(
        name: str, data: dict[str, Any], restart: bool = True
    ) -> dict[str, Any]:
        """Validate and store a teacher's preset; it takes effect at once if it is active."""
        try:
            preset = lab.store.save(name, data)
        except OSError as exc:  # the data dir's disk is full or gone: the old file stays
            raise HTTPException(507, f"cannot save the preset: {exc}") from None
        if preset.name == lab.preset.name:
            await lab.activate(preset, restart)
        return {"ok": True, "preset": preset.to_dict()}

    @app.post("/api/presets/{name}/activate", responses=responses(*TEACHER, 404))
    async def activate_preset(name: str, token: str | None = token_dep):
        lab.auth.require_teacher(token)
        if name not in lab.store.presets:
            return JSONResponse({"detail": f"no preset named {name!r}"}, 404)
        warning = await lab.activate(lab.store.get(name))
        return {"ok": True, "active": name, "warning": warning}

    @app.get("/api/handout")
    async def handout() -> dict[str, Any]:
        return {"preset": lab.preset.name, "title": lab.preset.title,
                "html": lab.store.handout_html(lab.preset)}  # fmt: skip

    # -- recordings -------------------------------------------------------------------
    @app.get("/api/recordings")
    async def list_recordings() -> list[dict[str, Any]]:
        return lab.recorder.list()

    @app.post("/api/recordings", responses=responses(*BODY, 401, 403, 409, 507))
    async def start_recording(
        body: models.RecordingStart | None = None, token: str | None = token_dep
    ):
        lab.auth.require_command(token)
        if lab.recorder.active:
            return JSONResponse({"detail": f"recording {lab.recorder.active} is running"}, 409)
        try:
            rec_id = lab.recorder.start(body.name if body else None, lab.recording_meta())
        except OSError as exc:  # the data dir's disk is full or gone
            return JSONResponse({"detail": f"cannot start a recording: {exc}"}, 507)
        lab.publish_event({"kind": "recording", "message": f"recording {rec_id} started"})
        return {"id": rec_id}

    @app.post("/api/recordings/stop", responses=responses(401, 403, 507))
    async def stop_recording(token: str | None = token_dep):
        lab.auth.require_command(token)
        rec_id = lab.recorder.active
        try:
            lab.recorder.stop()
        except OSError as exc:  # the disk filled up: what reached it is kept
            lab.publish_event({"kind": "error", "message": f"recording stopped: {exc}"})
            return JSONResponse({"detail": f"recording {rec_id} stopped, not all saved: {exc}"},
                                507)  # fmt: skip
        if rec_id:
            lab.publish_event({"kind": "recording", "message": f"recording {rec_id} stopped"})
        return {"id": rec_id}

    def _recording_file(rec_id: str, suffix: str, media: str):
        try:
            path = lab.recorder.path(rec_id, suffix)
        except ValueError as exc:
            return unprocessable("id", str(exc).removeprefix("recording id: "))
        except KeyError:
            return JSONResponse({"detail": f"no recording {rec_id!r}"}, 404)
        return FileResponse(path, media_type=media, filename=path.name)

    @app.get("/api/recordings/{rec_id}.csv", responses=responses(404, 422))
    async def recording_csv(rec_id: str):
        return _recording_file(rec_id, ".csv", "text/csv")

    @app.get("/api/recordings/{rec_id}.json", responses=responses(404, 422))
    async def recording_json(rec_id: str):
        return _recording_file(rec_id, ".json", "application/json")

    # -- WebSocket --------------------------------------------------------------------
    @app.websocket("/ws")
    async def ws_endpoint(websocket: WebSocket) -> None:
        host = websocket.headers.get("host")
        if not origin_allowed(websocket.headers.get("origin"), host, lab.allowed_hosts):
            await websocket.close(code=1008, reason="cross-origin WebSocket refused")
            return
        await websocket.accept()
        address = websocket.client.host if websocket.client else "?"
        client = lab.hub.add(websocket, address)
        lab.hub.send(client, json.dumps({"type": "state", **lab.state()}))
        allowance, stamp, violations = _WS_BURST, time.monotonic(), 0
        try:
            while not client.closed:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    break
                now = time.monotonic()
                allowance = min(_WS_BURST, allowance + (now - stamp) * _WS_RATE)
                stamp = now
                if allowance < 1.0:
                    violations += 1
                    if violations > _WS_MAX_VIOLATIONS:
                        await websocket.close(code=1008, reason="too many messages")
                        break
                    _ws_error(lab, client, None, 429, "rate", "too many messages; slow down")
                    continue
                allowance -= 1.0
                await _ws_message(lab, client, message)
        finally:
            await lab.hub.remove(client)
            _unbind(lab, client)

    if WEBUI.is_dir():
        app.mount("/static", _VersionedStatic(directory=WEBUI), name="static")

    @app.get("/", response_class=HTMLResponse)
    async def index(request: Request):
        return _page(request, "index.html")

    @app.get("/vendor/plotly.min.js")
    async def plotly_js(request: Request):
        """plotly's bundle (4.6 MB), gzipped once (1.4 MB); versioned URLs cache a year."""
        body, gzipped = _plotly_bundle()
        headers = {"Cache-Control": _IMMUTABLE if request.query_params.get("v") else
                   "public, max-age=86400", "Vary": "Accept-Encoding"}  # fmt: skip
        if "gzip" in request.headers.get("accept-encoding", ""):
            return Response(gzipped, media_type="text/javascript",
                            headers={**headers, "Content-Encoding": "gzip"})  # fmt: skip
        return Response(body, media_type="text/javascript", headers=headers)

    for route in app.routes:  # RequestGuard's answers, declared where it can give them
        if isinstance(route, APIRoute) and route.methods & STATE_CHANGING:
            route.responses = {**responses(*GUARD), **route.responses}
    return app


_IMMUTABLE = "public, max-age=31536000, immutable"
_ASSET = re.compile(r'(src|href)="(/static/[\w.-]+|/vendor/plotly\.min\.js)"')


class _VersionedStatic(StaticFiles):
    """webui/ files; a URL with ``?v=`` (what the pages link) is cached for a year."""

    def file_response(self, full_path: Any, stat_result: Any, scope: Any, status_code: int = 200):
        response = super().file_response(full_path, stat_result, scope, status_code)
        if b"v=" in scope.get("query_string", b""):
            response.headers["Cache-Control"] = _IMMUTABLE
        return response


@functools.cache
def asset_version() -> str:
    """A hash of the page's files and the plotly version: changes when any of them does."""
    import plotly

    digest = hashlib.sha256(plotly.__version__.encode())
    for path in sorted(WEBUI.glob("*")):
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def _page(request: Request, name: str) -> Response:
    """A page with its assets' URLs versioned; revalidated on every load (ETag, 304)."""
    version = asset_version()
    etag = f'"{version}"'
    headers = {"Cache-Control": "no-cache", "ETag": etag}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    text = (WEBUI / name).read_text()
    text = _ASSET.sub(lambda m: f'{m.group(1)}="{m.group(2)}?v={version}"', text)
    return HTMLResponse(text, headers=headers)


@functools.cache
def _plotly_bundle() -> tuple[bytes, bytes]:
    import plotly

    body = (Path(plotly.__file__).parent / "package_data" / "plotly.min.js").read_bytes()
    return body, gzip.compress(body, compresslevel=9, mtime=0)


def _ws_error(
    lab: Lab, client: Any, msg_id: Any, status: int, field: str, message: str,
    bounds: tuple[float, float, str] | None = None,
) -> None:  # fmt: skip
    body = {"type": "error", "id": msg_id, "status": status, "field": field, "message": message}
    lab.hub.send(client, json.dumps(with_range(body, bounds)))


def _unbind(lab: Lab, client: Any) -> None:
    """A closed WebSocket that held the lease releases it (if no other socket holds it)."""
    lease = lab.auth.lease
    if lease is None or client.token != lease.token:
        return
    lease.ws_bound -= 1
    if lease.ws_bound <= 0:
        lab.auth.lease = None
        lab.driver_lost("the driver disconnected")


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
            if lab.auth.is_driver(msg.token) and lab.auth.lease is not None:
                lab.auth.lease.ws_bound += 1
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
