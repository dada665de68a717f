"""The FastAPI app: REST and WebSocket on top of the loop process, roles and recordings.

:class:`Lab` is the web side's state (auth, clients, recordings, presets, the latest
snapshot); :func:`create_app` wires it to routes. The loop's batches arrive on a
reader thread, which feeds the 3D view and hands them to the event loop; there they
are recorded, serialised once and queued for every WebSocket client.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gzip
import hashlib
import importlib
import json
import math
import os
import re
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from pydantic import TypeAdapter, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.middleware.gzip import GZipMiddleware
from starlette.middleware.trustedhost import TrustedHostMiddleware

from server.api import models
from server.api.auth import Auth, AuthError, load_password_hash
from server.api.errors import BODY, COMMAND, GUARD, TEACHER, BodyLimit, responses, too_large
from server.api.guard import (
    COMMAND_RATE,
    STATE_CHANGING,
    Buckets,
    RequestGuard,
    default_allowed_hosts,
    origin_allowed,
)
from server.api.hub import Hub
from server.api.preset_store import PresetStore
from server.api.recordings import Recorder, version
from server.control.gains import LABELS as GAIN_LABELS
from server.control.turn_plan import PlanNotFound
from server.jsonsafe import json_safe
from server.limits import SENSOR_COMMAND, page_limits
from server.presets import CRITERIA, Preset, PresetError
from server.runtime import (
    CommandRejected,
    LoopProcess,
    LoopRuntime,
    LoopUnavailable,
    make_lab_core,
)
from server.telemetry import ball_position
from sim.params import Params

WEBUI = Path(__file__).resolve().parents[2] / "webui"
DEFAULT_PRESET = "thesis-pid"
_WS_ADAPTER: TypeAdapter = TypeAdapter(models.WsMessage)
_WS_RATE = 20.0  # messages/s a client may send on average
_WS_BURST = 40.0
_WS_MAX_VIOLATIONS = 100  # over-limit messages before the connection is closed
_IMPORT_MAX_BYTES = 64 * 1024  # a preset file is a few kB
ALLOWED_HOSTS_ENV = "FLYINGBALL_ALLOWED_HOSTS"  # more host names, comma-separated ("*": any)
_PLANNERS = 2  # commands planned at once (worker threads); the rest wait their turn
TELEMETRY_STALE = 1.0  # s without a batch from the loop (30 a second) before healthz fails


@dataclass
class ServerConfig:
    data_dir: Path
    rig: str = "sim"
    rig_config: str | None = None  # with rig "emulated": the rig config it tries
    preset: str | None = None  # name; None: the first shipped preset
    viser_host: str = "0.0.0.0"
    viser_port: int | None = 8080  # None: no 3D view; 0: any free port
    seed: int = 0
    rate_hz: float = 200.0
    lease_timeout: float = 60.0
    lease_idle: float = 600.0  # s without a command before any lease ends (teacher-set)
    revoke_cooldown: float = 60.0  # s before a driver the teacher revoked may drive again
    recording_max_s: float = 900.0  # s a recording may run before it is stopped
    presets_dir: Path | None = None  # default: lab_exercises/
    core_factory: Callable[[dict[str, Any]], Callable[[], Any]] | None = None  # tests
    ready_message: str = ""  # printed once the loop runs
    loop_process: LoopProcess | None = None  # spawned ahead by serve (default: at start)
    #: host names requests may use (Host, Origin); None: localhost, this machine's names
    #: and addresses, and FLYINGBALL_ALLOWED_HOSTS
    allowed_hosts: list[str] | None = None
    command_rate: float = COMMAND_RATE  # state-changing requests/s per client address


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    return header[7:].strip() or None if header.lower().startswith("bearer ") else None


class Lab:
    """Everything the web side holds; methods run on the event loop unless noted."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        config.data_dir.mkdir(parents=True, exist_ok=True)
        self.auth = Auth(
            load_password_hash(config.data_dir),
            lease_timeout=config.lease_timeout,
            idle_timeout=config.lease_idle,
            revoke_cooldown=config.revoke_cooldown,
        )
        self.hub = Hub()
        self.recorder = Recorder(config.data_dir)
        self.store = PresetStore(config.data_dir, config.presets_dir)
        if not self.store.presets:
            raise ValueError(f"no usable preset: {'; '.join(self.store.errors) or 'none found'}")
        name = config.preset or (
            DEFAULT_PRESET
            if DEFAULT_PRESET in self.store.presets
            else sorted(self.store.presets)[0]
        )
        if name not in self.store.presets:
            names = ", ".join(sorted(self.store.presets))
            raise ValueError(f"preset: no preset named {name!r}; available: {names}")
        self.preset: Preset = self.store.presets[name]
        if config.rig != "sim":  # a rig config's [model] is read now: a bad one fails here
            _ = self.params
        self.latest: dict[str, Any] = {}
        self.events: deque[dict[str, Any]] = deque(maxlen=50)
        self.scene: Any = None
        self.scene_note = ""  # what the page shows instead of the 3D view, if anything
        self._scene_start: threading.Thread | None = None
        self.start_finished = threading.Event()  # what follows the address is done too
        self.runtime: LoopRuntime | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.batches = 0
        self.lateness: deque[float] = deque(maxlen=12000)  # s, the loop's last 60 s at 200 Hz
        self.loop_counts = {"ticks": 0, "missed": 0, "dropped_batches": 0}
        self.program_run: tuple[str, float] | None = None  # recording id, loop time it ends
        extra = [h.strip() for h in os.environ.get(ALLOWED_HOSTS_ENV, "").split(",") if h.strip()]
        self.allowed_hosts = (
            config.allowed_hosts
            if config.allowed_hosts is not None
            else default_allowed_hosts(extra)
        )
        self._planning = asyncio.Semaphore(_PLANNERS)  # a throw flood cannot take every worker

    @functools.cached_property
    def params(self) -> Params:
        """The planners' model parameters, as the loop's (read when first needed)."""
        from server.rigs import rig_params

        return rig_params(self.config.rig, self.config.rig_config)

    def _prepare(
        self, command: dict[str, Any], progress: Callable[[int, int, str], None] | None = None
    ) -> dict[str, Any]:
        """Worker thread: :func:`server.commands.prepare` (plan a throw, a preset's plans); the
        lab's planners are imported here when first needed, not at start nor on the event
        loop. A command it refuses is a ``PresetError`` naming the field (a 422)."""
        from server.commands import CommandError, prepare

        try:
            return prepare(command, self.params, progress)
        except CommandError as exc:
            raise PresetError(exc.field, exc.message) from None

    # -- start / stop ---------------------------------------------------------------------
    def start(self) -> None:
        """Start the loop process and wait until it runs (blocking; call from a thread)."""
        cfg = self.config
        preset = self.preset.to_dict()
        revolve = None
        if "revolve" in self.preset.modes:  # only then the planners: the start stays light
            from server.commands import warm_revolve

            # a revolve preset's plans, here rather than within the loop process's timeout
            revolve = warm_revolve(self.preset, self.params)
        if isinstance(revolve, PlanNotFound):
            self.publish_event({"kind": "error", "message": f"{revolve}: the revolve is disabled"})
        factory = (
            cfg.core_factory(preset)
            if cfg.core_factory
            else functools.partial(
                make_lab_core,
                preset,
                cfg.rig,
                cfg.seed,
                cfg.rate_hz,
                revolve=revolve,
                rig_config=cfg.rig_config,
            )
        )
        self.runtime = LoopRuntime(factory, self._on_batch, process=cfg.loop_process)
        self.runtime.start()

    def start_scene(self) -> None:
        """Start the 3D view in a thread (about 0.5 s of imports) once the lab answers; the
        page says it is starting until it runs, and why if it fails."""
        if self.config.viser_port is None:
            return
        self.scene_note = "the 3D view is starting"
        self._scene_start = threading.Thread(target=self._open_scene, name="scene-start")
        self._scene_start.start()

    def _open_scene(self) -> None:
        from server.scene_process import SceneProcess

        cfg = self.config
        try:  # its own process: its viewers cost the web side (and STOP) nothing
            self.scene = SceneProcess(
                cfg.viser_host, cfg.viser_port, params=self.params, recordings=self.recorder.folder
            )
            self.scene_note = ""
        except Exception as exc:  # the lab works without it: say why on the page
            self.scene_note = f"the 3D view could not start: {exc}"
            if self.loop is not None:
                event = {"kind": "error", "message": self.scene_note}
                self.loop.call_soon_threadsafe(self.publish_event, event)

    def wait_scene(self, timeout: float = 30.0) -> None:
        """Wait until the 3D view started by :meth:`start_scene` runs or failed."""
        if self._scene_start is not None:
            self._scene_start.join(timeout)

    def stop(self) -> None:
        if self.runtime is not None:
            self.runtime.stop()
        self.recorder.stop()
        self.wait_scene()  # a 3D view still starting is closed once it runs
        if self.scene is not None:
            self.scene.close()

    # -- batches from the loop --------------------------------------------------------------
    def _on_batch(self, batch: dict[str, Any]) -> None:
        """Reader thread: update the 3D view, then pass the batch to the event loop."""
        samples = batch["samples"]
        if self.scene is not None:
            for event in batch["events"]:
                if event.get("kind") == "plan":
                    self.scene.show_plan(event.get("points"))
                elif event.get("kind") == "mode" and batch["status"].get("mode") != "throw":
                    self.scene.show_plan(None)
            if samples:
                trail = [ball_position(s) for s in samples]
                self.scene.update(samples[-1], trail)
        if self.loop is not None:
            with contextlib.suppress(RuntimeError):  # the event loop closed: shutting down
                self.loop.call_soon_threadsafe(self._dispatch, batch)

    def _dispatch(self, batch: dict[str, Any]) -> None:
        self.batches += 1
        self.lateness.extend(batch["lateness"])
        if "ticks" in batch:
            self.loop_counts["ticks"] = batch["ticks"]
            self.loop_counts["missed"] = batch["missed"]
        self.loop_counts["dropped_batches"] += batch["dropped"]
        samples = batch["samples"]
        if samples:
            self.latest = samples[-1]
            try:
                self.recorder.write(samples)
            except OSError as exc:  # disk full or gone: stop recording, tell everyone
                with contextlib.suppress(OSError):  # closing it may fail the same way
                    self.recorder.stop()
                self.publish_event({"kind": "error", "message": f"recording stopped: {exc}"})
            if self.recorder.active and self.recorder.length() >= self.config.recording_max_s:
                self._stop_long_recording()
            clean = json_safe(samples)
            self.hub.broadcast(
                json.dumps({"type": "telemetry", "wall": batch.get("wall"), "samples": clean})
            )
        self.recorder.note_events(batch["events"])
        for event in batch["events"]:
            self.publish_event(event)
        if self.program_run is not None:
            if any(e.get("kind") == "program" for e in batch["events"]):
                self.end_program_run("the program was stopped by a command")
            elif samples and samples[-1]["t"] >= self.program_run[1]:
                self.end_program_run("the program finished")

    def _stop_long_recording(self) -> None:
        """A recording that reached the length limit is stopped (a forgotten one would
        fill the disk)."""
        rec_id, limit = self.recorder.active, self.config.recording_max_s
        if self.program_run is not None and self.program_run[0] == rec_id:
            self.program_run = None
        try:
            self.recorder.stop()
        except OSError as exc:
            self.publish_event({"kind": "error", "message": f"recording stopped: {exc}"})
            return
        message = f"recording {rec_id} stopped: it reached the length limit of {limit:g} s"
        self.publish_event({"kind": "recording", "message": message})

    # -- the exercise's program as a graded run -------------------------------------------
    def recording_meta(self) -> dict[str, Any]:
        """What a recording's sidecar records about the run's set-up."""
        return {
            "preset_name": self.preset.name,
            "preset": self.preset.to_dict(),
            "gains": (self.runtime.status.get("gains") if self.runtime else None),
            "params": self.params.to_dict(),  # the rig's model (its config's [model])
            "rig": self.config.rig,
            "rig_config": self.config.rig_config,
            "rate_hz": self.config.rate_hz,
        }

    def start_program_run(self) -> None:
        """Record the active exercise's reference program; it is graded when it ends."""
        if not self.preset.program or self.recorder.active:
            return
        try:
            rec_id = self.recorder.start("program", self.recording_meta())
        except OSError as exc:
            self.publish_event({"kind": "error", "message": f"cannot record the program: {exc}"})
            return
        self.program_run = (rec_id, float(self.latest.get("t", 0.0)) + self.preset.length)
        message = f"recording {rec_id} started: the exercise's program, {self.preset.length:g} s"
        self.publish_event({"kind": "recording", "message": message})

    def end_program_run(self, why: str) -> None:
        """Stop the program's recording (if it still runs): its summary is computed."""
        run, self.program_run = self.program_run, None
        if run is None or self.recorder.active != run[0]:
            return
        try:
            self.recorder.stop()
        except OSError as exc:
            self.publish_event({"kind": "error", "message": f"recording stopped: {exc}"})
            return
        self.publish_event({"kind": "recording", "message": f"recording {run[0]} stopped: {why}"})

    def publish_event(self, event: dict[str, Any]) -> None:
        event = json_safe({"t": (self.runtime.status.get("t") if self.runtime else 0.0), **event})
        self.events.append(event)
        self.hub.broadcast(json.dumps({"type": "event", **event}))

    # -- state ----------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """What every page shows, as strict JSON (REST, and the WebSocket at 2 Hz)."""
        status = dict(self.runtime.status) if self.runtime else {}
        state = {
            **status,
            "rig_config": self.config.rig_config,
            "loop_running": bool(self.runtime and self.runtime.running),
            "loop_failure": self.runtime.failure if self.runtime else "",
            "sample": self.latest,
            "driver": self.auth.driver_info(),
            "driver_idle_minutes": self.auth.idle_timeout / 60.0,
            "recording_max_s": self.config.recording_max_s,
            "preset": self.preset.name,
            "preset_title": self.preset.title,
            "preset_goal": self.preset.description,
            "limits": {
                **page_limits(),
                "d_min": self.preset.d_min,
                "d_max": self.preset.d_max,
                "modes": list(self.preset.modes),
                "gains": {
                    k: {**v, "label": GAIN_LABELS.get(k, k)}
                    for k, v in self.preset.to_dict()["gains"].items()
                },
            },
            "recording": self.recorder.active,
            "teacher_enabled": self.auth.teacher_enabled,
            "viser_port": self.scene.port if self.scene is not None else None,
            "viser_note": self.scene_note,
            "preset_errors": self.store.errors,
            "clients": len(self.hub.clients),
            "version": version(),
        }
        return json_safe(state)

    # -- commands -------------------------------------------------------------------------
    def validate(self, cmd: Any, role: str) -> dict[str, Any]:
        """Check a parsed command against the active preset; the dict for the loop."""
        p = self.preset
        if isinstance(cmd, models.GainsCommand):
            teacher = role == "teacher"  # the teacher may change locked gains
            return {
                "type": "gains",
                "values": p.check_gains(cmd.values, teacher),
                "teacher": teacher,
            }
        if isinstance(cmd, models.ReferenceCommand):
            return {"type": "reference", "d": p.check_reference(cmd.d)}
        if isinstance(cmd, models.ModeCommand):
            out: dict[str, Any] = {"type": "mode", "mode": p.check_mode(cmd.mode)}
            for key in ("release", "target"):
                value = getattr(cmd, key)
                if value is not None:
                    try:
                        out[key] = p.check_reference(value)
                    except PresetError as exc:
                        raise PresetError(key, exc.message, exc.bounds) from None
            return out
        if isinstance(cmd, models.SensorCommand):  # the model checked each one's range
            out = {"type": "sensor"}
            out.update({k: getattr(cmd, k) for k in SENSOR_COMMAND if getattr(cmd, k) is not None})
            if len(out) == 1:
                raise PresetError("sensor", f"give at least one of {', '.join(SENSOR_COMMAND)}")
            return out
        if isinstance(cmd, models.SimResetCommand | models.SimPushCommand) and (
            self.config.rig != "sim"
        ):
            raise AuthError(409, f"{cmd.type} works only on the simulated rig")
        return cmd.model_dump()

    def emergency_stop(self, reason: str) -> dict[str, Any]:
        """STOP on its own path (anyone, any time): written to shared memory, which the
        loop reads every tick; no thread pool, lock, planner or reply is waited for."""
        if self.runtime is None:
            raise LoopUnavailable("the control loop is not running")
        request = self.runtime.request_stop(reason)
        self.runtime.status = {**self.runtime.status, "mode": "stop"}  # as the next batch will
        return {"ok": True, "mode": "stop", "stop_request": request}

    async def command(self, cmd: Any, token: str | None) -> Any:
        """Authorise, validate and send one command; returns the loop's reply."""
        if isinstance(cmd, models.StopCommand):
            return self.emergency_stop(cmd.reason)
        role = self.auth.require_command(token)
        loop_cmd = self.validate(cmd, role)
        if self.runtime is None:
            raise LoopUnavailable("the control loop is not running")
        # heavy work (planning a throw) here, in a worker thread, never in the loop
        async with self._planning:
            loop_cmd = await run_in_threadpool(self._prepare, loop_cmd)
        result = await asyncio.wait_for(asyncio.wrap_future(self.runtime.submit(loop_cmd)), 2.0)
        if isinstance(result, dict) and isinstance(result.get("mode"), str):
            # the loop switched at once; its next batch says so too late for driver_lost
            self.runtime.status = {**self.runtime.status, "mode": result["mode"]}
        return json_safe(result)

    def _planning_progress(self, done: int, total: int, message: str) -> None:
        """From the planning thread: tell every page how far the revolve's planning is."""
        event = {"kind": "planning", "message": f"{message} ({done}/{total})",
                 "done": done, "total": total}  # fmt: skip
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.publish_event, event)

    async def activate(self, preset: Preset, restart: bool = True) -> str:
        """Make ``preset`` the exercise; ``restart=False`` (the active one, edited) keeps the
        run going with the new gains and limits instead of starting it afresh. Returns a
        warning for the teacher ("" if none): a revolve with no plan is disabled, and why."""
        assert self.runtime is not None
        cmd = await run_in_threadpool(
            self._prepare, {"type": "preset", "preset": preset.to_dict(), "restart": restart},
            self._planning_progress,
        )  # fmt: skip
        fut = self.runtime.submit(cmd)
        if restart:
            self.end_program_run("the exercise changed")
        await asyncio.wait_for(asyncio.wrap_future(fut), 5.0)
        self.preset = preset
        what = "activated" if restart else "updated by the teacher (the run goes on)"
        self.publish_event({"kind": "preset", "message": f"exercise {preset.title} {what}"})
        if restart:
            self.start_program_run()
        revolve = cmd.get("revolve")
        return f"{revolve}: the revolve is disabled" if isinstance(revolve, PlanNotFound) else ""

    # -- driver ---------------------------------------------------------------------------
    def driver_lost(self, why: str) -> None:
        """Announce that the lease ended; a throw or revolve in progress is stopped."""
        self.publish_event({"kind": "driver", "message": why, "driver": None})
        mode = self.runtime.status.get("mode") if self.runtime else None
        if self.runtime is not None and self.runtime.running and mode in ("throw", "revolve"):
            self.emergency_stop(f"{why} during {mode}")

    async def housekeeping(self) -> None:
        """Lease expiry (1 Hz check), the loop reader kept alive, and a state message to
        every client at 2 Hz."""
        while True:
            await asyncio.sleep(0.5)
            if self.runtime is not None and self.runtime.ensure_reader():
                self.publish_event({"kind": "error", "message": "the loop reader was restarted"})
            if self.auth.expire() is not None:
                self.driver_lost("the driver lease expired (inactivity)")
            self.hub.broadcast(json.dumps({"type": "state", **self.state()}))


