"""Limits that keep the web side answering (and STOP with it) under floods and tricks.

- :func:`guarded_h11`: uvicorn's HTTP protocol with two limits uvicorn lacks: open
  connections per client address, and a deadline for a request to arrive whole
  (uvicorn times out idle keep-alive connections only after a response, so a client
  that sends half a request line, or a byte every few seconds, holds a socket forever).
- :class:`Buckets`: per-client token buckets (REST command rate limit).
- :class:`RequestGuard`: ASGI middleware that refuses cross-site state-changing
  requests (an ``Origin`` not ours, ``Sec-Fetch-Site: cross-site``) and token-less bodies
  that are not JSON (what a foreign page's form can send without a CORS preflight), and
  rate-limits state-changing requests per client address; STOP is exempt from the rate
  limit (it is always allowed, and safe).
- :func:`default_allowed_hosts`: the host names a request may name (DNS rebinding).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections import OrderedDict
from typing import Any
from urllib.parse import urlsplit

import h11
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

#: a browser needs about 7 (6 HTTP + the WebSocket); a class behind one NAT address, 30 times that
MAX_CONNECTIONS_PER_CLIENT = 256
REQUEST_TIMEOUT = 10.0  # s for a request (line, headers and body) to arrive whole
COMMAND_RATE = 30.0  # state-changing requests per second per client address, on average
STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_EXEMPT = ("/api/stop",)  # STOP: always allowed, never limited
_TOML_BODY = ("/api/presets/import",)  # a preset file's text; the route needs the teacher


#: The close code of a WebSocket the lab refuses to serve on (flood, cross-origin, slow).
POLICY_CLOSE = 1008


class ImpatientWebSockets(WebSocketsSansIOProtocol):
    """uvicorn's WebSocket protocol (``ws=``), except that a connection the lab closes
    for its policy (:data:`POLICY_CLOSE`: a flood, a foreign origin, a client that does
    not read) is closed at once after the close frame. uvicorn waits up to 10 s for the
    client's reply and meanwhile reads and parses everything it sends: a flooding client
    that never reads kept the web side parsing at full speed (64 % of a core for one
    client) and STOP's answer waited behind it (p99 311 ms)."""

    async def send(self, message: Any) -> None:  # type: ignore[override]
        await super().send(message)
        closing = message.get("type") == "websocket.close"
        if closing and message.get("code") == POLICY_CLOSE and not self.transport.is_closing():
            self.transport.close()  # the close frame is flushed first; nothing more is read


def guarded_h11(
    max_per_client: int = MAX_CONNECTIONS_PER_CLIENT, request_timeout: float = REQUEST_TIMEOUT
) -> type[H11Protocol]:
    """An ``H11Protocol`` class (uvicorn's ``http=``) with its own per-client counts."""
    open_by_client: dict[str, set[asyncio.Transport]] = {}

    class GuardedH11Protocol(H11Protocol):
        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            peer = transport.get_extra_info("peername")
            host = peer[0] if isinstance(peer, tuple) else "?"
            mine = {t for t in open_by_client.get(host, ()) if not t.is_closing()}
            if len(mine) >= max_per_client:  # refused before any byte is read
                transport.abort()
                return
            mine.add(transport)
            open_by_client[host] = mine
            super().connection_made(transport)
            self._arm_request_deadline()

        def connection_lost(self, exc: Exception | None) -> None:
            if self.transport is None:  # refused in connection_made
                return
            super().connection_lost(exc)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm_request_deadline()  # the next request on this connection, too

        def _arm_request_deadline(self) -> None:
            self.loop.call_later(request_timeout, self._request_deadline)

        def _request_deadline(self) -> None:
            """Close the connection if a request is still arriving (head or body)."""
            transport = self.transport
            if transport.is_closing() or transport.get_protocol() is not self:
                return  # closed, or upgraded to a WebSocket (which has its own pings)
            state = self.conn.their_state
            receiving = state is h11.SEND_BODY or (
                state is h11.IDLE and bool(self.conn.trailing_data[0])
            )
            if receiving or (state is h11.IDLE and self.cycle is None):
                transport.close()  # half a request, a dripping body, or nothing at all

    return GuardedH11Protocol


