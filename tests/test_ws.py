"""The WebSocket against a real server: telemetry, acks, errors, roles, origin check."""

from __future__ import annotations

import asyncio
import itertools
import json

import httpx
import pytest
import websockets

from server.telemetry import COLUMNS
from tests.conftest import TEACHER_PASSWORD


def _ws_url(lab_server) -> str:
    return lab_server.url.replace("http", "ws") + "/ws"


async def _until(ws, kind: str, limit: int = 400) -> dict:
    for _ in range(limit):
        msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
        if msg["type"] == kind:
            return msg
    raise AssertionError(f"no {kind} message in {limit}")


async def _reply(ws, msg_id) -> dict:
    for _ in range(400):
        msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
        if msg["type"] in ("ack", "error") and msg.get("id") == msg_id:
            return msg
    raise AssertionError(f"no reply to {msg_id}")


def test_telemetry_batches_every_loop_sample(lab_server):
    async def run():
        async with websockets.connect(_ws_url(lab_server)) as ws:
            batches = [await _until(ws, "telemetry") for _ in range(15)]
        return batches

    batches = asyncio.run(run())
    samples = [s for b in batches for s in b["samples"]]
    assert set(COLUMNS) <= set(samples[0])
    times = [s["t"] for s in samples]
    steps = {round(b - a, 6) for a, b in itertools.pairwise(times)}
    assert steps == {0.005}  # no sample lost between batches
    sizes = [len(b["samples"]) for b in batches[1:]]
    assert 4 <= sum(sizes) / len(sizes) <= 10  # about 30 batches/s at 200 Hz


def test_commands_errors_and_roles(lab_server):
    token = httpx.post(f"{lab_server.url}/api/driver").json()["token"]

    async def run():
        out = {}
        async with websockets.connect(_ws_url(lab_server)) as ws:
            cmd = {"type": "command", "id": 1, "command": {"type": "reference", "d": 0.01}}
            await ws.send(json.dumps(cmd))
            out["unauth"] = await _reply(ws, 1)
            await ws.send("{not json")
            out["json"] = await _until(ws, "error")
            await ws.send(b"\x00\x01")
            out["binary"] = await _until(ws, "error")
            await ws.send(json.dumps({"type": "command", "id": "x", "command": {"type": "warp"}}))
            out["unknown"] = await _reply(ws, "x")
            await ws.send(json.dumps({"type": "auth", "id": "a", "token": token}))
            out["auth"] = await _reply(ws, "a")
            cmd["command"]["d"] = 0.5
            cmd["id"] = 2
            await ws.send(json.dumps(cmd))
            out["range"] = await _reply(ws, 2)
            cmd["command"]["d"] = 0.01
            cmd["id"] = 3
            await ws.send(json.dumps(cmd))
            out["ok"] = await _reply(ws, 3)
            out["telemetry"] = await _until(ws, "telemetry")  # the connection goes on
            out["driver_during"] = httpx.get(f"{lab_server.url}/api/state").json()["driver"]
        await asyncio.sleep(0.3)
        return out

    out = asyncio.run(run())
    assert out["unauth"]["type"] == "error" and out["unauth"]["status"] == 401
    assert out["json"]["message"] == "not valid JSON"
    assert "binary" in out["binary"]["message"]
    assert out["unknown"]["status"] == 422 and "command" in out["unknown"]["field"]
    assert out["auth"]["result"] == {"role": "driver"}
    assert out["range"]["status"] == 422 and out["range"]["field"] == "d"
    assert "[-0.06, 0.06]" in out["range"]["message"]
    assert out["ok"]["type"] == "ack" and out["ok"]["result"]["d"] == 0.01
    assert out["telemetry"]["samples"]
    assert out["driver_during"] is not None
    # closing the driver's socket released the lease
    assert httpx.get(f"{lab_server.url}/api/state").json()["driver"] is None
    assert httpx.post(f"{lab_server.url}/api/driver").status_code == 200
    httpx.delete(f"{lab_server.url}/api/driver")  # tokenless: nothing released
    state = httpx.get(f"{lab_server.url}/api/state").json()
    assert state["loop_running"] is True


