"""A lab page's replay moves its own 3D view, no one else's (issue 14).

On a :class:`server.viz.Scene` in this process: two viewers connect as a lab page's view
does (a WebSocket at ``/viewer/<id>``); the replay asked for one shows the recording's
beam angle there while the other, and a viewer without an id, stay live. Through the
lab server: ``PUT /api/view/replay`` refuses what it cannot take with a 422 naming the
field, an unknown recording with a 404, and a good request reaches the 3D view.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgspec
import pytest
import viser
import websockets

from server.viz import Scene

VIEWER_A, VIEWER_B = "a" * 32, "b" * 32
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


def _recording(folder: Path, name: str, theta: float, duration: float = 2.0) -> None:
    """A recording of a beam held at ``theta`` rad, as the lab writes one (CSV + sidecar)."""
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / f"{name}.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "theta", "ball_x", "ball_y", "d_ref", "contact"])
        for k in range(int(duration * 100) + 1):
            w.writerow([100.0 + k / 100, theta, 0.01, 0.03, 0.0, "flat"])
    (folder / f"{name}.json").write_text(json.dumps({"id": name}))


@pytest.fixture()
def scene(tmp_path: Path) -> Iterator[Scene]:
    _recording(tmp_path, "tilted", theta=0.5)
    view = Scene("127.0.0.1", 0, recordings=tmp_path)
    yield view
    view.close()


@contextlib.asynccontextmanager
async def _viewers(scene: Scene, paths: list[str]):
    """Viewers connected at ``paths`` (as viser's client, once viser counts them); their
    client ids in the order of ``paths``."""
    ids = []
    async with contextlib.AsyncExitStack() as stack:
        for path in paths:
            known = set(scene.server.get_clients())
            ws = await stack.enter_async_context(
                websockets.connect(
                    f"ws://127.0.0.1:{scene.port}{path}",
                    subprotocols=[f"viser-v{viser.__version__}"],
                    max_queue=None,
                )
            )
            await ws.send(_CAMERA)  # viser counts a client as connected from its first camera
            assert await asyncio.to_thread(
                _wait, lambda k=known: set(scene.server.get_clients()) - k
            )
            ids.append(next(iter(set(scene.server.get_clients()) - known)))
        yield ids


def test_a_page_replay_moves_only_that_pages_view(scene: Scene) -> None:
    async def run() -> None:
        paths = [f"/viewer/{VIEWER_A}", f"/viewer/{VIEWER_B}", "/"]
        async with _viewers(scene, paths) as (a, b, anonymous):
            scene.update({"theta": 0.1, "ball_x": 0.0, "ball_y": 0.03, "contact": "flat"}, [])
            scene.show_view(VIEWER_A, "tilted", 1.0)
            assert scene.viewer_theta(a) == pytest.approx(0.5, abs=1e-6)  # the recording's
            assert scene.viewer_theta(b) == pytest.approx(0.1, abs=1e-6)  # live
            assert scene.viewer_theta(anonymous) == pytest.approx(0.1, abs=1e-6)
            scene.update({"theta": -0.2, "ball_x": 0.0, "ball_y": 0.03, "contact": "flat"}, [])
            assert scene.viewer_theta(a) == pytest.approx(0.5, abs=1e-6)  # live moves no replay
            assert scene.viewer_theta(b) == pytest.approx(-0.2, abs=1e-6)
            for hostile in (math.nan, math.inf, -1e308, 1e308):  # clamped to the recording
                scene.show_view(VIEWER_A, "tilted", hostile)
                assert scene.viewer_theta(a) == pytest.approx(0.5, abs=1e-6)
            scene.show_view(VIEWER_A, "../../etc/passwd", 0.0)  # no recording: nothing changes
            scene.show_view("c" * 32, "tilted", 0.0)  # no such viewer: nothing changes
            assert scene.viewer_theta(b) == pytest.approx(-0.2, abs=1e-6)
            scene.show_view(VIEWER_A, None, 0.0)  # back to live
            assert scene.viewer_theta(a) == pytest.approx(-0.2, abs=1e-6)
        # a closed viewer leaves nothing behind
        assert await asyncio.to_thread(_wait, lambda: not scene._own and not scene._viewer_of)

    asyncio.run(run())


def test_the_view_takes_no_gui_input(scene: Scene) -> None:
    """Nothing a viewer sends can change what anyone sees: the view has no GUI inputs."""
    assert scene.server.gui._gui_input_handle_from_uuid == {}


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"viewer": "x", "recording": None, "t": 0.0}, "viewer"),
        ({"viewer": "A" * 32, "recording": None, "t": 0.0}, "viewer"),
        ({"recording": None, "t": 0.0}, "viewer"),
        ({"viewer": VIEWER_A, "recording": "../etc", "t": 0.0}, "recording"),
        ({"viewer": VIEWER_A, "recording": 5, "t": 0.0}, "recording"),
        ({"viewer": VIEWER_A, "recording": None, "t": -1.0}, "t"),
        ({"viewer": VIEWER_A, "recording": None, "t": "1"}, "t"),
        ({"viewer": VIEWER_A, "recording": None, "t": True}, "t"),
        ({"viewer": VIEWER_A, "recording": None, "t": 1e308}, "t"),
        ({"viewer": VIEWER_A, "recording": None, "t": 0.0, "theta": 1.0}, "theta"),
    ],
)
def test_the_route_refuses_a_bad_value_naming_the_field(lab_server, body, field) -> None:
    r = httpx.put(f"{lab_server.url}/api/view/replay", json=body, timeout=10)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field


def test_the_route_takes_a_good_request_and_refuses_an_unknown_recording(lab_server) -> None:
    url = f"{lab_server.url}/api/view/replay"
    body = {"viewer": VIEWER_A, "recording": "no-such-run", "t": 1.0}
    r = httpx.put(url, json=body, timeout=10)
    assert r.status_code == 404 and "no-such-run" in r.json()["detail"]
    back = {"viewer": VIEWER_A, "recording": None, "t": 0.0}
    r = httpx.put(url, json=back, timeout=10)
    assert r.status_code == 200 and r.json() == back


def test_the_twin_is_a_ghost_beside_the_beam_and_the_reference_sits_on_the_face_up(scene):
    """Issue 16: the model's prediction (theta_twin, d_twin) is drawn as a translucent
    beam and ball beside the measured ones; none without a prediction. After a revolve
    the reference mark is on the face that is up."""
    from server.viz import ghost_ball_position

    p = scene.params
    live = {"theta": 0.1, "d_ref": 0.02, "ball_x": 0.0, "ball_y": p.R, "contact": "flat"}
    scene.update({**live, "theta_twin": 0.13, "d_twin": 0.03}, [])
    n = scene.nodes
    assert n.ghost.visible and n.ghost_ball.visible
    assert -2.0 * math.atan2(n.ghost.wxyz[2], n.ghost.wxyz[0]) == pytest.approx(0.13)
    x, y = ghost_ball_position(0.13, 0.03, p)
    assert tuple(n.ghost_ball.position) == pytest.approx((x, 0.0, y))
    assert math.hypot(x, y) == pytest.approx(math.hypot(0.03, p.R))  # on the face, R above
    scene.update({**live, "theta_twin": math.nan, "d_twin": math.nan}, [])
    assert not n.ghost.visible and not n.ghost_ball.visible
    assert n.ref.position[2] > 0
    scene.update({**live, "theta": math.pi}, [])  # the bottom face up after a revolve
    assert n.ref.position[2] < 0
    bx, by = ghost_ball_position(math.pi, 0.03, p)
    assert by == pytest.approx(p.R) and bx == pytest.approx(-0.03)  # up, mirrored as seen


def test_the_twin_s_ball_is_drawn_where_the_model_has_it_on_an_end_and_in_flight(scene):
    """Issue 16: in a manoeuvre the model's ball leaves the face (d_twin empty); the
    ghost ball is drawn at the model's ball centre (ball_x_twin, ball_y_twin) then, on the
    tip of the upright beam or in the air above it, and hidden without one."""
    p = scene.params
    live = {"theta": 1.5, "d_ref": math.nan, "ball_x": 0.1, "ball_y": 0.0, "contact": "rounded"}
    th = 0.5 * math.pi + 0.02  # the ball on the right end's tip (alpha 0), beam upright
    tip = ((0.5 * p.d1 + p.R) * math.cos(th), (0.5 * p.d1 + p.R) * math.sin(th))
    on_end = {"theta_twin": th, "d_twin": math.nan, "alpha_twin": 0.0}
    scene.update({**live, **on_end, "ball_x_twin": tip[0], "ball_y_twin": tip[1]}, [])
    n = scene.nodes
    assert n.ghost.visible and n.ghost_ball.visible
    assert tuple(n.ghost_ball.position) == pytest.approx((tip[0], 0.0, tip[1]))
    flight = {"theta_twin": 0.1, "d_twin": math.nan, "ball_x_twin": 0.03, "ball_y_twin": 0.05}
    scene.update({**live, **flight}, [])
    assert n.ghost_ball.visible and tuple(n.ghost_ball.position) == pytest.approx((0.03, 0.0, 0.05))
    scene.update({**live, **flight, "ball_x_twin": math.nan, "ball_y_twin": math.nan}, [])
    assert n.ghost.visible and not n.ghost_ball.visible


def test_the_3d_view_s_process_is_fed_the_twin_so_the_ghost_shows_live(scene):
    """The served 3D view runs in its own process, fed a sample's view keys: they carry
    the twin's prediction, so the ghost beam and ball show there as in this process."""
    from server.headless import find_preset
    from server.lab import LabCore
    from server.loop import run_virtual
    from server.scene_process import view_sample

    lab = LabCore(find_preset("thesis-pid"))
    rows: list[dict] = []
    run_virtual(lab, 1.0, on_sample=rows.append)
    live = rows[-1]
    assert math.isfinite(live["theta_twin"]) and math.isfinite(live["ball_x_twin"])
    scene.update(view_sample(live), [])
    n = scene.nodes
    assert n.ghost.visible and n.ghost_ball.visible
    expected = (live["ball_x_twin"], 0.0, live["ball_y_twin"])
    assert tuple(n.ghost_ball.position) == pytest.approx(expected)
