"""The viser port as an anonymous client on the network would use it (issue 15, findings
1 and 6): raw viser messages over a real WebSocket to a 3D view.

Uploads and share-link requests reach no handler (on a ``Scene`` in this process, whose
state the test reads; the view has no GUI inputs since issue 14 moved its replay to the
lab page, see ``test_view_replay.py``). On the lab server's
own 3D view (its child process): a message over 64 KiB closes only that connection, and
a connection beyond ``MAX_VIEWERS`` is closed while the first ones are still served.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Iterator

import msgspec
import pytest
import viser
import websockets

from server.viz import MAX_VIEWERS, VISER_MAX_MESSAGE, Scene
from tests.conftest import LabServer

_CAMERA = msgspec.msgpack.encode(
    {"type": "ViewerCameraMessage", "wxyz": (1, 0, 0, 0), "position": (0.3, -0.3, 0.2),
     "fov": 1.0, "near": 0.01, "far": 10.0, "image_height": 480, "image_width": 640,
     "look_at": (0, 0, 0), "up_direction": (0, 0, 1)}
)  # fmt: skip


async def _send(scene, messages: list[bytes]) -> None:
    """Connect as a viser client, wait until viser has registered it, send ``messages``."""
    url = f"ws://127.0.0.1:{scene.port}"
    known = set(scene.server.get_clients())
    async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"]) as ws:
        await ws.send(_CAMERA)  # viser counts a client as connected from its first camera
        end = time.monotonic() + 10
        while set(scene.server.get_clients()) <= known and time.monotonic() < end:
            await asyncio.sleep(0.02)
        for m in messages:
            await ws.send(m)
        await asyncio.sleep(0.5)  # let the server read them before we leave


@pytest.fixture(scope="module")
def scene(lab_server: LabServer) -> Iterator[Scene]:
    """A 3D view in this process, on a free port, listing the lab server's recordings."""
    view = Scene("127.0.0.1", 0, recordings=lab_server.data_dir / "recordings")
    yield view
    view.close()


def test_uploads_and_share_requests_reach_no_handler(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    shares: list[str] = []
    monkeypatch.setattr(scene.server, "request_share_url", lambda *a, **k: shares.append("x"))
    slider = "any-gui-element"  # the view has no GUI inputs (test_view_replay.py)
    start = {"type": "FileTransferStartUpload", "source_component_uuid": slider,
             "transfer_uuid": "t1", "filename": "big.bin", "mime_type": "application/x",
             "part_count": 50, "size_bytes": 50 * 60_000}  # fmt: skip
    parts = [
        {
            "type": "FileTransferPart",
            "source_component_uuid": slider,
            "transfer_uuid": "t1",
            "part_index": i,
            "content": b"\0" * 60_000,
        }
        for i in range(50)
    ]
    share = [{"type": "ShareUrlRequest"}, {"type": "ShareUrlDisconnect"}]
    asyncio.run(_send(scene, [msgspec.msgpack.encode(m) for m in (start, *parts, *share)]))
    assert scene.server.gui._current_file_upload_states == {}
    assert shares == []


def test_a_message_over_the_limit_closes_only_that_connection(lab_server: LabServer) -> None:
    async def run() -> tuple[int | None, int | None]:
        url = f"ws://127.0.0.1:{lab_server.viser_port}"
        protocols = [f"viser-v{viser.__version__}"]
        async with (
            websockets.connect(url, subprotocols=protocols) as bystander,
            websockets.connect(url, subprotocols=protocols, max_size=None) as big,
        ):
            await big.send(b"\0" * (VISER_MAX_MESSAGE + 1))  # its first message
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await asyncio.wait_for(big.recv(), 5)
            pong = await bystander.ping()  # the other viewer's connection is still served
            await asyncio.wait_for(pong, 5)
            return big.close_code, bystander.close_code

    assert asyncio.run(run()) == (1009, None)


def test_a_connection_beyond_the_cap_is_closed_while_the_first_answers(
    lab_server: LabServer,
) -> None:
    async def run() -> tuple[int | None, list[int | None]]:
        url = f"ws://127.0.0.1:{lab_server.viser_port}"
        # max_queue=None: a viewer that reads nothing still reads the pong
        options = {"subprotocols": [f"viser-v{viser.__version__}"], "max_queue": None}
        await asyncio.sleep(1.0)  # viser has let go of the connections of the tests before
        async with contextlib.AsyncExitStack() as stack:
            viewers = [
                await stack.enter_async_context(websockets.connect(url, **options))
                for _ in range(MAX_VIEWERS)
            ]
            extra = await stack.enter_async_context(websockets.connect(url, **options))
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await asyncio.wait_for(extra.recv(), 10)
            await asyncio.wait_for(await viewers[0].ping(), 5)  # the first is still served
            return extra.close_code, [v.close_code for v in viewers]

    extra, viewers = asyncio.run(run())
    assert extra == 1013  # try again later
    assert viewers == [None] * MAX_VIEWERS
