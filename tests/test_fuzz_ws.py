"""Hostile WebSocket input against a real server: every frame gets an error or a close.

Malformed JSON, wrong types, unknown commands, huge and binary frames and floods are
sent while a second client watches the telemetry: it must see every loop sample in
order, the server keeps its loop (``GET /api/loop``), and the rate limit is per client.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import os
import socket
import time

import httpx
import pytest
import websockets

#: (frame, the error's status, the field it names): refused, and the socket stays open
HOSTILE = [
    ("{not json", 400, "message"),
    ("", 400, "message"),
    ("[" * 30000, 400, "message"),  # nested past the JSON parser's recursion limit
    ('{"type": "auth", "token": ' + "[" * 500 + "]" * 500 + "}", 422, "token"),
    ("[]", 422, "message"),
    ("null", 422, "message"),
    ("42", 422, "message"),
    ('"auth"', 422, "message"),
    ('{"id": 1}', 422, "message"),
    ('{"type": 7}', 422, "message"),
    ('{"type": "warp"}', 422, "message"),
    ('{"type": "command", "id": 1}', 422, "command"),
    ('{"type": "command", "command": "stop"}', 422, "command"),
    ('{"type": "command", "command": {"type": "launch"}}', 422, "command"),
    ('{"type": "command", "command": {"type": "reference"}}', 422, "d"),
    (
        '{"type": "command", "command": {"type": "reference", "d": NaN}}',
        422,
        "d",
    ),
    (
        '{"type": "command", "command": {"type": "reference", "d": Infinity}}',
        422,
        "d",
    ),
    (
        '{"type": "command", "command": {"type": "reference", "d": [0.01]}}',
        422,
        "d",
    ),
    (
        '{"type": "command", "command": {"type": "reference", "d": {"$gt": 0}}}',
        422,
        "d",
    ),
    (
        '{"type": "command", "command": {"type": "reference", "d": 0.01, "x": 1}}',
        422,
        "x",
    ),
    (
        '{"type": "command", "command": {"type": "gains", "values": [1, 2]}}',
        422,
        "gains",
    ),
    (
        '{"type": "command", "command": {"type": "sim_push", "velocity": 1e308}}',
        422,
        "velocity",
    ),
    (
        '{"type": "command", "command": {"type": "mode", "mode": "__class__"}}',
        422,
        "mode",
    ),
    (
        '{"type": "command", "command": {"type": "mode", "mode": "revolve", "end": "top"}}',
        422,
        "end",
    ),
    (
        '{"type": "command", "command": {"type": "stop", "reason": 5}}',
        422,
        "reason",
    ),
    ('{"type": "auth", "token": 12345}', 422, "token"),
    ('{"type": "auth", "token": "' + "x" * 60000 + '"}', 422, "token"),
    (
        '{"type": "command", "command": {"type": "stop", "reason": "' + "r" * 5000 + '"}}',
        422,
        "reason",
    ),
]


def _ws_url(lab_server) -> str:
    return lab_server.url.replace("http", "ws") + "/ws"


async def _replies(ws, n: int) -> list[dict]:
    """The next ``n`` ack/error messages (telemetry, state and events skipped)."""
    out = []
    while len(out) < n:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if msg["type"] in ("ack", "error"):
            out.append(msg)
    return out


async def _watch(url: str, stop: asyncio.Event) -> list[float]:
    """A bystander: the loop times of every telemetry sample it receives."""
    times: list[float] = []
    async with websockets.connect(url) as ws:
        while not stop.is_set():
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["type"] == "telemetry":
                times.extend(s["t"] for s in msg["samples"])
    return times


def _loop(lab_server) -> dict:
    return httpx.get(f"{lab_server.url}/api/loop", timeout=10).json()


def test_each_hostile_frame_gets_a_named_error_and_the_socket_goes_on(lab_server):
    async def run():
        async with websockets.connect(_ws_url(lab_server), max_size=2**22) as ws:
            got = []
            for frame, _, _ in HOSTILE:  # one at a time: well under the rate limit
                await ws.send(frame)
                got += await _replies(ws, 1)
                await asyncio.sleep(0.06)
            await ws.send(json.dumps({"type": "auth", "id": "after", "token": None}))
            after = (await _replies(ws, 1))[0]
        return got, after

    got, after = asyncio.run(run())
    for (frame, status, field), reply in zip(HOSTILE, got, strict=True):
        assert reply["type"] == "error", frame[:60]
        assert reply["status"] == status, (frame[:60], reply)
        assert reply["field"] == field, (frame[:60], reply)
        assert reply["message"] and len(reply["message"]) < 2000  # no echo of huge input
    assert after == {"type": "ack", "id": "after", "result": {"role": "observer"}}
    state = httpx.get(f"{lab_server.url}/api/state").json()
    assert state["loop_running"] is True and state["reference"]["d"] == 0.0


@pytest.mark.parametrize(
    ("frame", "code"),
    [("x" * (64 * 1024 + 1), 1009), (b"\x00" * (64 * 1024 + 1), 1009)],
    ids=["text-over-64KiB", "binary-over-64KiB"],
)
def test_a_frame_over_64_kib_closes_only_that_connection(lab_server, frame, code):
    async def run():
        stop = asyncio.Event()
        watcher = asyncio.create_task(_watch(_ws_url(lab_server), stop))
        await asyncio.sleep(0.5)
        async with websockets.connect(_ws_url(lab_server), max_size=2**22) as ws:
            await ws.send(frame)
            with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                for _ in range(1000):
                    await asyncio.wait_for(ws.recv(), 10)
        await asyncio.sleep(0.5)
        stop.set()
        return closed.value.rcvd.code if closed.value.rcvd else None, await watcher

    closed_code, times = asyncio.run(run())
    assert closed_code == code
    steps = {round(b - a, 6) for a, b in itertools.pairwise(times)}
    assert steps == {0.005}  # the bystander saw every sample, in order


def test_binary_frames_get_an_error(lab_server):
    async def run():
        async with websockets.connect(_ws_url(lab_server)) as ws:
            await ws.send(b'{"type": "auth", "id": 1}')
            await ws.send(bytes(range(256)))
            return await _replies(ws, 2)

    for reply in asyncio.run(run()):
        assert reply["status"] == 400 and "binary" in reply["message"]


def test_a_flood_is_limited_per_client_then_closed_and_nobody_else_notices(lab_server):
    before = _loop(lab_server)

    async def polite(stop: asyncio.Event) -> list[dict]:
        """A second client sending 5 messages/s meanwhile: never limited."""
        replies = []
        async with websockets.connect(_ws_url(lab_server)) as ws:
            for i in itertools.count():
                if stop.is_set():
                    break
                await ws.send(json.dumps({"type": "auth", "id": i, "token": None}))
                replies += await _replies(ws, 1)
                await asyncio.sleep(0.2)
        return replies

    async def run():
        stop = asyncio.Event()
        watcher = asyncio.create_task(_watch(_ws_url(lab_server), stop))
        other = asyncio.create_task(polite(stop))
        await asyncio.sleep(0.5)
        limited = acked = 0
        async with websockets.connect(_ws_url(lab_server)) as ws:
            t0 = time.monotonic()
            with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                for i in range(1000):  # each reply read before the next send: none dropped
                    await ws.send(json.dumps({"type": "auth", "id": i, "token": None}))
                    msg = (await _replies(ws, 1))[0]
                    limited += msg["type"] == "error" and msg["status"] == 429
                    acked += msg["type"] == "ack"
            elapsed = time.monotonic() - t0
        await asyncio.sleep(1.0)
        stop.set()
        return closed.value.rcvd, limited, acked, elapsed, await other, await watcher

    rcvd, limited, acked, elapsed, replies, times = asyncio.run(run())
    after = _loop(lab_server)
    assert rcvd.code == 1008 and rcvd.reason == "too many messages"
    assert 40 <= acked <= 40 + 20 * elapsed + 1  # the burst, plus the 20/s refill
    assert limited == 100  # then 100 refusals, and the 101st closes it
    assert replies and all(r["type"] == "ack" for r in replies)  # the other client: no 429
    steps = {round(b - a, 6) for a, b in itertools.pairwise(times)}
    assert steps == {0.005}  # the bystander's telemetry has no gap
    ticks, missed = after["ticks"] - before["ticks"], after["missed"] - before["missed"]
    assert ticks > 0 and missed <= 0.01 * ticks  # the loop (its own process) went on
    assert httpx.get(f"{lab_server.url}/healthz").json()["ok"] is True


def test_many_connections_opened_and_dropped_leave_no_client_behind(lab_server):
    async def run():
        for _ in range(5):
            sockets = [await websockets.connect(_ws_url(lab_server)) for _ in range(10)]
            for ws in sockets[::2]:
                ws.transport.abort()  # gone without a close frame
            for ws in sockets[1::2]:
                await ws.close()
        await asyncio.sleep(1.0)

    asyncio.run(run())
    state = httpx.get(f"{lab_server.url}/api/state").json()
    assert state["clients"] == 0
    assert state["loop_running"] is True


def _masked_text_frame(text: str) -> bytes:
    """One client-to-server WebSocket text frame (RFC 6455: masked, payload < 126 B)."""
    payload, mask = text.encode(), os.urandom(4)
    assert len(payload) < 126
    return (
        bytes([0x81, 0x80 | len(payload)])
        + mask
        + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    )


def test_a_flooding_client_that_never_reads_is_cut_off_at_once(lab_server):
    """uvicorn answers the lab's close of a flood (1008) by waiting up to 10 s for the
    client's close reply, reading and parsing everything the client sends meanwhile; a
    flooder never replies, so one client kept the web side parsing at full speed and
    STOP's answer waited (benchmarks/stop_latency.py --only ws: p99 311 ms). The lab
    closes the connection right after its close frame instead."""
    host, port = lab_server.url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        .encode()
    )  # fmt: skip
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(4096)
    assert head.startswith(b"HTTP/1.1 101")
    frame = _masked_text_frame('{"type": "command", "command": {"type": "reference", "d": 0}}')
    with contextlib.suppress(OSError):  # the server may cut us off while we still send
        sock.sendall(frame * 400)  # the burst of 40, 100 refusals, then the close: and more
    sock.settimeout(5.0)  # uvicorn alone: 10 s of close_timeout before the socket ends
    received = b""
    with contextlib.suppress(ConnectionResetError):
        while chunk := sock.recv(65536):
            received += chunk
    sock.close()
    assert b"too many messages" in received  # the close frame's reason came first
    assert httpx.get(f"{lab_server.url}/healthz").json()["ok"] is True
