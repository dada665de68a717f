"""The viser 3D view: beam, ball, reference, trail and planned throw, live or replayed.

The physics works in the vertical x-y plane (x along the level beam, y up); the scene
shows it with viser's z up, so a physics point (x, y) is drawn at (x, 0, y) and the beam
turns about the scene's y axis. The beam is its real stadium: flat faces of length
``d1`` joined by half-round ends of radius ``r1``, ``w1`` wide. Only poses and small line
sets are sent per update; the mesh is sent once. The scene is shared by every viewer and
read-only: commands stay on the FastAPI side, and the view has no GUI inputs. A lab page's
replay moves only its own view: the page names its viewer by a random id in the path of
the view's WebSocket (``/viewer/<id>``), and the web side passes the page's replay time
for that id on to :meth:`Scene.show_view`, which draws it in client-scoped nodes that
shadow the shared ones for that viewer alone. The lab runs it in its own process
(:class:`server.scene_process.SceneProcess`): its viewers take neither the web side's
GIL nor its memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import functools
import hashlib
import io
import logging
import math
import re
import threading
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any

import numpy as np
import viser
import websockets.asyncio.server
from viser import _messages
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from server.limits import VIEWER_ID
from server.scene_process import MAX_VIEWERS, TRAIL_LENGTH
from server.telemetry import ball_position
from sim import Params

#: The twin's beam and ball: the model's prediction for now (server.twin).
GHOST_COLOUR = (255, 160, 40)
CONTACT_COLOURS = {
    "flat": (40, 120, 230),
    "rounded": (240, 150, 20),
    "flight": (220, 40, 40),
    "lost": (130, 130, 130),
}
log = logging.getLogger(__name__)
VISER_MAX_MESSAGE = 64 * 1024  # bytes a viewer may send in one message (GUI updates: < 1 kB)
_VIEWER_PATH = re.compile(rf"/viewer/({VIEWER_ID[1:-1]})")  # a lab page's view's WebSocket
_CACHED_RECORDINGS = 4  # recordings the per-page replays keep loaded (a class replays few)


def stadium_mesh(d1: float, r1: float, w1: float, n_arc: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of the beam: a stadium prism ``w1`` thick."""
    outline = []
    for cx, start in ((0.5 * d1, -0.5 * math.pi), (-0.5 * d1, 0.5 * math.pi)):
        for k in range(n_arc + 1):
            a = start + math.pi * k / n_arc
            outline.append((cx + r1 * math.cos(a), r1 * math.sin(a)))
    n = len(outline)
    front = [(x, -0.5 * w1, y) for x, y in outline]
    back = [(x, 0.5 * w1, y) for x, y in outline]
    vertices = np.array([*front, *back, (0.0, -0.5 * w1, 0.0), (0.0, 0.5 * w1, 0.0)])
    cf, cb = 2 * n, 2 * n + 1
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [(cf, j, i), (cb, n + i, n + j), (i, j, n + j), (i, n + j, n + i)]
    return vertices.astype(np.float32), np.array(faces, dtype=np.uint32)


def beam_wxyz(theta: float) -> tuple[float, float, float, float]:
    """The scene rotation for beam angle ``theta`` (counter-clockwise in the x-y plane)."""
    return (math.cos(0.5 * theta), 0.0, -math.sin(0.5 * theta), 0.0)


