"""The viser 3D view: beam, ball, reference, trail and planned throw, live or replayed.

The physics works in the vertical x-y plane (x along the level beam, y up); the scene
shows it with viser's z up, so a physics point (x, y) is drawn at (x, 0, y) and the beam
turns about the scene's y axis. The beam is its real stadium: flat faces of length
``d1`` joined by half-round ends of radius ``r1``, ``w1`` wide. Only poses and small line
sets are sent per update; the mesh is sent once. The scene is shared by every viewer and
read-only: commands stay on the FastAPI side. A "Replay" panel in the viser GUI plays a
recording back with a time slider. The lab runs it in its own process
(:class:`server.scene_process.SceneProcess`): its viewers take neither the web side's
GIL nor its memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import io
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import viser
import websockets.asyncio.server
from viser import _messages

from server.scene_process import TRAIL_LENGTH
from server.telemetry import ball_position
from sim import Params

CONTACT_COLOURS = {
    "flat": (40, 120, 230),
    "rounded": (240, 150, 20),
    "flight": (220, 40, 40),
    "lost": (130, 130, 130),
}
_NO_REPLAY = "(none)"
log = logging.getLogger(__name__)
VISER_MAX_MESSAGE = 64 * 1024  # bytes a viewer may send in one message (GUI updates: < 1 kB)
MAX_VIEWERS = 64  # simultaneous connections to the viser port (a class); more are closed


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


@contextlib.contextmanager
def _viewer_messages_capped() -> Iterator[None]:
    """While a ViserServer starts: its WebSocket server reads no message over
    ``VISER_MAX_MESSAGE`` bytes, a connection's first one included (viser 1.1 passes
    ``max_size`` 50 MB to ``websockets.asyncio.server.serve`` and has no setting for it;
    a limit set per connection once it opened came one message late)."""
    original = websockets.asyncio.server.serve

    def capped(*args: Any, **kwargs: Any) -> Any:
        return original(*args, **{**kwargs, "max_size": VISER_MAX_MESSAGE})

    websockets.asyncio.server.serve = capped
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


class Scene:
    """The 3D view of one lab; feed it with :meth:`update` (any thread). ``recordings``:
    the folder the Replay panel lists."""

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
        with contextlib.redirect_stdout(io.StringIO()), _viewer_messages_capped():
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        # A small panel that starts minimized leaves the beam visible on a phone; no share
        # button, since sharing goes through viser's internet relay (the room may be offline).
        self.server.gui.configure_theme(control_width="small", show_share_button=False)
        self.server.gui.main_panel.minimize()
        _refuse_uploads_and_sharing(self.server)
        _cap_viewers(self.server)
        self._lock = threading.Lock()
        self._folder = recordings
        self._replay: dict[str, np.ndarray] | None = None
        self._wanted: dict[str, Any] = {}  # the replay worker's next job (newest wins)
        self._wake = threading.Event()
        self._worker: threading.Thread | None = None
        self._closed = False
        self._trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_LENGTH)
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=0.4, height=0.4, cell_size=0.02, position=(0, 0, -0.1))
        self.beam = scene.add_frame("/beam", show_axes=False)
        vertices, faces = stadium_mesh(p.d1, p.r1, p.w1)
        scene.add_mesh_simple("/beam/body", vertices, faces, color=(170, 170, 180))
        self.ref = scene.add_box(
            "/beam/reference", color=(20, 180, 60), dimensions=(0.003, p.w1 * 1.2, 0.006),
            position=(0.0, 0.0, p.r1 + 0.003),
        )  # fmt: skip
        self.ball = scene.add_icosphere(
            "/ball", radius=p.r2, color=CONTACT_COLOURS["flat"], position=(0.0, 0.0, p.R)
        )
        self.trail = scene.add_line_segments(
            "/trail", _segments([]), colors=(90, 90, 220), thickness=0.002
        )
        self.plan = scene.add_line_segments(
            "/plan", _segments([]), colors=(230, 60, 200), thickness=0.0025, visible=False
        )
        self._add_replay_gui()

    # -- live -----------------------------------------------------------------------------
    def update(self, sample: dict[str, Any], trail: list[tuple[float, float]]) -> None:
        """Show one loop sample; ``trail`` are the ball positions since the last update."""
        self._trail.extend(trail)
        if self._replay is None:
            self._show(sample, list(self._trail))

    def show_plan(self, points: list[list[float]] | None) -> None:
        """Draw the planned throw parabola (world x, y points), or hide it with None."""
        with self._lock:
            if points:
                self.plan.points = _segments([(float(x), float(y)) for x, y in points])
                self.plan.visible = True
            else:
                self.plan.visible = False

    def _show(self, s: dict[str, Any], trail: list[tuple[float, float]]) -> None:
        with self._lock, self.server.atomic():
            theta = float(s.get("theta", 0.0))
            self.beam.wxyz = beam_wxyz(theta if math.isfinite(theta) else 0.0)
            d_ref = float(s.get("d_ref", math.nan))
            self.ref.visible = math.isfinite(d_ref)
            if math.isfinite(d_ref):
                self.ref.position = (d_ref, 0.0, self.params.r1 + 0.003)
            x, y = ball_position(s)
            self.ball.visible = math.isfinite(x) and math.isfinite(y)
            if self.ball.visible:
                self.ball.position = (x, 0.0, y)
            colour = CONTACT_COLOURS.get(str(s.get("contact")), CONTACT_COLOURS["lost"])
            if tuple(self.ball.color) != colour:
                self.ball.color = colour
            pts = [(a, b) for a, b in trail if math.isfinite(a) and math.isfinite(b)]
            self.trail.points = _segments(pts)

    # -- replay ---------------------------------------------------------------------------
    def _add_replay_gui(self) -> None:
        """The Replay panel. Anyone on the network can send it any value (viser checks
        none), so every value is checked here and all the work (loading a recording,
        drawing a frame, playing) is done by one worker thread that takes the newest
        request: a flood of presses or slider moves costs no more than one."""
        gui = self.server.gui
        with gui.add_folder("Replay", expand_by_default=False):
            self._pick = gui.add_dropdown("Recording", options=(_NO_REPLAY,))
            refresh = gui.add_button("Refresh list")
            self._slider = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.01, initial_value=0)
            play = gui.add_button("Play")
            live = gui.add_button("Back to live")

        @refresh.on_click
        def _(_: Any) -> None:
            self._pick.options = (_NO_REPLAY, *sorted(list_recordings(self._folder), reverse=True))

        @self._pick.on_update
        def _(event: Any) -> None:
            if event.client_id is None:
                return  # our own assignment
            value = self._pick.value
            if value != _NO_REPLAY and value not in list_recordings(self._folder):
                self._pick.value = _NO_REPLAY  # not a recording: refused, back to none
                value = _NO_REPLAY
            self._request(load=None if value == _NO_REPLAY else value)

        @self._slider.on_update
        def _(event: Any) -> None:
            if event.client_id is None:
                return  # the player's own moves
            t = self._clamp_time(self._slider.value)
            if t != self._slider.value:
                self._slider.value = t  # what the client sent was out of range: corrected
            self._request(seek=t)

        @play.on_click
        def _(_: Any) -> None:
            self._request(play=True)

        @live.on_click
        def _(_: Any) -> None:
            self._request(load=None)

    def _clamp_time(self, value: Any) -> float:
        """A replay time within the loaded recording (0 for NaN, infinities, non-numbers)."""
        data = self._replay
        end = float(data["t"][-1]) if data is not None else 0.0
        try:
            t = float(value)
        except (TypeError, ValueError):
            return 0.0
        return min(max(t, 0.0), end) if math.isfinite(t) else 0.0

    def _request(self, **what: Any) -> None:
        """Hand a replay request to the worker (newest wins); start it on first use."""
        with self._lock:
            self._wanted.update(what)
            if self._worker is None:
                self._worker = threading.Thread(target=self._work, name="viz-replay", daemon=True)
                self._worker.start()
        self._wake.set()

    def _work(self) -> None:
        """The replay worker: load, seek and play, one request at a time."""
        playing_from: float | None = None  # monotonic time of t = 0 while playing
        while not self._closed:
            self._wake.wait(1.0 / 30.0 if playing_from is not None else None)
            self._wake.clear()
            with self._lock:
                wanted, self._wanted = self._wanted, {}
            if "load" in wanted:
                playing_from = None
                try:
                    self.load_replay(wanted["load"])
                except (KeyError, OSError, ValueError) as exc:  # deleted or unreadable
                    log.warning("replay of %s failed: %s", wanted["load"], exc)
                    self._replay = None
            if "seek" in wanted:
                self.replay_at(wanted["seek"])
                if playing_from is not None:
                    playing_from = time.monotonic() - wanted["seek"]
            if wanted.get("play") and self._replay is not None and playing_from is None:
                playing_from = time.monotonic() - self._clamp_time(self._slider.value)
            if playing_from is not None and self._replay is not None:
                t = time.monotonic() - playing_from
                if t > self._replay["t"][-1]:
                    playing_from = None
                else:
                    self._slider.value = round(t, 2)
                    self.replay_at(t)
            elif self._replay is None:
                playing_from = None

    def load_replay(self, rec_id: str | None) -> float:
        """Switch the view to a recording (None: back to live); returns its duration, s."""
        if rec_id is None:
            self._replay = None
            return 0.0
        data = read_recording(list_recordings(self._folder)[rec_id])
        if len(data["t"]) == 0:
            return 0.0
        t0 = data["t"][0]
        data["t"] = data["t"] - t0
        self._replay = data
        duration = float(data["t"][-1])
        self._slider.max = max(duration, 0.01)
        self._slider.value = 0.0
        self.replay_at(0.0)
        return duration

    def replay_at(self, t: float) -> None:
        """Show the replayed recording at time ``t`` from its start, with a 1 s trail."""
        data = self._replay
        if data is None:
            return
        i = int(np.clip(np.searchsorted(data["t"], t), 0, len(data["t"]) - 1))
        j = int(np.searchsorted(data["t"], data["t"][i] - 1.0))
        sample = {k: data[k][i] for k in ("theta", "ball_x", "ball_y", "d_ref", "contact")}
        trail = list(zip(data["ball_x"][j : i + 1], data["ball_y"][j : i + 1], strict=True))
        self._show(sample, trail)

    def close(self) -> None:
        self._closed = True
        self._wake.set()
        self.server.stop()
