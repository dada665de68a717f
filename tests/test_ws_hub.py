"""The broadcast hub in isolation: a client that stops reading cannot stall the others."""

from __future__ import annotations

import asyncio

from server.api.hub import Hub


class FakeSocket:
    def __init__(self, stuck: bool = False) -> None:
        self.stuck = stuck
        self.sent: list[str] = []
        self.closed_with: int | None = None

    async def send_text(self, text: str) -> None:
        if self.stuck:
            await asyncio.sleep(3600)
        self.sent.append(text)

    async def close(self, code: int = 1000, reason: str = "") -> None:
        self.closed_with = code


def test_slow_client_is_dropped_and_others_get_everything():
    async def run():
        hub = Hub(queue_len=5, send_timeout=0.2)
        fast, slow = FakeSocket(), FakeSocket(stuck=True)
        cf, cs = hub.add(fast, "a"), hub.add(slow, "b")
        for i in range(50):
            hub.broadcast(str(i))
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)
        return hub, fast, slow, cf, cs

    hub, fast, slow, cf, cs = asyncio.run(run())
    assert fast.sent == [str(i) for i in range(50)]
    assert cs.closed and cs not in hub.clients and hub.disconnected_slow == 1
    assert slow.closed_with == 1008
    assert cf in hub.clients


def test_full_queue_drops_the_oldest():
    async def run():
        hub = Hub(queue_len=3)
        sock = FakeSocket()
        client = hub.add(sock, "a")
        for i in range(6):  # no await: the sender has not run yet
            hub.send(client, str(i))
        await asyncio.sleep(0.05)
        return sock, client

    sock, client = asyncio.run(run())
    assert sock.sent == ["3", "4", "5"] and client.dropped == 3
