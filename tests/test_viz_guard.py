"""The viser port as an anonymous client on the network would use it (issue 15, findings
1 and 6): raw viser messages over a real WebSocket to a 3D view.

A time slider at -1e308 and 1500 Play presses start at most one worker thread and leave
the slider within the recording; a dropdown value that is no recording is refused;
uploads and share-link requests reach no handler (these on a ``Scene`` in this process,
whose state the tests read, listing the lab server's recordings). On the lab server's
own 3D view (its child process): a message over 64 KiB closes only that connection, and
a connection beyond ``MAX_VIEWERS`` is closed while the first ones are still served.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Iterator

import httpx
import msgspec
import pytest
import viser
import websockets

from server.viz import MAX_VIEWERS, VISER_MAX_MESSAGE, Scene
from tests.conftest import LabServer

_PRESSES = 1500
_VISER_POOL = 32  # viser's ThreadPoolExecutor for GUI callbacks (viser/_viser.py)
_CAMERA = msgspec.msgpack.encode(
    {"type": "ViewerCameraMessage", "wxyz": (1, 0, 0, 0), "position": (0.3, -0.3, 0.2),
     "fov": 1.0, "near": 0.01, "far": 10.0, "image_height": 480, "image_width": 640,
     "look_at": (0, 0, 0), "up_direction": (0, 0, 1)}
)  # fmt: skip


def _wait(predicate, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.02)
    return predicate()


def _handle(scene, label: str):
    return next(
        h for h in scene.server.gui._gui_input_handle_from_uuid.values() if h.label == label
    )


def _update(uuid: str, **updates) -> bytes:
    return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})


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


@pytest.fixture(scope="module")
def recording(lab_server: LabServer) -> str:
    with httpx.Client(base_url=lab_server.url, timeout=10) as http:
        auth = {"Authorization": f"Bearer {http.post('/api/driver', json={}).json()['token']}"}
        rec_id = http.post("/api/recordings", json={"name": "replay"}, headers=auth).json()["id"]
        time.sleep(1.0)
        http.post("/api/recordings/stop", headers=auth)
        http.delete("/api/driver", headers=auth)
    return rec_id


def test_a_hostile_slider_and_a_play_flood_cost_one_thread(scene: Scene, recording: str) -> None:
    pick, slider = scene._pick, scene._slider
    play = _handle(scene, "Play")
    threads_before = threading.active_count()
    asyncio.run(_send(scene, [_update(pick._impl.uuid, value=recording)]))
    assert _wait(lambda: scene._replay is not None)
    messages = [
        _update(slider._impl.uuid, value=-1e308),
        *[_update(play._impl.uuid, value=True) for _ in range(_PRESSES)],
    ]
    asyncio.run(_send(scene, messages))
    duration = float(scene._replay["t"][-1])
    assert 0.5 < duration < 5.0
    workers = [t for t in threading.enumerate() if t.name == "viz-replay"]
    assert len(workers) == 1  # one worker, however many presses
    # besides it only viser's own callback pool (32 threads at most), not one per press
    assert threading.active_count() <= threads_before + 1 + _VISER_POOL
    assert 0.0 <= slider.value <= duration  # never -1e308: clamped, then played from 0
    assert _wait(lambda: slider.value >= duration - 0.05, 30)  # played to the end
    for hostile in (float("nan"), float("inf"), 1e308, -5.0):
        asyncio.run(_send(scene, [_update(slider._impl.uuid, value=hostile)]))
        assert _wait(lambda: 0.0 <= slider.value <= duration)
    assert [t.name for t in threading.enumerate()].count("viz-replay") == 1
    asyncio.run(_send(scene, [_update(pick._impl.uuid, value="(none)")]))
    assert _wait(lambda: scene._replay is None)


def test_a_dropdown_value_that_is_no_recording_is_refused(scene: Scene, recording: str) -> None:
    for hostile in ("../../etc/passwd", "x" * 5000):
        asyncio.run(_send(scene, [_update(scene._pick._impl.uuid, value=hostile)]))
        assert _wait(lambda: scene._pick.value == "(none)")
        assert scene._replay is None


def test_uploads_and_share_requests_reach_no_handler(
    scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    shares: list[str] = []
    monkeypatch.setattr(scene.server, "request_share_url", lambda *a, **k: shares.append("x"))
    slider = scene._slider._impl.uuid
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
