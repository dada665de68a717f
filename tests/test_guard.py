"""The web side bounded and not tricked (issue 15, findings 2, 3, 4 and 7), on a real
server over loopback. A second "machine" is a second loopback address (127.0.0.2 and
up: Linux routes all of 127/8 to lo), so per-client limits can be seen from one host.
"""

from __future__ import annotations

import asyncio
import select
import socket
import time

import httpx
import pytest
import websockets

from server.api.guard import (
    COMMAND_RATE,
    MAX_CONNECTIONS_PER_CLIENT,
    REQUEST_TIMEOUT,
    Buckets,
    default_allowed_hosts,
    origin_allowed,
)
from tests.conftest import TEACHER_PASSWORD, LabServer

_MANY = httpx.Limits(max_connections=200)  # every request of a flood at once


def _port(lab_server: LabServer) -> int:
    return int(lab_server.url.rsplit(":", 1)[1])


def _client(lab_server: LabServer, address: str) -> httpx.Client:
    transport = httpx.HTTPTransport(local_address=address)
    return httpx.Client(base_url=lab_server.url, transport=transport, timeout=10)


def _closed(sock: socket.socket, timeout: float) -> bool:
    """True if the server closed ``sock`` (EOF or reset) within ``timeout`` s."""
    sock.settimeout(timeout)
    try:
        return sock.recv(1024) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def test_idle_and_dripping_connections_are_bounded_and_stop_still_answers(
    lab_server: LabServer,
) -> None:
    flood = MAX_CONNECTIONS_PER_CLIENT + 50
    socks = []
    try:
        for _ in range(flood):  # a request line and a Host header, then nothing more
            s = socket.create_connection(("127.0.0.1", _port(lab_server)), 5, ("127.0.0.2", 0))
            s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n")
            socks.append(s)
        readable: list[socket.socket] = []  # the server sends these nothing but an EOF
        end = time.monotonic() + 5.0
        while len(readable) < flood - MAX_CONNECTIONS_PER_CLIENT and time.monotonic() < end:
            rest = [s for s in socks if s not in readable]
            readable += select.select(rest, [], [], 0.5)[0]
        assert all(_closed(s, 1.0) for s in readable)
        assert len(readable) == flood - MAX_CONNECTIONS_PER_CLIENT  # over the cap: closed
        held = [s for s in socks if s not in readable]
        drip = socket.create_connection(("127.0.0.1", _port(lab_server)), 5, ("127.0.0.2", 0))
        with _client(lab_server, "127.0.0.1") as http:  # another machine is not affected
            stop = http.post("/api/stop", json={"reason": "idle flood"})
            assert stop.status_code == 200 and stop.json()["result"]["mode"] == "stop"
        for _ in range(int(REQUEST_TIMEOUT / 2) + 2):  # one byte every 2 s
            try:
                drip.sendall(b"G")
            except OSError:
                break
            if _closed(drip, 2.0):
                break
        else:
            pytest.fail("a connection dripping a byte every 2 s was never closed")
        assert all(_closed(s, REQUEST_TIMEOUT + 5) for s in held)  # unfinished: closed
    finally:
        for s in socks:
            s.close()
    with _client(lab_server, "127.0.0.2") as http:  # and the address may connect again
        assert http.get("/api/state").status_code == 200


def test_commands_are_rate_limited_per_address_but_stop_is_not(lab_server: LabServer) -> None:
    async def flood() -> tuple[list[httpx.Response], float, int, int]:
        transport = httpx.AsyncHTTPTransport(local_address="127.0.0.3", limits=_MANY)
        async with httpx.AsyncClient(
            base_url=lab_server.url, transport=transport, timeout=30
        ) as http:
            many = (
                http.put("/api/reference", json={"d": 0.01}) for _ in range(int(4 * COMMAND_RATE))
            )
            start = time.monotonic()
            answers = await asyncio.gather(*many)  # all at once: more than two seconds' worth
            elapsed = time.monotonic() - start
            stop = await http.post("/api/stop", json={})  # never limited
        other = httpx.AsyncHTTPTransport(local_address="127.0.0.4")
        async with httpx.AsyncClient(base_url=lab_server.url, transport=other, timeout=30) as http:
            elsewhere = await http.put("/api/reference", json={"d": 0.0})
        return answers, elapsed, stop.status_code, elsewhere.status_code

    answers, elapsed, stop, elsewhere = asyncio.run(flood())
    codes = [a.status_code for a in answers]
    assert set(codes) == {401, 429}
    assert codes.count(401) <= 2 * COMMAND_RATE + COMMAND_RATE * elapsed + 1  # burst + refill
    limited = next(a for a in answers if a.status_code == 429)
    assert "too many requests" in limited.json()["detail"]
    assert int(limited.headers["retry-after"]) >= 1
    assert stop == 200
    assert elsewhere == 401  # another address has its own budget: refused for its token only


