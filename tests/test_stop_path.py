"""STOP's own path and the web side noticing its own faults (issue 15, findings 1 and 3).

On a real server (uvicorn on loopback, the loop in its own process): STOP is answered
and applied by the loop while 45 commands are stuck in a planner (which holds at most
two worker threads, so the page is still served); a reply that
arrives after its waiter gave up does not end the loop-reader thread; a reader that
fails is restarted; ``/healthz`` says false while telemetry is stale.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

import server.commands
from server.api.lab_state import _PLANNERS
from server.api.routers.status import TELEMETRY_STALE
from tests.conftest import LabServer

_STUCK = 45  # commands held in the planner: more than anyio's 40 worker threads


def _lab(lab_server: LabServer):
    return lab_server.app.state.lab


def _wait(predicate, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.02)
    return predicate()


def _driver(http: httpx.Client) -> dict[str, str]:
    token = http.post("/api/driver", json={}).json()["token"]
    return {"Authorization": f"Bearer {token}"}


def test_stop_reaches_the_loop_while_commands_are_stuck_planning(
    lab_server: LabServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    lab = _lab(lab_server)
    release, entered = threading.Event(), threading.Semaphore(0)

    def stuck_prepare(command, params, progress=None, loop=None):  # a planner that takes forever
        entered.release()
        release.wait(30)
        return command

    monkeypatch.setattr(server.commands, "prepare", stuck_prepare)  # the web side's planner
    with httpx.Client(base_url=lab_server.url, timeout=30) as http:
        auth = _driver(http)
    pool = ThreadPoolExecutor(_STUCK)
    try:
        throws = [
            pool.submit(
                httpx.put,
                f"{lab_server.url}/api/reference",
                json={"d": 0.01},
                headers=auth,
                timeout=60,
            )
            for _ in range(_STUCK)
        ]
        for _ in range(_PLANNERS):  # the planners are busy, the rest wait
            assert entered.acquire(timeout=20)
        before = lab.runtime.stop_applied
        stop = httpx.post(f"{lab_server.url}/api/stop", json={"reason": "flood"}, timeout=10)
        assert stop.status_code == 200, stop.text
        result = stop.json()["result"]
        assert result["mode"] == "stop" and result["stop_request"] > before
        # the loop applied it (shared memory, no reply waited for) while the pool is stuck
        assert _wait(lambda: lab.runtime.stop_applied >= result["stop_request"])
        assert _wait(lambda: lab_server.state()["mode"] == "stop")
        assert not any(f.done() for f in throws)  # the planners were still stuck throughout
        # at most _PLANNERS worker threads planning: the page's files still get theirs
        assert not entered.acquire(timeout=0.5)
        page = httpx.get(f"{lab_server.url}/static/app.js", timeout=10)
        assert page.status_code == 200 and "connect" in page.text
    finally:
        release.set()
        for f in throws:
            f.result()
        pool.shutdown()
        with httpx.Client(base_url=lab_server.url, timeout=10) as http:
            http.delete("/api/driver", headers=auth)
    assert any("flood" in e["message"] for e in httpx.get(f"{lab_server.url}/api/events").json())


def test_a_reply_after_its_waiter_gave_up_does_not_end_the_reader(lab_server: LabServer) -> None:
    runtime = _lab(lab_server).runtime
    errors = runtime.reader_errors
    futures = [runtime.submit({"type": "reference", "d": 0.0}) for _ in range(20)]
    assert all(f.cancel() for f in futures)  # gave up before the loop could answer
    batches = _lab(lab_server).batches
    assert _wait(lambda: _lab(lab_server).batches > batches + 10)  # replies came, batches go on
    assert runtime._reader.is_alive() and runtime.reader_errors == errors
    assert runtime._pending == {}  # the cancelled ones were forgotten, not kept forever
    assert runtime.call({"type": "stop", "reason": "after"}, timeout=5)["mode"] == "stop"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_failing_reader_is_restarted_and_a_faulty_batch_is_skipped(
    lab_server: LabServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    lab = _lab(lab_server)
    runtime = lab.runtime
    on_batch, failures = runtime._on_batch, []

    def failing(batch):
        if len(failures) == 0:
            failures.append("raise")
            raise ValueError("a bad batch")  # one message: skipped, counted
        if len(failures) == 1:
            failures.append("exit")
            raise SystemExit  # the thread itself ends: housekeeping starts a new one
        on_batch(batch)

    errors, old = runtime.reader_errors, runtime._reader
    monkeypatch.setattr(runtime, "_on_batch", failing)
    assert _wait(lambda: len(failures) == 2)
    assert runtime.reader_errors == errors + 1
    assert _wait(lambda: runtime._reader is not old and runtime._reader.is_alive())
    batches = lab.batches
    assert _wait(lambda: lab.batches > batches + 5)
    messages = [e["message"] for e in httpx.get(f"{lab_server.url}/api/events").json()]
    assert "the loop reader was restarted" in messages
    assert httpx.get(f"{lab_server.url}/healthz").json()["ok"] is True


def test_a_failing_state_round_is_reported_and_the_next_one_runs(
    lab_server: LabServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The 2 Hz round (lease expiry, every page's state) outlives one that raises: before,
    the task ended silently and no page's state changed again."""
    lab = _lab(lab_server)
    expire, rounds = lab.auth.expire, []

    def failing():
        rounds.append(1)
        if len(rounds) <= 3:  # the same failure three times: one event
            raise ValueError("a bad lease")
        return expire()

    monkeypatch.setattr(lab.auth, "expire", failing)
    assert _wait(lambda: len(rounds) > 5)  # it went on after the failures
    messages = [e["message"] for e in httpx.get(f"{lab_server.url}/api/events").json()]
    assert messages.count("the state update failed: ValueError: a bad lease") == 1


def test_healthz_is_false_while_telemetry_is_stale(
    lab_server: LabServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    runtime = _lab(lab_server).runtime
    on_batch, release = runtime._on_batch, threading.Event()

    def stuck(batch):  # the reader is stuck (e.g. behind a lock): no telemetry arrives
        release.wait(20)
        on_batch(batch)

    monkeypatch.setattr(runtime, "_on_batch", stuck)
    try:
        health = lambda: httpx.get(f"{lab_server.url}/healthz", timeout=5).json()  # noqa: E731
        assert _wait(lambda: health()["ok"] is False)
        stale = health()
        assert stale["loop"] is True and stale["telemetry_fresh"] is False
        assert stale["telemetry_age"] >= TELEMETRY_STALE
    finally:
        release.set()
        monkeypatch.setattr(runtime, "_on_batch", on_batch)
    assert _wait(lambda: health()["ok"] is True)


def test_the_state_read_after_a_command_reply_shows_the_command() -> None:
    """Read your writes: a client that reads ``/api/state`` after its command was answered
    sees that command, even when no telemetry batch came in between (on a loaded machine
    the 2 Hz state and the 20 Hz batches lag the reply; the clean-clone CI run saw a
    preset's mode still at the old one right after its activation)."""
    import functools

    from server.headless import find_preset
    from server.runtime import LoopRuntime, make_lab_core

    factory = functools.partial(make_lab_core, find_preset("thesis-pid").to_dict(), "sim", 0, 200.0)
    runtime = LoopRuntime(factory, on_batch=lambda _msg: None, batch_period=3600.0)
    try:
        assert runtime.start(60.0)["mode"] == "balance"  # the exercise starts balancing
        runtime.call({"type": "mode", "mode": "hold"}, timeout=10.0)
        assert runtime.status["mode"] == "hold"
    finally:
        runtime.stop()