def test_cross_origin_websocket_is_refused(lab_server):
    async def run(origin):
        async with websockets.connect(_ws_url(lab_server), origin=origin) as ws:
            return json.loads(await asyncio.wait_for(ws.recv(), 5))["type"]

    with pytest.raises(websockets.exceptions.InvalidStatus) as exc:
        asyncio.run(run("http://evil.example"))
    assert exc.value.response.status_code == 403
    assert asyncio.run(run(lab_server.url)) == "state"  # same origin is fine


def test_flood_gets_rate_limited_and_the_loop_goes_on(lab_server):
    async def run():
        async with websockets.connect(_ws_url(lab_server)) as ws:
            for i in range(80):
                await ws.send(json.dumps({"type": "auth", "id": i, "token": None}))
            errors = 0
            for _ in range(600):
                msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
                errors += msg["type"] == "error" and msg["status"] == 429
                if msg["type"] == "ack" and msg["id"] == 79:
                    break
            return errors

    errors = asyncio.run(run())
    assert errors >= 30  # burst of 40 allowed, the rest refused
    assert httpx.get(f"{lab_server.url}/healthz").json()["ok"] is True


def test_strict_types_on_the_websocket_name_the_field(lab_server):
    """A boolean, a string, NaN or an infinity where a number goes (and a number for a
    switch) is an error naming the API's field; a boolean for a switch is taken."""
    login = {"password": TEACHER_PASSWORD}  # the teacher commands without the lease
    token = httpx.post(f"{lab_server.url}/api/login", json=login).json()["token"]
    frames = [
        ('{"type": "gains", "values": {"kp": true}}', "gains.kp"),
        ('{"type": "gains", "values": {"kp": "0.004"}}', "gains.kp"),
        ('{"type": "gains", "values": {"kp": NaN}}', "gains.kp"),
        ('{"type": "gains", "values": {"kp": 1e309}}', "gains.kp"),
        ('{"type": "gains", "values": {"dead_zone": 0}}', "gains.dead_zone"),
        ('{"type": "reference", "d": false}', "d"),
        ('{"type": "reference", "d": "0.02"}', "d"),
        ('{"type": "reference", "d": -Infinity}', "d"),
        ('{"type": "mode", "mode": "throw", "release": true}', "release"),
        ('{"type": "mode", "mode": "calibrate"}', "mode"),  # the calibration page's own
    ]

    async def run():
        async with websockets.connect(_ws_url(lab_server)) as ws:
            await ws.send(json.dumps({"type": "auth", "id": "a", "token": token}))
            await _reply(ws, "a")
            replies = []
            for i, (command, _) in enumerate(frames):
                await ws.send(f'{{"type": "command", "id": {i}, "command": {command}}}')
                replies.append(await _reply(ws, i))
            await ws.send(json.dumps({"type": "command", "id": "ok", "command": {
                "type": "gains", "values": {"dead_zone": False}}}))  # fmt: skip
            ok = await _reply(ws, "ok")
            await ws.send(json.dumps({"type": "command", "id": "back", "command": {
                "type": "gains", "values": {"dead_zone": True}}}))  # fmt: skip
            await _reply(ws, "back")
            return replies, ok

    replies, ok = asyncio.run(run())
    for (command, field), reply in zip(frames, replies, strict=True):
        assert reply["type"] == "error" and reply["status"] == 422, (command, reply)
        assert reply["field"] == field, (command, reply)
        assert reply["message"].startswith(f"{field}: "), reply
        assert "Input should" not in reply["message"], reply
    assert ok["type"] == "ack" and ok["result"]["gains"]["dead_zone"] is False