def test_the_buckets_refill_at_their_rate() -> None:
    buckets = Buckets(10.0)
    assert [buckets.take("a", now=0.0) for _ in range(20)] == [0.0] * 20  # a 2 s burst
    assert buckets.take("a", now=0.0) == pytest.approx(0.1)
    assert buckets.take("b", now=0.0) == 0.0  # per key
    assert buckets.take("a", now=0.5) == 0.0  # 5 tokens back


def test_a_foreign_host_name_is_refused_dns_rebinding(lab_server: LabServer) -> None:
    port = _port(lab_server)
    rebind = f"rebind.attacker.test:{port}"
    r = httpx.get(f"{lab_server.url}/api/state", headers={"Host": rebind})
    assert r.status_code == 400
    token = httpx.post(f"{lab_server.url}/api/driver", headers={"Host": rebind})
    assert token.status_code == 400 and lab_server.state()["driver"] is None

    async def ws() -> None:
        url = lab_server.url.replace("http", "ws") + "/ws"
        async with websockets.connect(
            url, origin=f"http://{rebind}", additional_headers={"Host": rebind}
        ):
            pass

    with pytest.raises(websockets.exceptions.InvalidStatus) as exc:
        asyncio.run(ws())
    assert exc.value.response.status_code in (400, 403)


def test_a_cross_site_form_post_cannot_take_the_lease(lab_server: LabServer) -> None:
    url = lab_server.url
    forged = {"Origin": "http://evil.example", "Content-Type": "text/plain"}
    r = httpx.post(f"{url}/api/driver", headers=forged, content=b"x=1")
    assert r.status_code == 403 and "cross-site" in r.json()["detail"]
    fetch = httpx.post(f"{url}/api/driver", headers={"Sec-Fetch-Site": "cross-site"})
    assert fetch.status_code == 403  # a no-cors fetch without a body
    plain = httpx.post(f"{url}/api/login", headers={"Content-Type": "text/plain"},
                       content=b'{"password": "x"}')  # fmt: skip
    assert plain.status_code == 415 and "content-type" in plain.json()["detail"]
    assert lab_server.state()["driver"] is None
    own = httpx.post(f"{url}/api/driver", json={}, headers={"Origin": url})  # our own page
    assert own.status_code == 200
    auth = {"Authorization": f"Bearer {own.json()['token']}"}
    assert httpx.delete(f"{url}/api/driver", headers=auth).json()["released"] is True


def test_x_forwarded_for_is_not_trusted_by_default(lab_server: LabServer) -> None:
    with _client(lab_server, "127.0.0.5") as http:
        lease = http.post("/api/driver", json={}, headers={"X-Forwarded-For": "6.6.6.6"})
        assert lab_server.state()["driver"] == {"owner": "a student at 127.0.0.5"}
        http.delete("/api/driver", headers={"Authorization": f"Bearer {lease.json()['token']}"})
        codes = [
            http.post(
                "/api/login",
                json={"password": f"guess{i}"},
                headers={"X-Forwarded-For": f"10.0.0.{i}"},
            ).status_code
            for i in range(6)
        ]
        assert codes == [401] * 5 + [429]  # a new forwarded address does not reset it


def test_the_default_host_list_and_origin_rules() -> None:
    hosts = default_allowed_hosts(["pi.example"])
    assert {"localhost", "127.0.0.1", "::1", socket.gethostname(), "pi.example"} <= set(hosts)
    assert origin_allowed(None, "127.0.0.1:8000", hosts)  # not a browser
    assert origin_allowed("http://localhost:8000", "127.0.0.1:8000", hosts)
    assert origin_allowed("http://pi.example:8000", "pi.example:8000", hosts)
    for bad in ("http://evil.example:8000", "null", "http://localhost:9", "http://localhost",
                "ftp://localhost:8000", "http://localhost:x"):  # fmt: skip
        assert not origin_allowed(bad, "127.0.0.1:8000", hosts), bad


def test_concurrent_wrong_logins_are_counted_before_the_slow_check(lab_server: LabServer) -> None:
    async def run() -> list[int]:
        transport = httpx.AsyncHTTPTransport(local_address="127.0.0.6")
        async with httpx.AsyncClient(base_url=lab_server.url, transport=transport,
                                     timeout=30) as http:  # fmt: skip
            answers = await asyncio.gather(
                *(http.post("/api/login", json={"password": f"no{i}"}) for i in range(40))
            )
            right = await http.post("/api/login", json={"password": TEACHER_PASSWORD})
        return [a.status_code for a in answers] + [right.status_code]

    codes = asyncio.run(run())
    assert codes[:-1].count(401) == 5 and codes[:-1].count(429) == 35
    assert codes[-1] == 429  # locked out, even with the right password