class Buckets:
    """Token buckets per key: ``rate`` per second on average, bursts of two seconds'
    worth; at most ``max_keys`` keys are kept (the longest unused are forgotten)."""

    def __init__(self, rate: float, max_keys: int = 4096) -> None:
        self.rate, self.burst, self.max_keys = rate, 2.0 * rate, max_keys
        self._state: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def take(self, key: str, now: float | None = None) -> float:
        """Spend one token: 0 if allowed, else the seconds until one is available."""
        now = time.monotonic() if now is None else now
        tokens, stamp = self._state.pop(key, (self.burst, now))
        tokens = min(self.burst, tokens + (now - stamp) * self.rate)
        wait = 0.0 if tokens >= 1.0 else (1.0 - tokens) / self.rate
        self._state[key] = (tokens - 1.0 if wait == 0.0 else tokens, now)
        while len(self._state) > self.max_keys:
            self._state.popitem(last=False)
        return wait


def _origin_allowed(origin: str, host_header: str, allowed: list[str]) -> bool:
    """An ``Origin`` is ours if its host is allowed and its port is the request's."""
    parts = urlsplit(origin)
    want = urlsplit(f"//{host_header}")
    try:
        return (
            parts.scheme in ("http", "https")
            and _host_allowed(parts.hostname or "", allowed)
            and (parts.port or _default_port(parts.scheme)) == (want.port or 80)
        )
    except ValueError:  # a port that is not a number
        return False


def _default_port(scheme: str) -> int:
    return 443 if scheme == "https" else 80


def _host_allowed(host: str, allowed: list[str]) -> bool:
    host = host.lower().strip("[]")
    for pattern in allowed:
        pattern = pattern.lower().strip("[]")
        if pattern == "*" or host == pattern:
            return True
        if pattern.startswith("*.") and host.endswith(pattern[1:]):
            return True
    return False


def origin_allowed(origin: str | None, host_header: str | None, allowed: list[str]) -> bool:
    """True for no ``Origin`` (not a browser) or one of this server's own origins."""
    if origin is None:
        return True
    return _origin_allowed(origin, host_header or "", allowed)


class RequestGuard:
    """ASGI middleware for HTTP: cross-site state-changing requests get 403, a body
    that is not JSON 415, more commands than the client's rate 429."""

    def __init__(self, app: ASGIApp, allowed_hosts: list[str], buckets: Buckets) -> None:
        self.app = app
        self.allowed_hosts = allowed_hosts
        self.buckets = buckets

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in STATE_CHANGING:
            await self.app(scope, receive, send)
            return
        refusal = self.check(scope)
        if refusal is not None:
            await refusal(scope, receive, send)
            return
        await self.app(scope, receive, send)

    def check(self, scope: Scope) -> JSONResponse | None:
        """The refusal of a state-changing request, or None to let it through."""
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
        path = scope["path"]
        cross_site = headers.get("sec-fetch-site") == "cross-site"
        if cross_site or not origin_allowed(
            headers.get("origin"), headers.get("host"), self.allowed_hosts
        ):
            return JSONResponse(
                {"detail": "cross-site request refused: open the lab's own page to do this"},
                403,
            )
        has_body = headers.get("content-length", "0") != "0" or "transfer-encoding" in headers
        content_type = headers.get("content-type", "").split(";")[0].strip().lower()
        # a token (Authorization) is a header no cross-site form or simple fetch can send
        json_needed = "authorization" not in headers and path not in _TOML_BODY
        if has_body and content_type != "application/json" and json_needed:
            return JSONResponse(
                {"detail": f"content-type: must be application/json, got {content_type or 'none'}"},
                415,
            )
        if path in _EXEMPT:
            return None
        client = scope.get("client")
        wait = self.buckets.take(client[0] if client else "?")
        if wait > 0.0:
            return JSONResponse(
                {"detail": f"too many requests from this address; try again in {wait:.1f} s"},
                429,
                headers={"Retry-After": str(max(1, round(wait)))},
            )
        return None


def lan_address() -> str:
    """This machine's address on the local network (no packet is sent)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))
            return s.getsockname()[0]
        except OSError:
            return "127.0.0.1"


def default_allowed_hosts(extra: list[str] | None = None) -> list[str]:
    """localhost, this machine's names and addresses, plus ``extra`` (no DNS query
    beyond this machine's own name)."""
    host = socket.gethostname()
    names = {"localhost", "127.0.0.1", "::1", host, f"{host}.local", lan_address()}
    with contextlib.suppress(OSError):
        names.add(socket.getfqdn())
        names.update(str(info[4][0]) for info in socket.getaddrinfo(host, None))
    return sorted(n for n in names | set(extra or []) if n)
