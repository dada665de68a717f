"""The control loop in its own process, and the web side's handle on it.

A busy Python thread beside the loop costs milliseconds of jitter through the GIL
(NOTES.md), so the loop runs in a child process that owns the ``LabCore``. The web
process talks to it through two queues: validated commands go in (each with an id, the
reply echoes it); batches come out about every 33 ms with the samples since the last
batch, the core's status, its new events and the loop's tick timing. The loop never
blocks on the web side: it polls for commands without waiting and drops a batch if the
outgoing queue is full (the count travels in the next batch).

STOP has its own path: a counter in shared memory that the web side increments (no
queue, no lock, no answer awaited) and the loop reads every tick; a new value stops the
rig on that tick. The counter of the last request the loop applied comes back the same
way, so a client can see that its STOP arrived without waiting for a reply.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import gc
import importlib
import itertools
import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

BATCH_PERIOD = 1.0 / 30.0  # s between batches sent to the web side
_OUT_QUEUE_LEN = 120  # batches (4 s) before the loop starts dropping
_STOP_REASON_BYTES = 200  # as StopCommand.reason's max_length
log = logging.getLogger(__name__)


class StopLine:
    """The STOP path in shared memory: requests in, acknowledgements out.

    ``requested`` is incremented by the web process (``request``); the loop process
    calls :meth:`poll` every tick and, for a new value, stops the core and stores the
    value in ``applied``. Aligned 64-bit words need no lock to be read whole; two web
    threads incrementing at once may merge their requests into one, which still stops.
    """

    def __init__(self, ctx: Any) -> None:
        self._requested = ctx.RawValue(ctypes.c_uint64, 0)
        self._applied = ctx.RawValue(ctypes.c_uint64, 0)
        self._reason = ctx.RawArray(ctypes.c_char, _STOP_REASON_BYTES + 1)

    def request(self, reason: str) -> int:
        """Ask the loop to stop (returns at once); the request's number."""
        self._reason.value = reason.encode("utf-8", "replace")[:_STOP_REASON_BYTES]
        self._requested.value += 1
        return self._requested.value

    @property
    def applied(self) -> int:
        """The number of the last request the loop has applied."""
        return self._applied.value

    def poll(self, core: Any) -> None:
        """Loop process, every tick: apply a new request (the motor off if that fails)."""
        wanted = self._requested.value
        if wanted == self._applied.value:
            return
        reason = self._reason.value.decode("utf-8", "replace") or "stop requested"
        try:
            core.apply({"type": "stop", "reason": reason})
        except Exception:  # never leave a STOP unapplied: the motor's safe state instead
            core.safe_stop(reason)
        self._applied.value = wanted


