"""Faults in the loop of a running server (sim and emulated rig): the safe reaction, what
users see, and that nothing recorded is lost.

Faults are injected inside the loop process: the server's core is a :class:`FaultyLab`
(a LabCore with one extra ``inject`` command, sent with ``runtime.call``), which stalls
the camera or hides the ball at the Rig interface, or drives the emulated moteus's own
fault API (a motor fault, a silent CAN bus). Faults of the server process and its disk
(SIGTERM, SIGKILL, a full disk) are in ``test_faults_process.py``.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import io
import itertools
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets

from server.api.app import ServerConfig, create_app
from server.lab import LabCore
from server.presets import Preset
from server.telemetry import COLUMNS
from tests.conftest import LabServer, _presets, serving

ROOT = Path(__file__).resolve().parents[1]
P = 0.005  # s, the loop period at 200 Hz


class FaultyLab(LabCore):
    """A LabCore that accepts ``{"type": "inject", "fault": ...}`` (tests only)."""

    def _cmd_inject(self, c: dict) -> dict:
        fault, rig = c["fault"], self.rig
        if fault == "motor":
            rig.emulator.inject_fault(33)
        elif fault == "can_silent":
            rig.emulator.silent = bool(c.get("on", True))
        elif fault == "clear":  # the rig's own read again
            vars(rig).pop("read", None)
        elif fault == "kick":  # far harder than the API's push allows: off the beam it goes
            rig.push(1.0)
            rig.push(1.0)
        elif fault in ("camera_stall", "no_ball"):
            read, frozen = rig.read, []

            def faulty_read(t: float):
                r = read(t)
                if fault == "camera_stall":  # the newest frame stays the one before the stall
                    frozen[:] = frozen or [r.camera]
                    return dataclasses.replace(r, camera=frozen[0])
                cam = r.camera and dataclasses.replace(r.camera, found=False, x=math.nan,
                                                       y=math.nan)  # fmt: skip
                return dataclasses.replace(r, camera=cam)

            rig.read = faulty_read
        else:
            raise ValueError(f"fault: unknown {fault!r}")
        return {"fault": fault}


def _faulty_core(preset: dict, rig: str, rate_hz: float) -> FaultyLab:
    return FaultyLab(Preset.from_dict(preset), rig=rig, rate_hz=rate_hz)


@contextlib.contextmanager
def _server(root: Path, rig: str = "sim", rate_hz: float = 200.0, **kw) -> Iterator[LabServer]:
    """A lab server in this process (uvicorn thread) whose core is a :class:`FaultyLab`."""
    config = ServerConfig(
        data_dir=kw.pop("data_dir", root / "data"),
        presets_dir=_presets(root / "presets"),
        preset="test-balance",
        viser_port=None,
        rig=rig,
        rate_hz=rate_hz,
        core_factory=lambda preset: functools.partial(_faulty_core, preset, rig, rate_hz),
        **kw,
    )
    app = create_app(config)
    with serving(app) as port:
        yield LabServer(f"http://127.0.0.1:{port}", config.data_dir, 0, app)


def _inject(lab: LabServer, **cmd) -> dict:
    return lab.app.state.lab.runtime.call({"type": "inject", **cmd}, timeout=5.0)


def _drive(http: httpx.Client) -> dict[str, str]:
    return {"Authorization": f"Bearer {http.post('/api/driver').json()['token']}"}


def _events(lab: LabServer, kind: str) -> list[str]:
    return [e["message"] for e in httpx.get(f"{lab.url}/api/events").json() if e["kind"] == kind]


def _rows(text: str) -> list[list[str]]:
    """The complete CSV rows after the header (a torn last line is dropped)."""
    rows = list(csv.reader(io.StringIO(text)))
    assert tuple(rows[0]) == COLUMNS
    return [r for r in rows[1:] if len(r) == len(COLUMNS)]


def _assert_contiguous(rows: list[list[str]]) -> None:
    t = [float(r[0]) for r in rows]
    assert len(t) > 10 and {round(b - a, 6) for a, b in itertools.pairwise(t)} == {P}


@pytest.fixture(scope="module")
def sim_lab(tmp_path_factory) -> Iterator[LabServer]:
    with _server(tmp_path_factory.mktemp("faults-sim")) as lab:
        yield lab


@pytest.fixture(scope="module")
def emulated_lab(tmp_path_factory) -> Iterator[LabServer]:
    # the emulated rig renders and detects frames in the loop: 100 Hz leaves it room
    with _server(tmp_path_factory.mktemp("faults-emu"), rig="emulated", rate_hz=100.0) as lab:
        yield lab


def _restart(lab: LabServer, http: httpx.Client, auth: dict) -> None:
    """Back to a fresh balancing run (the previous test may have stopped the rig)."""
    _inject(lab, fault="clear")
    lab.app.state.lab.runtime.call({"type": "preset", "preset": lab.app.state.lab.preset.to_dict()})
    assert http.post("/api/mode", json={"mode": "hold"}, headers=auth).status_code == 200
    assert http.post("/api/mode", json={"mode": "balance"}, headers=auth).status_code == 200
    assert lab.wait_for(lambda s: s["mode"] == "balance")["mode"] == "balance"


def _record_then_inject(lab: LabServer, http: httpx.Client, auth: dict, fault: str) -> str:
    """A fresh balancing run recorded for 0.5 s, then ``fault`` injected; the recording id."""
    _restart(lab, http, auth)
    rec = http.post("/api/recordings", json={"name": fault}, headers=auth).json()["id"]
    time.sleep(0.5)
    _inject(lab, fault=fault)
    return rec


@pytest.mark.parametrize("fault", ["camera_stall", "no_ball"])
def test_a_camera_stall_or_a_lost_ball_levels_the_beam_and_the_recording_goes_on(sim_lab, fault):
    with sim_lab.client() as http:
        auth = _drive(http)
        rec = _record_then_inject(sim_lab, http, auth, fault)
        state = sim_lab.wait_for(lambda s: s["mode"] == "hold", timeout=5.0)
        time.sleep(1.0)
        state = sim_lab.state()
        http.post("/api/recordings/stop", headers=auth)
        text = http.get(f"/api/recordings/{rec}.csv").text
        meta = http.get(f"/api/recordings/{rec}.json").json()
        http.delete("/api/driver", headers=auth)
    assert state["mode"] == "hold"  # the safe reaction: hold the beam level
    assert abs(state["sample"]["theta"]) < 0.02
    assert "ball not found: beam level" in _events(sim_lab, "safety")  # what users see
    rows = _rows(text)
    assert len(rows) == meta["samples"], meta  # nothing recorded is lost
    _assert_contiguous(rows)
    modes = [r[1] for r in rows]
    assert modes[0] == "balance" and modes[-1] == "hold"


def test_the_ball_falling_off_stops_the_rig(sim_lab):
    with sim_lab.client() as http:
        auth = _drive(http)
        _restart(sim_lab, http, auth)
        rec = http.post("/api/recordings", json={"name": "falls"}, headers=auth).json()["id"]
        assert http.post("/api/mode", json={"mode": "hold"}, headers=auth).status_code == 200
        _inject(sim_lab, fault="kick")
        state = sim_lab.wait_for(lambda s: s["mode"] == "stop", timeout=5.0)
        time.sleep(0.5)
        http.post("/api/recordings/stop", headers=auth)
        rows = _rows(http.get(f"/api/recordings/{rec}.csv").text)
        refused = http.post("/api/mode", json={"mode": "balance"}, headers=auth)
        http.post("/api/sim/reset", json={"d": 0.0}, headers=auth)
        http.delete("/api/driver", headers=auth)
    assert state["mode"] == "stop"
    assert state["safety"] == {"ok": False, "reason": "the ball fell off the beam"}
    assert "the ball fell off the beam" in _events(sim_lab, "safety")
    assert refused.status_code == 422 and "hold" in refused.json()["message"]  # re-arm first
    _assert_contiguous(rows)
    assert rows[-1][1] == "stop" and float(rows[-1][13]) == 0.0  # tau: no torque
    assert "lost" in {r[3] for r in rows}  # the fall itself is in the recording


def test_the_driver_disconnecting_mid_throw_stops_the_throw(sim_lab):
    with sim_lab.client() as http:
        auth = _drive(http)
        _restart(sim_lab, http, auth)
        token = auth["Authorization"][7:]
        time.sleep(1.0)

        async def throw_and_vanish():
            async with websockets.connect(sim_lab.url.replace("http", "ws") + "/ws") as ws:
                await ws.send(json.dumps({"type": "auth", "id": 1, "token": token}))
                cmd = {"type": "mode", "mode": "throw", "release": -0.04, "target": 0.04}
                await ws.send(json.dumps({"type": "command", "id": 2, "command": cmd}))
                for _ in range(200):
                    msg = json.loads(await ws.recv())
                    if msg["type"] in ("ack", "error") and msg["id"] == 2:
                        break
                ws.transport.abort()  # the browser tab is gone, no close frame
                return msg

        reply = asyncio_run(throw_and_vanish())
        state = sim_lab.wait_for(lambda s: s["mode"] == "stop", timeout=5.0)
        after = http.put("/api/reference", json={"d": 0.0}, headers=auth)
        http.delete("/api/driver", headers=auth)  # the next test drives
    assert reply["type"] == "ack" and reply["result"]["mode"] == "throw", reply
    assert state["mode"] == "stop", _events(sim_lab, "mode")  # the throw stopped at once
    assert any("the driver disconnected" in m for m in _events(sim_lab, "driver"))
    assert any("the driver disconnected during throw" in m for m in _events(sim_lab, "mode"))
    assert after.status_code == 200  # the lease waits for the page to come back


def test_a_driver_page_that_reconnects_keeps_driving(sim_lab):
    """A dropped connection (Wi-Fi, a page too slow to read) is not a lost lease: the
    page's reconnect with its token is the driver again, and commands."""
    with sim_lab.client() as http:
        auth = _drive(http)
        token = auth["Authorization"][7:]
        url = sim_lab.url.replace("http", "ws") + "/ws"

        async def drop_and_return():
            async with websockets.connect(url) as ws:
                await ws.send(json.dumps({"type": "auth", "id": 1, "token": token}))
                first = json.loads(await ws.recv())
                while first.get("id") != 1:
                    first = json.loads(await ws.recv())
                ws.transport.abort()  # no close frame: the connection is just gone
            async with websockets.connect(url) as ws:
                await ws.send(json.dumps({"type": "auth", "id": 2, "token": token}))
                msg = json.loads(await ws.recv())
                while msg.get("id") != 2:
                    msg = json.loads(await ws.recv())
                cmd = {"type": "reference", "d": 0.01}
                await ws.send(json.dumps({"type": "command", "id": 3, "command": cmd}))
                reply = json.loads(await ws.recv())
                while reply.get("id") != 3:
                    reply = json.loads(await ws.recv())
                return first, msg, reply  # the page closes: its lease ends with it

        first, again, after = asyncio_run(drop_and_return())
        state = httpx.get(f"{sim_lab.url}/api/state").json()
    assert first["result"]["role"] == "driver" and again["result"]["role"] == "driver", again
    assert after["type"] == "ack" and after["result"]["d"] == 0.01, after
    assert state["driver"] is None  # closed by the page (a tab closed): the rig is free