def _segments(points: list[tuple[float, float]]) -> np.ndarray:
    if len(points) < 2:
        return np.zeros((1, 2, 3), dtype=np.float32)
    p = np.array([(x, 0.0, y) for x, y in points], dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def _refuse_uploads_and_sharing(server: viser.ViserServer) -> None:
    """Make the viser port as closed as the API: no file uploads (a client may aim one at
    any GUI element, and viser buffers it), no share-link tunnel (hiding the button does
    not stop a raw ``ShareUrlRequest``). viser 1.1 has no switch for these: its handlers
    are removed."""
    ws = server._websock_server
    for message in (
        _messages.FileTransferStartUpload,
        _messages.FileTransferPart,
        _messages.ShareUrlRequest,
        _messages.ShareUrlDisconnect,
    ):
        ws.unregister_handler(message)


@functools.lru_cache(maxsize=16)
def _etag(body: bytes) -> str:
    """A strong validator of a response body (viser keeps each file's bytes object, whose
    hash Python caches, so a repeated body costs one dictionary look-up)."""
    return '"' + hashlib.sha256(body).hexdigest()[:32] + '"'


def _revalidated(process_request: Callable[[Any, Request], Response | None]) -> Callable:
    """viser's page handler with cache validation: each file it serves gets an ``ETag``
    and ``Cache-Control: no-cache``, and a browser that has it gets ``304 Not Modified``
    (a reload of the lab page cost the 0.67 MB client again: viser 1.1 sends neither
    header). No ``max-age``: the file is viser's unhashed ``index.html``, and a client
    kept past a viser upgrade would be refused as a version mismatch."""

    def handler(connection: Any, request: Request) -> Response | None:
        response = process_request(connection, request)
        if response is None or response.status_code != HTTPStatus.OK:
            return response
        tag = _etag(response.body)
        headers = {"Cache-Control": "no-cache", "ETag": tag, "Vary": "Accept-Encoding"}
        if tag in (t.strip() for t in request.headers.get("If-None-Match", "").split(",")):
            return Response(HTTPStatus.NOT_MODIFIED, "Not Modified", Headers(headers), b"")
        for name, value in headers.items():
            response.headers[name] = value
        return response

    return handler


@contextlib.contextmanager
def _viser_port_hardened() -> Iterator[None]:
    """While a ViserServer starts: its WebSocket server reads no message over
    ``VISER_MAX_MESSAGE`` bytes, a connection's first one included (viser 1.1 passes
    ``max_size`` 50 MB to ``websockets.asyncio.server.serve`` and has no setting for it;
    a limit set per connection once it opened came one message late), and its page
    handler answers with cache validators (:func:`_revalidated`)."""
    original = websockets.asyncio.server.serve

    def hardened(*args: Any, **kwargs: Any) -> Any:
        pages = kwargs.get("process_request")
        if pages is not None:
            kwargs["process_request"] = _revalidated(pages)
        return original(*args, **{**kwargs, "max_size": VISER_MAX_MESSAGE})

    websockets.asyncio.server.serve = hardened
    try:
        yield
    finally:
        websockets.asyncio.server.serve = original


def _cap_viewers(server: viser.ViserServer) -> None:
    """Close a connection beyond ``MAX_VIEWERS`` as soon as it opens (code 1013, "try
    again later"): viser has no limit, and each viewer costs a copy of the scene."""
    ws = server._websock_server
    closing: set[asyncio.Task] = set()  # the event loop keeps only weak references

    def refuse_beyond_cap(client: Any) -> None:
        connection = ws._live_connections.get(client.client_id)
        if connection is not None and len(ws._live_connections) > MAX_VIEWERS:
            task = asyncio.get_running_loop().create_task(
                connection.close(1013, f"at most {MAX_VIEWERS} viewers")
            )
            closing.add(task)
            task.add_done_callback(closing.discard)

    ws.on_client_connect(refuse_beyond_cap)


def list_recordings(folder: Path | None) -> dict[str, Path]:
    """{id: CSV path} of the recordings in ``folder`` with a sidecar, as the API lists them."""
    if folder is None:
        return {}
    return {
        meta.stem: meta.with_suffix(".csv")
        for meta in folder.glob("*.json")
        if meta.with_suffix(".csv").is_file()
    }


def read_recording(path: Path) -> dict[str, np.ndarray]:
    """The numeric columns of a recording CSV (empty cells become NaN)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    out: dict[str, np.ndarray] = {}
    for key in ("t", "theta", "ball_x", "ball_y", "ball_x_measured", "ball_y_measured", "d_ref"):
        out[key] = np.array([float(r[key]) if r.get(key) else math.nan for r in rows])
    out["contact"] = np.array([r.get("contact", "flat") for r in rows])
    camera = ~(np.isfinite(out["ball_x"]) & np.isfinite(out["ball_y"]))  # a real rig's run
    for axis in ("ball_x", "ball_y"):  # draw the ball where the camera saw it
        out[axis] = np.where(camera, out[f"{axis}_measured"], out[axis])
    return out


@dataclass
class _Nodes:
    """The handles of what moves in one scope of the scene (shared, or one viewer's)."""

    beam: Any
    ref: Any
    ball: Any
    trail: Any
    plan: Any
    ghost: Any  # the twin's beam (the model's prediction for now), translucent
    ghost_ball: Any


def _add_nodes(scene: Any, p: Params) -> _Nodes:
    """The beam, its reference mark, the ball, the trail and the planned throw, added to
    ``scene`` (the server's, or a client's: then they shadow the shared ones there)."""
    beam = scene.add_frame("/beam", show_axes=False)
    vertices, faces = stadium_mesh(p.d1, p.r1, p.w1)
    scene.add_mesh_simple("/beam/body", vertices, faces, color=(170, 170, 180))
    ref = scene.add_box(
        "/beam/reference", color=(20, 180, 60), dimensions=(0.003, p.w1 * 1.2, 0.006),
        position=(0.0, 0.0, p.r1 + 0.003),
    )  # fmt: skip
    ball = scene.add_icosphere(
        "/ball", radius=p.r2, color=CONTACT_COLOURS["flat"], position=(0.0, 0.0, p.R)
    )
    trail = scene.add_line_segments("/trail", _segments([]), colors=(90, 90, 220), thickness=0.002)
    plan = scene.add_line_segments(
        "/plan", _segments([]), colors=(230, 60, 200), thickness=0.0025, visible=False
    )
    ghost = scene.add_frame("/ghost", show_axes=False, visible=False)
    scene.add_mesh_simple("/ghost/body", vertices, faces, color=GHOST_COLOUR, opacity=0.35)
    ghost_ball = scene.add_icosphere(
        "/ghost_ball", radius=p.r2, color=GHOST_COLOUR, opacity=0.45, visible=False
    )
    return _Nodes(beam, ref, ball, trail, plan, ghost, ghost_ball)


def ghost_ball_position(theta: float, d: float, p: Params) -> tuple[float, float]:
    """Where the twin's ball is, m: ``d`` along the face that is up (beam frame), its
    centre ``R`` above that face."""
    up = p.R if math.cos(theta) >= 0 else -p.R
    return d * math.cos(theta) - up * math.sin(theta), d * math.sin(theta) + up * math.cos(theta)


def twin_ball_position(sample: dict[str, Any], p: Params) -> tuple[float, float]:
    """Where to draw the twin's ball, m: the model's ball centre (``ball_x_twin``,
    ``ball_y_twin``: on a face, on an end, in flight), else (a recording from before those
    columns) from ``theta_twin`` and ``d_twin`` on the face; NaN without a prediction."""
    x, y = float(sample.get("ball_x_twin", math.nan)), float(sample.get("ball_y_twin", math.nan))
    if math.isfinite(x) and math.isfinite(y):
        return x, y
    theta, d = float(sample.get("theta_twin", math.nan)), float(sample.get("d_twin", math.nan))
    if math.isfinite(theta) and math.isfinite(d):
        return ghost_ball_position(theta, d, p)
    return math.nan, math.nan


def replay_frame(data: dict[str, np.ndarray], t: float) -> tuple[dict[str, Any], list]:
    """The sample of a loaded recording at ``t`` s from its start, and its last 1 s trail."""
    i = int(np.clip(np.searchsorted(data["t"], t), 0, len(data["t"]) - 1))
    j = int(np.searchsorted(data["t"], data["t"][i] - 1.0))
    keys = (
        "theta",
        "ball_x",
        "ball_y",
        "d_ref",
        "contact",
        "theta_twin",
        "d_twin",
        "ball_x_twin",
        "ball_y_twin",
    )
    sample = {k: data[k][i] for k in keys if k in data}
    trail = list(zip(data["ball_x"][j : i + 1], data["ball_y"][j : i + 1], strict=True))
    return sample, trail


class Scene:
    """The 3D view of one lab; feed it with :meth:`update` (any thread). ``recordings``:
    the folder whose recordings the lab pages replay (:meth:`show_view`)."""

    def __init__(
        self,
        host: str = "0.0.0.0",
        port: int = 8080,
        params: Params | None = None,
        recordings: Path | None = None,
    ) -> None:
        self.params = p = params or Params.thesis()
        # viser prints a banner with its own port even when not verbose; the lab's first line
        # must be the address to open (flyingball serve prints it), so the banner is dropped.
        with contextlib.redirect_stdout(io.StringIO()), _viser_port_hardened():
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        # The panel holds only viser's connection status: docked right and minimized it is
        # a rail beside the canvas, not over it (floating, its bar covered a throw's top);
        # in a frame under 576 px viser shows a sheet at the bottom right, below what the
        # page's camera frames. No share button: it goes through viser's internet relay.
        self.server.gui.configure_theme(control_width="small", show_share_button=False)
        self.server.gui.main_panel.dock_right()
        self.server.gui.main_panel.minimize()
        # with no element at all viser's panel opens its server settings (a phone's third)
        self.server.gui.add_markdown("", visible=False)
        _refuse_uploads_and_sharing(self.server)
        _cap_viewers(self.server)
        self._lock = threading.Lock()
        self._folder = recordings
        self._trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_LENGTH)
        self._recordings: OrderedDict[tuple, dict[str, np.ndarray]] = OrderedDict()
        self._viewer_of: dict[int, str] = {}  # client id -> the lab page's viewer id
        self._own: dict[int, tuple[Any, _Nodes]] = {}  # client id -> (client, its replay)
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=0.4, height=0.4, cell_size=0.02, position=(0, 0, -0.1))
        self.nodes = _add_nodes(scene, p)
        self.server.on_client_connect(self._name_viewer)
        self.server.on_client_disconnect(self._forget_viewer)

    # -- live -----------------------------------------------------------------------------
    def update(self, sample: dict[str, Any], trail: list[tuple[float, float]]) -> None:
        """Show one loop sample; ``trail`` are the ball positions since the last update."""
        self._trail.extend(trail)
        self._show(sample, list(self._trail))

    def show_plan(self, points: list[list[float]] | None) -> None:
        """Draw the planned throw parabola (world x, y points), or hide it with None."""
        plan = self.nodes.plan
        with self._lock:
            if points:
                plan.points = _segments([(float(x), float(y)) for x, y in points])
                plan.visible = True
            else:
                plan.visible = False

    def _show(
        self, s: dict[str, Any], trail: list[tuple[float, float]], nodes: _Nodes | None = None
    ) -> None:
        """Draw sample ``s`` and ``trail`` on ``nodes`` (default: the shared scene)."""
        n = nodes or self.nodes
        with self._lock, self.server.atomic():
            theta = float(s.get("theta", 0.0))
            n.beam.wxyz = beam_wxyz(theta if math.isfinite(theta) else 0.0)
            d_ref = float(s.get("d_ref", math.nan))
            n.ref.visible = math.isfinite(d_ref)
            if math.isfinite(d_ref):  # on the face that is up (a revolve turned the beam)
                up = 1.0 if math.cos(theta) >= 0 or not math.isfinite(theta) else -1.0
                n.ref.position = (d_ref, 0.0, up * (self.params.r1 + 0.003))
            x, y = ball_position(s)
            n.ball.visible = math.isfinite(x) and math.isfinite(y)
            if n.ball.visible:
                n.ball.position = (x, 0.0, y)
            colour = CONTACT_COLOURS.get(str(s.get("contact")), CONTACT_COLOURS["lost"])
            if tuple(n.ball.color) != colour:
                n.ball.color = colour
            pts = [(a, b) for a, b in trail if math.isfinite(a) and math.isfinite(b)]
            n.trail.points = _segments(pts)
            ghost = float(s.get("theta_twin", math.nan))
            n.ghost.visible = math.isfinite(ghost)
            if n.ghost.visible:
                n.ghost.wxyz = beam_wxyz(ghost)
            gx, gy = twin_ball_position(s, self.params)
            n.ghost_ball.visible = math.isfinite(ghost) and math.isfinite(gx)
            if n.ghost_ball.visible:
                n.ghost_ball.position = (gx, 0.0, gy)

    # -- one lab page's own replay --------------------------------------------------------
    def _name_viewer(self, client: viser.ClientHandle) -> None:
        """Note which lab page a new viewer belongs to, from its WebSocket's path (the page
        puts its random viewer id there); a viewer without one is only ever shown live."""
        connection = self.server._websock_server._live_connections.get(client.client_id)
        path = getattr(getattr(connection, "request", None), "path", "")
        match = _VIEWER_PATH.fullmatch(path.partition("?")[0])
        if match:
            with self._lock:
                self._viewer_of[client.client_id] = match.group(1)

    def _forget_viewer(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._viewer_of.pop(client.client_id, None)
            self._own.pop(client.client_id, None)

    def show_view(self, viewer: str, recording: str | None, t: float) -> None:
        """Show lab page ``viewer``'s own view at ``t`` s into ``recording`` (None: live
        again); other viewers are untouched. An unknown viewer or recording changes
        nothing; ``t`` is clamped to the recording."""
        with self._lock:
            clients = [c for c, v in self._viewer_of.items() if v == viewer]
        if not clients:
            return
        data = None
        if recording is not None:
            try:
                data = self._recording(recording)
            except (KeyError, OSError, ValueError) as exc:  # deleted or unreadable
                log.warning("replay of %s for a page failed: %s", recording, exc)
                return
        for client_id in clients:
            self._show_own(client_id, data, t)

    def _show_own(self, client_id: int, data: dict[str, np.ndarray] | None, t: float) -> None:
        """One viewer's own replay frame (its own nodes made on first use), or live again
        (its own nodes removed: the shared ones show through)."""
        client = self.server.get_clients().get(client_id)
        if client is None:
            return
        with self._lock:
            own = self._own.get(client_id)
        if data is None:
            if own is not None:
                with self._lock:
                    self._own.pop(client_id, None)
                n = own[1]  # the frames take their bodies and the reference mark along
                for node in (n.beam, n.ball, n.trail, n.plan, n.ghost, n.ghost_ball):
                    node.remove()
            return
        if own is None:
            own = (client, _add_nodes(client.scene, self.params))
            with self._lock:
                self._own[client_id] = own
        end = float(data["t"][-1])
        t = min(max(t, 0.0), end) if math.isfinite(t) else 0.0
        self._show(*replay_frame(data, t), nodes=own[1])

    def viewer_theta(self, client_id: int) -> float | None:
        """The beam angle one viewer is shown, rad (what a test of the page's replay reads)."""
        with self._lock:
            own = self._own.get(client_id)
        wxyz = (own[1] if own else self.nodes).beam.wxyz
        return float(-2.0 * math.atan2(wxyz[2], wxyz[0]))

    def _recording(self, rec_id: str) -> dict[str, np.ndarray]:
        """A recording from the list, its time from 0; the last few stay loaded (one that
        is still being written is read again when its file grew)."""
        path = list_recordings(self._folder)[rec_id]
        stat = path.stat()
        key = (rec_id, stat.st_mtime_ns, stat.st_size)
        with self._lock:
            data = self._recordings.get(key)
        if data is None:
            data = read_recording(path)
            if len(data["t"]) == 0:
                raise ValueError("it has no samples")
            data["t"] = data["t"] - data["t"][0]
            with self._lock:
                self._recordings[key] = data
                while len(self._recordings) > _CACHED_RECORDINGS:
                    self._recordings.popitem(last=False)
        return data

    def close(self) -> None:
        self.server.stop()