class CommandRejected(Exception):
    """The loop refused a command; names the field like ``server.commands.CommandError``."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class LoopUnavailable(RuntimeError):
    """The loop process is not running or did not answer in time."""


#: the modules :func:`make_lab_core` imports: a :class:`LoopProcess` spawned ahead of its
#: factory preloads them
LAB_CORE_MODULES = ("server.lab", "server.presets")


def make_lab_core(
    preset: dict[str, Any],
    rig: str,
    seed: int,
    rate_hz: float,
    revolve: Any = None,
    rig_config: str | None = None,
) -> Any:
    """Build the lab's ``LabCore`` inside the loop process (a picklable factory);
    ``revolve``: the preset's revolve trackers, planned by the web side; ``rig_config``:
    the rig config the emulated rig tries."""
    from server.lab import LabCore
    from server.presets import Preset
    from server.rigs import make_rig, rig_params, rig_torque_check

    params = rig_params(rig, rig_config)  # a real rig's controllers use its identified I1, b1
    torque = rig_torque_check(rig, rig_config)  # its torque constant, when checked
    config = Preset.from_dict(preset)
    # on the wall clock the physics needs 0.1 ms of a 5 ms tick: no numba compiler
    lab_rig = make_rig(rig, config, params, seed, compiled=False, config=rig_config)
    try:
        return LabCore(
            config, rig=lab_rig, seed=seed, rate_hz=rate_hz, params=params, revolve=revolve,
            torque=torque,
        )  # fmt: skip
    except BaseException:
        lab_rig.close()  # a real rig's motor and camera
        raise


def _realtime_priority() -> None:
    """Ask for SCHED_FIFO (works as root or with CAP_SYS_NICE; harmless otherwise)."""
    with contextlib.suppress(AttributeError, OSError, PermissionError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))


def _await_factory(commands: mp.Queue, stop: Any, parent: int) -> tuple[Any, float] | None:
    """Loop process: the (factory, batch period) :meth:`LoopRuntime.start` sends; None if
    the server stops or dies first."""
    while not stop.is_set() and os.getppid() == parent:
        try:
            return commands.get(timeout=0.2)
        except queue.Empty:
            continue
    return None


def _loop_main(
    preload: tuple[str, ...],
    commands: mp.Queue,
    out: mp.Queue,
    stop: Any,
    stop_line: StopLine,
) -> None:
    """The loop process: import ``preload`` while the web side starts, then build the core
    its factory makes, run it on the wall clock, talk through queues."""
    from server.loop import run_for_life

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops us
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    parent = os.getppid()
    gc.disable()  # imports make little garbage: collecting during them cost a tenth of them
    for name in preload:
        # a module that fails here fails again in the factory, which reports it
        with contextlib.suppress(Exception):
            importlib.import_module(name)
    wanted = _await_factory(commands, stop, parent)
    if wanted is None:
        return
    factory, batch_period = wanted
    try:
        core = factory()
    except Exception as exc:
        out.put({"kind": "fatal", "message": f"cannot start the loop: {exc}"})
        return
    _realtime_priority()
    gc.collect()
    gc.freeze()  # the core's long-lived objects no longer cost the collector time
    gc.enable()
    samples: list[dict] = []
    lateness: list[float] = []
    dropped = 0
    last_batch = time.perf_counter()

    def on_tick(sample: dict, stats: Any) -> None:
        nonlocal dropped, last_batch
        stop_line.poll(core)
        now = time.perf_counter()
        samples.append(sample)
        if stats.lateness:
            lateness.append(stats.lateness[-1])
        while True:
            try:
                cmd_id, cmd = commands.get_nowait()
            except queue.Empty:
                break
            try:
                reply = {"kind": "reply", "id": cmd_id, "ok": True, "result": core.apply(cmd),
                         "status": core.status()}  # fmt: skip
            except Exception as exc:  # CommandError names a field; anything else is "command"
                field = getattr(exc, "field", "command")
                message = getattr(exc, "message", str(exc))
                reply = {"kind": "reply", "id": cmd_id, "ok": False, "field": field,
                         "message": message}  # fmt: skip
            with contextlib.suppress(queue.Full):  # a lost reply times out on the web side
                out.put_nowait(reply)
        if now - last_batch >= batch_period:
            batch = {
                "kind": "batch",
                "wall": time.time(),  # when the newest sample left the loop (latency checks)
                "samples": samples[:],
                "lateness": lateness[:],  # s, each tick's start after its deadline
                "missed": stats.missed,
                "ticks": stats.ticks,
                "status": core.status(),
                "events": core.drain_events(),
                "dropped": dropped,
            }
            try:
                out.put_nowait(batch)
                dropped = 0
            except queue.Full:
                dropped += 1
            samples.clear()
            lateness.clear()
            last_batch = now
            if os.getppid() != parent:  # the web process died: stop the beam
                stop.set()

    out.put({"kind": "ready", "status": core.status(), "period": core.period})
    try:
        # after a trip the core is in its safe state; keep serving status and commands, and
        # acknowledge STOP presses while the loop rests
        run_for_life(core, stop, on_tick, lambda why: out.put({"kind": "tripped", "message": why}),
                     idle=lambda: stop_line.poll(core))  # fmt: skip
    except Exception as exc:
        out.put({"kind": "fatal", "message": f"the loop stopped: {exc}"})
    finally:
        core.safe_stop("server stopping")
        out.put({"kind": "exit", "status": core.status(), "events": core.drain_events()})
        core.close()


class LoopProcess:
    """The loop's process and its queues, spawned before its core is known.

    It imports ``preload`` (the control code: about a second of CPU) while the web side
    imports its own modules, then waits for the factory :meth:`LoopRuntime.start` sends:
    ``flyingball serve`` starts one before its web imports so the two import in parallel.
    """

    def __init__(self, preload: tuple[str, ...] = ()) -> None:
        ctx = mp.get_context("spawn")
        self.commands: mp.Queue = ctx.Queue()
        self.out: mp.Queue = ctx.Queue(_OUT_QUEUE_LEN)
        self.stop = ctx.Event()
        self.stop_line = StopLine(ctx)
        self.proc = ctx.Process(
            target=_loop_main,
            args=(preload, self.commands, self.out, self.stop, self.stop_line),
            name="flyingball-loop",
            daemon=True,
        )

    def start(self) -> None:
        """Spawn the process (once); it imports ``preload`` meanwhile."""
        if self.proc.pid is None:
            self.proc.start()

    def close(self, timeout: float = 5.0) -> None:
        """Ask the process to end (a loop first puts its rig in the safe state); killed if
        it has not within ``timeout`` s."""
        self.stop.set()
        if self.proc.pid is not None:
            self.proc.join(timeout)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(1.0)


class LoopRuntime:
    """The web side's handle on the loop process.

    ``on_batch`` is called from a reader thread with every batch, plus synthetic batches
    with an "error" event when the process stops on its own. The reader survives
    anything a message or ``on_batch`` raises (it logs it and counts it in
    ``reader_errors``); :meth:`ensure_reader` starts a new one if it ended anyway.
    ``process``: a :class:`LoopProcess` spawned ahead (default: a new one).
    """

    def __init__(
        self,
        factory: Callable[[], Any],
        on_batch: Callable[[dict], None],
        batch_period: float = BATCH_PERIOD,
        process: LoopProcess | None = None,
    ) -> None:
        self._process = process or LoopProcess()
        self._commands = self._process.commands
        self._out = self._process.out
        self._stop = self._process.stop
        self.stop_line = self._process.stop_line
        self._proc = self._process.proc
        self._factory = factory
        self._batch_period = batch_period
        self._on_batch = on_batch
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._ids = itertools.count(1)
        self._reader: threading.Thread | None = None
        self.status: dict[str, Any] = {}
        self.period = 0.0
        self.running = False
        self.failure = ""
        self.last_batch = 0.0  # time.monotonic() of the newest batch
        self.reader_errors = 0

    def launch(self) -> None:
        """Spawn the loop process if not yet (it imports its modules meanwhile)."""
        self._process.start()

    def start(self, timeout: float = 20.0) -> dict[str, Any]:
        """Spawn the loop process if not yet, send it the factory and wait until its core is
        built; its status."""
        self._process.start()
        self._commands.put((self._factory, self._batch_period))
        try:
            msg = self._out.get(timeout=timeout)
        except queue.Empty:
            self._proc.kill()
            raise LoopUnavailable(f"the loop process did not start within {timeout} s") from None
        if msg["kind"] != "ready":
            self._proc.join(2.0)
            raise LoopUnavailable(msg.get("message", "the loop process failed"))
        self.status, self.period, self.running = msg["status"], msg["period"], True
        self.last_batch = time.monotonic()
        self.ensure_reader()
        return self.status

    def ensure_reader(self) -> bool:
        """Start the reader thread if it is not running; True if it had to be (re)started."""
        if not self.running or (self._reader is not None and self._reader.is_alive()):
            return False
        self._reader = threading.Thread(target=self._read, name="loop-reader", daemon=True)
        self._reader.start()
        return True

    def request_stop(self, reason: str) -> int:
        """STOP through shared memory: returns at once, the loop applies it on its next
        tick; the request's number (compare with :attr:`stop_applied`)."""
        if not self.running:
            raise LoopUnavailable(self.failure or "the control loop is not running")
        return self.stop_line.request(reason)

    @property
    def stop_applied(self) -> int:
        """The number of the last STOP request the loop has applied."""
        return self.stop_line.applied

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def submit(self, command: dict[str, Any]) -> concurrent.futures.Future:
        """Send one command; the future resolves with the core's reply (thread-safe)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if not self.running:
            fut.set_exception(LoopUnavailable(self.failure or "the control loop is not running"))
            return fut
        cmd_id = next(self._ids)
        self._pending[cmd_id] = fut
        fut.add_done_callback(lambda _: self._pending.pop(cmd_id, None))  # also when cancelled
        self._commands.put((cmd_id, command))
        return fut

    def call(self, command: dict[str, Any], timeout: float = 2.0) -> Any:
        """:meth:`submit` and wait (for scripts and threads, not the event loop)."""
        try:
            return self.submit(command).result(timeout)
        except concurrent.futures.TimeoutError:
            raise LoopUnavailable(f"the loop did not answer within {timeout} s") from None

    def _read(self) -> None:
        while True:
            try:
                msg = self._out.get(timeout=0.5)
            except queue.Empty:
                if not self._proc.is_alive():
                    self._died("the control loop process ended unexpectedly")
                    return
                continue
            except (EOFError, OSError):
                self._died("the control loop process ended unexpectedly")
                return
            try:
                if self._handle(msg):
                    return
            except Exception:  # one bad message or callback must not end the reader
                self.reader_errors += 1
                log.exception("loop reader: handling a %r message failed", msg.get("kind"))

    def _handle(self, msg: dict[str, Any]) -> bool:
        """Handle one message from the loop process; True when it was the last one."""
        kind = msg["kind"]
        if kind == "reply":
            fut = self._pending.pop(msg["id"], None)
            if "status" in msg:  # a reader of the state after the reply sees the command
                self.status = msg["status"]
            if msg["ok"]:
                _resolve(fut, result=msg["result"])
            else:
                _resolve(fut, error=CommandRejected(msg["field"], msg["message"]))
        elif kind == "batch":
            self.last_batch = time.monotonic()
            self.status = msg["status"]
            self._on_batch(msg)
        elif kind == "tripped":
            self._on_batch(self._error_batch(msg["message"], "safety"))
        elif kind == "fatal":
            self.failure = msg["message"]
            self._on_batch(self._error_batch(msg["message"]))
        elif kind == "exit":
            self.status = msg["status"]
            self._on_batch({"kind": "batch", "samples": [], "lateness": [], "dropped": 0,
                            "status": msg["status"], "events": msg["events"]})  # fmt: skip
            self._died(self.failure or "the control loop stopped")
            return True
        return False

    def _error_batch(self, message: str, kind: str = "error") -> dict:
        event = {"kind": kind, "t": self.status.get("t", 0.0), "message": message}
        return {"kind": "batch", "samples": [], "lateness": [], "dropped": 0,
                "status": self.status, "events": [event]}  # fmt: skip

    def _died(self, message: str) -> None:
        was_running, self.running = self.running, False
        self.failure = self.failure or message
        for fut in list(self._pending.values()):
            _resolve(fut, error=LoopUnavailable(self.failure))
        self._pending.clear()
        if was_running and not self._stop.is_set():
            self._on_batch(self._error_batch(self.failure))

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (the core puts the rig in its safe state) and the process."""
        self._process.close(timeout)
        if self._reader is not None:
            self._reader.join(2.0)
        self.running = False


def _resolve(
    fut: concurrent.futures.Future | None, result: Any = None, error: Exception | None = None
) -> None:
    """Complete a command's future, unless its waiter already gave up (timed out)."""
    if fut is None:
        return
    with contextlib.suppress(concurrent.futures.InvalidStateError):  # cancelled meanwhile
        if error is not None:
            fut.set_exception(error)
        else:
            fut.set_result(result)
