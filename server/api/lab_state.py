"""The web side's state: :class:`ServerConfig` and :class:`Lab` (auth, clients,
recordings, presets, the latest snapshot, the loop process and commands to it).

The loop's batches arrive on a reader thread, which feeds the 3D view and hands them to
the event loop; there they are recorded, serialised once and queued for every WebSocket
client. The routers reach the one ``Lab`` through :mod:`server.api.deps`.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import os
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from starlette.concurrency import run_in_threadpool

from server.api import models
from server.api.auth import Auth, AuthError, load_password_hash
from server.api.guard import COMMAND_RATE, default_allowed_hosts
from server.api.hub import Hub
from server.api.preset_store import PresetStore
from server.api.recordings import Recorder, version
from server.control.gains import LABELS as GAIN_LABELS
from server.control.turn_plan import PlanNotFound
from server.jsonsafe import json_safe
from server.limits import SENSOR_COMMAND, page_limits
from server.presets import Preset, PresetError
from server.runtime import LoopProcess, LoopRuntime, LoopUnavailable, make_lab_core
from server.telemetry import ball_position
from sim.params import Params

DEFAULT_PRESET = "thesis-pid"
ALLOWED_HOSTS_ENV = "FLYINGBALL_ALLOWED_HOSTS"  # more host names, comma-separated ("*": any)
_PLANNERS = 2  # commands planned at once (worker threads); the rest wait their turn


@dataclass
class ServerConfig:
    """How the lab server runs (the CLI's options): data folder, rig, 3D view, limits."""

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

    def __post_init__(self) -> None:
        # the emulated rig restarts from what its calibration pages saved, as a real rig
        # from its config (an explicit --config wins, and then is where they save)
        if self.rig == "emulated" and self.rig_config is None and self.saved_config().is_file():
            self.rig_config = str(self.saved_config())

    def saved_config(self) -> Path:
        """Where the calibration pages save: the real rig's config, the emulated rig's
        (``rig_config``, else the data folder's ``emulated-rig.toml``)."""
        if self.rig.endswith(".toml"):
            return Path(self.rig)
        return Path(self.rig_config or self.data_dir / f"{self.rig}-rig.toml")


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
        #: how far the exercise's planning for a preset or a new b2 is, while it runs
        #: (``done``, ``total``, ``message``; None when none runs): every page's state
        self.planning: dict[str, Any] | None = None
        self._scene_start: threading.Thread | None = None
        self.start_finished = threading.Event()  # what follows the address is done too
        self.runtime: LoopRuntime | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.batches = 0
        self.lateness: deque[float] = deque(maxlen=12000)  # s, the loop's last 60 s at 200 Hz
        self.loop_counts = {"ticks": 0, "missed": 0, "dropped_batches": 0}
        #: a recording that ends by itself: id, loop time it ends, what it records
        #: ("program": the exercise's graded program, "drop": the open-loop drop)
        self.timed_run: tuple[str, float, str] | None = None
        extra = [h.strip() for h in os.environ.get(ALLOWED_HOSTS_ENV, "").split(",") if h.strip()]
        self.allowed_hosts = (
            config.allowed_hosts
            if config.allowed_hosts is not None
            else default_allowed_hosts(extra)
        )
        self._planning = asyncio.Semaphore(_PLANNERS)  # a throw flood cannot take every worker
        #: the calibration page's last b2 fit: the measurement's ``number`` with the
        #: figures, or ``fitting`` while a worker thread fits it (once per measurement)
        self.ball_friction: dict[str, Any] | None = None

    @functools.cached_property
    def params(self) -> Params:
        """The planners' model parameters, as the loop's (read when first needed)."""
        from server.rigs import rig_params

        return rig_params(self.config.rig, self.config.rig_config)

    def _prepare(
        self,
        command: dict[str, Any],
        progress: Callable[[int, int, str], None] | None = None,
        params: Params | None = None,
    ) -> dict[str, Any]:
        """Worker thread: :func:`server.commands.prepare` (plan a throw, a preset's plans,
        design a request's controllers) for the lab's model, or ``params`` (a new ball
        friction's); the lab's planners are imported here when first needed, not at start
        nor on the event loop. A command it refuses is a ``PresetError`` naming the field
        (a 422)."""
        from server.commands import CommandError, LoopView, prepare

        status = self.runtime.status if self.runtime is not None else {}
        loop = LoopView(self.preset.pipeline, status.get("gains") or {}, 1 / self.config.rate_hz)
        try:
            return prepare(command, params or self.params, progress, loop=loop)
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
        run = self.timed_run
        if run is not None:
            if run[2] == "program" and any(e.get("kind") == "program" for e in batch["events"]):
                self.end_timed_run("the program was stopped by a command", keep=False)
            elif samples and samples[-1]["t"] >= run[1]:
                self.end_timed_run(f"the {run[2]} finished")

    def _stop_long_recording(self) -> None:
        """A recording that reached the length limit is stopped (a forgotten one would
        fill the disk)."""
        rec_id, limit = self.recorder.active, self.config.recording_max_s
        if self.timed_run is not None and self.timed_run[0] == rec_id:
            self.timed_run = None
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
        if self.preset.program:
            self.start_timed_run("program", self.preset.length, "the exercise's program")

    def start_timed_run(self, name: str, seconds: float, what: str) -> str | None:
        """Record the next ``seconds`` as recording ``name`` (its id; None when another
        recording runs, which then records it, or the disk refuses)."""
        if self.recorder.active:
            return None
        try:
            rec_id = self.recorder.start(name, self.recording_meta())
        except OSError as exc:
            self.publish_event({"kind": "error", "message": f"cannot record the {name}: {exc}"})
            return None
        self.timed_run = (rec_id, float(self.latest.get("t", 0.0)) + seconds, name)
        message = f"recording {rec_id} started: {what}, {seconds:g} s"
        self.publish_event({"kind": "recording", "message": message})
        return rec_id

    def end_timed_run(self, why: str, keep: bool = True) -> None:
        """Stop the timed recording (if it still runs): its summary is computed. A run
        cut short (``keep=False``: a command took over, the exercise changed) is deleted,
        so activations and take-overs leave no half-run, failing grades in everyone's
        list; the event log says so."""
        run, self.timed_run = self.timed_run, None
        if run is None or self.recorder.active != run[0]:
            return
        if not keep:
            self.recorder.discard()
            message = f"the {run[2]}'s recording {run[0]} was not kept: {why}"
            self.publish_event({"kind": "recording", "message": message})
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
            "planning": self.planning,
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
            if cmd.end is not None:
                out["end"] = cmd.end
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
        """From the planning thread: tell every page how far the revolve's planning is
        (an event, and :attr:`planning` in the state)."""
        event = {"kind": "planning", "message": f"{message} ({done}/{total})",
                 "done": done, "total": total}  # fmt: skip
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._planned_so_far, event, message)

    def _planned_so_far(self, event: dict[str, Any], message: str) -> None:
        if self.planning is not None:  # not one that has ended meanwhile
            self.planning = {"done": event["done"], "total": event["total"], "message": message}
        self.publish_event(event)

    async def plan_preset(self, command: dict[str, Any], params: Params | None = None) -> dict:
        """:meth:`_prepare` of a preset command (for the lab's model, or ``params``) in a
        worker thread, every page's state showing how far it is (:attr:`planning`)."""
        self.planning = {"done": 0, "total": 0, "message": "planning the exercise"}
        try:
            return await run_in_threadpool(self._prepare, command, self._planning_progress, params)
        finally:
            self.planning = None

    async def activate(self, preset: Preset, restart: bool = True) -> str:
        """Make ``preset`` the exercise; ``restart=False`` (the active one, edited) keeps the
        run going with the new gains and limits instead of starting it afresh. Returns a
        warning for the teacher ("" if none): a revolve with no plan is disabled, and why."""
        assert self.runtime is not None
        command = {"type": "preset", "preset": preset.to_dict(), "restart": restart}
        cmd = await self.plan_preset(command)
        fut = self.runtime.submit(cmd)
        if restart:
            self.end_timed_run("the exercise changed", keep=False)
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
        self._stop_manoeuvre(why)

    def driver_detached(self) -> None:
        """The driver's page lost its connection: the lease waits for it to reconnect, but
        a throw or revolve under way stops now (no one would see it through)."""
        grace = self.auth.reconnect_grace
        self.publish_event({"kind": "driver", "message": f"the driver disconnected: the lease "
                            f"waits {grace:g} s for the page to reconnect"})  # fmt: skip
        self._stop_manoeuvre("the driver disconnected")

    def _stop_manoeuvre(self, why: str) -> None:
        mode = self.runtime.status.get("mode") if self.runtime else None
        if self.runtime is not None and self.runtime.running and mode in ("throw", "revolve"):
            self.emergency_stop(f"{why} during {mode}")

    async def housekeeping(self) -> None:
        """Lease expiry, the loop reader kept alive, and a state message to every client,
        at 2 Hz. A failing round is reported once and the next one runs: every page's
        state (and the lease's expiry) must not end with one bad value."""
        failing = ""
        while True:
            await asyncio.sleep(0.5)
            try:
                self._housekeep()
                failing = ""
            except Exception as exc:  # reported on every page, then retried
                why = f"{type(exc).__name__}: {exc}"
                if why != failing:
                    self.publish_event(
                        {"kind": "error", "message": f"the state update failed: {why}"}
                    )
                failing = why

    def _housekeep(self) -> None:
        if self.runtime is not None and self.runtime.ensure_reader():
            self.publish_event({"kind": "error", "message": "the loop reader was restarted"})
        if (lease := self.auth.expire()) is not None:
            gone = "its page did not reconnect" if lease.detached is not None else "inactivity"
            self.driver_lost(f"the driver lease expired ({gone})")
        self.hub.broadcast(json.dumps({"type": "state", **self.state()}))
