"""WebSocket fan-out that a slow client cannot stall.

Each client has a bounded queue and its own sender task. The producer serialises a
message once and only appends it to every queue; a full queue drops its oldest message.
A send that takes longer than ``send_timeout`` means the client stopped reading: it is
disconnected, and the others never wait for it.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from dataclasses import dataclass, field

from starlette.websockets import WebSocket

from server.api.guard import POLICY_CLOSE


@dataclass(eq=False)
class Client:
    ws: WebSocket
    address: str
    queue: deque[str]
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    token: str | None = None
    dropped: int = 0  # messages dropped because the queue was full
    task: asyncio.Task | None = None
    closed: bool = False


class Hub:
    """The set of connected WebSocket clients."""

    def __init__(self, queue_len: int = 90, send_timeout: float = 2.0) -> None:
        self.queue_len = queue_len
        self.send_timeout = send_timeout
        self.clients: set[Client] = set()
        self.disconnected_slow = 0  # clients dropped for not reading

    def add(self, ws: WebSocket, address: str) -> Client:
        client = Client(ws, address, deque(maxlen=self.queue_len))
        client.task = asyncio.get_running_loop().create_task(self._sender(client))
        self.clients.add(client)
        return client

    async def remove(self, client: Client) -> None:
        client.closed = True
        self.clients.discard(client)
        if client.task is not None and client.task is not asyncio.current_task():
            client.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await client.task

    def send(self, client: Client, text: str) -> None:
        """Queue ``text`` for one client (drops its oldest message when full)."""
        if client.closed:
            return
        if len(client.queue) == client.queue.maxlen:
            client.dropped += 1
        client.queue.append(text)
        client.wake.set()

    def broadcast(self, text: str) -> None:
        for client in list(self.clients):
            self.send(client, text)

    async def _sender(self, client: Client) -> None:
        try:
            while not client.closed:
                await client.wake.wait()
                client.wake.clear()
                while client.queue:
                    text = client.queue.popleft()
                    await asyncio.wait_for(client.ws.send_text(text), self.send_timeout)
        except TimeoutError:
            self.disconnected_slow += 1
            client.closed = True
            self.clients.discard(client)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.ws.close(POLICY_CLOSE, "client too slow"), 1.0)
        except Exception:  # the connection is gone; the receive side cleans up
            client.closed = True