def _unprocessable(
    field: str, message: str, bounds: tuple[float, float, str] | None = None
) -> JSONResponse:
    body: dict[str, Any] = {
        "detail": [{"loc": ["body", field], "msg": message, "type": "value_error"}],
        "field": field,
        "message": f"{field}: {message}",
    }
    return JSONResponse(_with_range(body, bounds), status_code=422)


def _with_range(body: dict[str, Any], bounds: tuple[float, float, str] | None) -> dict[str, Any]:
    """A 422 body (or WebSocket error) with the allowed range, which the page shows in its
    own units (mm, deg)."""
    if bounds is not None and math.isfinite(bounds[0]) and math.isfinite(bounds[1]):
        body["range"] = {"min": bounds[0], "max": bounds[1], "unit": bounds[2]}
    return body


_CALIBRATION = "server.api.calibration"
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
        return JSONResponse(_with_range(body, models.field_range(exc.errors())), 422)

    @app.exception_handler(AuthError)
    async def _auth_error(request: Request, exc: AuthError) -> JSONResponse:
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(PresetError)
    async def _preset_error(request: Request, exc: PresetError) -> JSONResponse:
        return _unprocessable(exc.field, exc.message, exc.bounds)

    @app.exception_handler(CommandRejected)
    async def _rejected(request: Request, exc: CommandRejected) -> JSONResponse:
        return _unprocessable(exc.field, exc.message)

    @app.exception_handler(LoopUnavailable)
    async def _unavailable(request: Request, exc: LoopUnavailable) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(TimeoutError)
    async def _timeout(request: Request, exc: TimeoutError) -> JSONResponse:
        return JSONResponse({"detail": "the control loop did not answer in time"}, 503)

    token_dep = Depends(_bearer)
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
            return _unprocessable("id", str(exc).removeprefix("recording id: "))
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
    lab.hub.send(client, json.dumps(_with_range(body, bounds)))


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
