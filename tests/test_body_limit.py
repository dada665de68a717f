"""Request bodies over the limit get a 413 naming it, on the real server, never a 500.

The ``lab_server`` fixture is a real uvicorn: the limit holds for a ``Content-Length``
body (refused before it is read) and for a chunked one (counted while it is read), and
memory stays bounded: the middleware stops reading one chunk past the limit.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import httpx
import pytest

from server.api.errors import MAX_BODY_BYTES, BodyLimit
from tests.conftest import TEACHER_PASSWORD

CHUNK = 64 * 1024  # bytes per chunk of a streamed body
JSON = {"content-type": "application/json"}
LIMIT_DETAIL = "the request body is larger than the limit of 1 MiB (1048576 bytes)"


def _chunks(total: int, sent: list[int]) -> Iterator[bytes]:
    """``total`` bytes of spaces in 64 KiB chunks, each counted in ``sent`` as it goes."""
    for _ in range(total // CHUNK):
        sent.append(CHUNK)
        yield b" " * CHUNK


def _padded(size: int) -> bytes:
    """A valid reference command, padded with spaces to exactly ``size`` bytes."""
    body = b'{"d": 0.0}'
    return body + b" " * (size - len(body))


def _assert_413(r: httpx.Response, limit: int = MAX_BODY_BYTES) -> None:
    assert r.status_code == 413, r.text
    assert r.headers["content-type"] == "application/json"
    assert r.json()["max_bytes"] == limit


@pytest.mark.parametrize(
    ("method", "path"),
    [("PUT", "/api/reference"), ("POST", "/api/presets/import"), ("GET", "/api/state")],
)
def test_a_body_with_a_content_length_over_1_mib_gets_413(lab_server, method, path):
    """Also where the route would answer without reading it (no token, a GET)."""
    with lab_server.client() as http:
        over = http.request(method, path, content=_padded(MAX_BODY_BYTES + 1), headers=JSON)
        health = http.get("/healthz")
    _assert_413(over)
    assert over.json()["detail"] == LIMIT_DETAIL
    assert health.json()["ok"] is True  # the server goes on


def test_a_body_of_exactly_the_limit_reaches_the_route(lab_server):
    with lab_server.client() as http:
        r = http.put("/api/reference", content=_padded(MAX_BODY_BYTES), headers=JSON)
    assert r.status_code == 401  # parsed, then refused for the missing token: not 413
    assert r.json()["detail"].startswith("commands need a token")


@pytest.mark.parametrize(
    ("method", "path"),
    [("PUT", "/api/reference"), ("POST", "/api/login"), ("PUT", "/api/presets/x")],
)
def test_a_chunked_body_over_the_limit_gets_413(lab_server, method, path):
    sent: list[int] = []
    with lab_server.client() as http:
        r = http.request(method, path, content=_chunks(64 * MAX_BODY_BYTES, sent))
        assert "content-length" not in r.request.headers  # sent chunked
        again = http.get("/healthz")
    _assert_413(r)
    assert sum(sent) < 64 * MAX_BODY_BYTES  # refused while the client was still sending
    assert again.json()["ok"] is True


def test_a_preset_import_over_64_kib_gets_413(lab_server):
    with lab_server.client() as http:
        login = http.post("/api/login", json={"password": TEACHER_PASSWORD})
        teacher = {"Authorization": f"Bearer {login.json()['token']}"}
        toml = b'name = "big"\n' + b"# padding\n" * 7000  # 70 kB of comments
        r = http.post("/api/presets/import", content=toml, headers=teacher)
        http.delete("/api/login", headers=teacher)
    _assert_413(r, 64 * 1024)
    assert r.json()["detail"] == "the request body is larger than the limit of 64 KiB (65536 bytes)"
    assert "big" not in lab_server.app.state.lab.store.presets


def test_the_middleware_reads_at_most_one_chunk_past_the_limit():
    """An endless chunked body: reading stops after limit/chunk + 1 chunks, no app call."""
    received, sent = [], []

    async def receive() -> dict:
        received.append(CHUNK)
        return {"type": "http.request", "body": b" " * CHUNK, "more_body": True}

    async def send(message: dict) -> None:
        sent.append(message)

    async def app(scope, receive, send) -> None:
        raise AssertionError("the app must not run")

    scope = {"type": "http", "method": "PUT", "path": "/", "headers": []}
    asyncio.run(BodyLimit(app, 10 * CHUNK)(scope, receive, send))
    assert len(received) == 11
    assert sent[0]["status"] == 413 and (b"connection", b"close") in sent[0]["headers"]


def test_a_body_under_the_limit_reaches_the_app_whole():
    """Chunks are joined into one message; a disconnect after it is passed on."""
    messages = iter(
        [
            {"type": "http.request", "body": b'{"d":', "more_body": True},
            {"type": "http.request", "body": b" 0.0}", "more_body": False},
            {"type": "http.disconnect"},
        ]
    )
    seen = []

    async def receive() -> dict:
        return next(messages)

    async def app(scope, receive, send) -> None:
        seen.extend([await receive(), await receive()])

    scope = {"type": "http", "method": "PUT", "path": "/", "headers": []}
    asyncio.run(BodyLimit(app, 100)(scope, receive, None))
    assert seen == [
        {"type": "http.request", "body": b'{"d": 0.0}', "more_body": False},
        {"type": "http.disconnect"},
    ]
