"""The 3D view's own process (issue 15, "STOP always works"): viser listens in a child of
the web process at a lower CPU priority, shows the loop live, ends when the web process
is killed, and a failure at its start is raised in the web process."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from pathlib import Path

import httpx
import msgspec
import pytest
import viser
import websockets

from server.scene_process import MAX_VIEWERS, NICENESS, TRAIL_LENGTH, SceneProcess, merge
from tests.conftest import LabServer
from tests.test_faults_process import _free_port, _serve


def _listener(port: int) -> int | None:
    """The pid of the process that listens on TCP ``port`` (read from /proc)."""
    sockets = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == "0A":  # LISTEN
                sockets.add(f"socket:[{fields[9]}]")
    for fd in Path("/proc").glob("[0-9]*/fd/*"):
        with contextlib.suppress(OSError):
            if os.readlink(fd) in sockets:
                return int(fd.parts[2])
    return None


def _ended(pid: int) -> bool:
    """The process is gone (or a zombie its new parent has not reaped yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_the_3d_view_listens_in_a_child_at_a_lower_priority_and_shows_the_loop(
    lab_server: LabServer,
) -> None:
    scene = lab_server.app.state.lab.scene
    assert scene.pid != os.getpid()
    assert _listener(lab_server.viser_port) == scene.pid
    ours = os.getpriority(os.PRIO_PROCESS, 0)
    assert os.getpriority(os.PRIO_PROCESS, scene.pid) == min(19, ours + NICENESS)

    async def frames(seconds: float) -> int:
        camera = msgspec.msgpack.encode(
            {"type": "ViewerCameraMessage", "wxyz": (1, 0, 0, 0), "position": (0.3, 0, 0.2),
             "fov": 1.0, "near": 0.01, "far": 10.0, "image_height": 480, "image_width": 640,
             "look_at": (0, 0, 0), "up_direction": (0, 0, 1)}
        )  # fmt: skip
        url = f"ws://127.0.0.1:{lab_server.viser_port}"
        async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"]) as ws:
            await ws.send(camera)
            count, end = 0, time.monotonic() + seconds
            with contextlib.suppress(TimeoutError):
                while time.monotonic() < end:
                    await asyncio.wait_for(ws.recv(), max(0.01, end - time.monotonic()))
                    count += 1
            return count

    with lab_server.client() as http:  # the ball rolls to a new reference: the view follows
        auth = {"Authorization": f"Bearer {http.post('/api/driver', json={}).json()['token']}"}
        assert http.put("/api/reference", json={"d": 0.03}, headers=auth).status_code == 200
        try:
            assert asyncio.run(frames(2.0)) >= 10
        finally:
            http.put("/api/reference", json={"d": 0.0}, headers=auth)
            http.delete("/api/driver", headers=auth)


def test_killing_the_web_process_ends_the_3d_view_process(tmp_path: Path) -> None:
    port = _free_port()
    proc = _serve(tmp_path / "data", port)
    try:
        url = f"http://127.0.0.1:{port}/api/state"
        end = time.monotonic() + 60
        state = httpx.get(url, timeout=5).json()
        while state["viser_port"] is None and time.monotonic() < end:
            time.sleep(0.2)
            state = httpx.get(url, timeout=5).json()
        assert state["viser_note"] == ""
        viewer = _listener(state["viser_port"])
        assert viewer is not None and viewer != proc.pid
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(15)
    end = time.monotonic() + 10  # it checks for its parent every 0.5 s, at a low priority
    while not _ended(viewer) and time.monotonic() < end:
        time.sleep(0.05)
    assert _ended(viewer)


def test_a_failure_at_its_start_is_raised_in_the_web_process() -> None:
    with pytest.raises(RuntimeError, match="d1"):
        SceneProcess("127.0.0.1", 0, params=object())  # no beam to draw


def test_a_feed_message_that_did_not_fit_is_merged_into_the_next() -> None:
    """The newest sample and plan win, the trails join, at most ``TRAIL_LENGTH`` points."""
    trail = [(0.001 * i, 0.0) for i in range(TRAIL_LENGTH)]
    older = {"plan": [[0.0, 0.1]], "sample": {"theta": 0.1}, "trail": trail}
    assert merge(older, {"sample": {"theta": 0.2}, "trail": [(1.0, 1.0)]}) == {
        "plan": [[0.0, 0.1]], "sample": {"theta": 0.2}, "trail": [*trail[1:], (1.0, 1.0)]
    }  # fmt: skip
    assert merge(older, {"plan": None})["plan"] is None  # a hidden plan stays hidden


def test_merged_page_replays_keep_each_pages_newest_of_the_last_max_viewers() -> None:
    """A page's replay time is not lost behind another page's: each page keeps its newest,
    and a flood of page ids keeps only the ``MAX_VIEWERS`` that asked last."""
    older = {"views": {"a" * 32: ("run", 1.0), "b" * 32: ("run", 2.0)}}
    merged = merge(older, {"views": {"a" * 32: ("run", 1.5)}, "sample": {"theta": 0.0}})
    assert merged["views"] == {"a" * 32: ("run", 1.5), "b" * 32: ("run", 2.0)}
    flood = {"views": {f"{i:032x}": (None, 0.0) for i in range(3 * MAX_VIEWERS)}}
    assert list(merge(older, flood)["views"]) == list(flood["views"])[-MAX_VIEWERS:]