def test_an_expired_lease_stops_a_throw_and_frees_the_rig(sim_lab, monkeypatch):
    with sim_lab.client() as http:
        auth = _drive(http)
        _restart(sim_lab, http, auth)
        time.sleep(1.0)
        throw = {"mode": "throw", "release": -0.04, "target": 0.04}
        r = http.post("/api/mode", json=throw, headers=auth)
        assert r.status_code == 200, r.text
        monkeypatch.setattr(sim_lab.app.state.lab.auth, "lease_timeout", 0.5)  # s, not 60
        state = sim_lab.wait_for(lambda s: s["driver"] is None, timeout=5.0)  # 1 s lease
        state = sim_lab.wait_for(lambda s: s["mode"] == "stop", timeout=5.0)
        after = http.put("/api/reference", json={"d": 0.0}, headers=auth)
        again = http.post("/api/driver")
        http.delete("/api/driver", headers=_bearer(again.json()["token"]))
    assert state["mode"] == "stop" and after.status_code == 403
    assert "the driver lease expired (inactivity)" in _events(sim_lab, "driver")
    assert again.status_code == 200  # someone else may drive now


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def asyncio_run(coro):
    import asyncio

    return asyncio.run(coro)


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        ("motor", "motor: fault 33: motor driver fault"),
        ("can_silent", "motor: CAN timeout: no reply from moteus id 1 within 1000 ms"),
    ],
)
def test_motor_and_can_faults_on_the_emulated_rig_stop_it(emulated_lab, fault, reason):
    lab = emulated_lab.app.state.lab
    with emulated_lab.client() as http:
        auth = _drive(http)
        rec = _record_then_inject(emulated_lab, http, auth, fault)
        state = emulated_lab.wait_for(lambda s: s["mode"] == "stop", timeout=10.0)
        if fault == "can_silent":
            _inject(emulated_lab, fault=fault, on=False)
        time.sleep(0.5)
        http.post("/api/recordings/stop", headers=auth)
        rows = _rows(http.get(f"/api/recordings/{rec}.csv").text)
        rearm = http.post("/api/mode", json={"mode": "hold"}, headers=auth)
        rearmed = emulated_lab.wait_for(lambda s: s["safety"]["ok"], timeout=5.0)
        http.delete("/api/driver", headers=auth)
    assert state["mode"] == "stop" and state["safety"] == {"ok": False, "reason": reason}
    assert reason in _events(emulated_lab, "safety")
    assert rows[-1][1] == "stop" and float(rows[-1][13]) == 0.0  # no torque once stopped
    t = [float(r[0]) for r in rows]
    assert len(t) > 10 and {round(b - a, 6) for a, b in itertools.pairwise(t)} == {0.01}
    assert rearm.status_code == 200 and rearmed["safety"]["ok"] is True
    assert lab.runtime.running
