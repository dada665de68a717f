"""The 3D view in its own process: :class:`server.viz.Scene` away from the web side.

Anyone on the network may connect to the viser port, and whatever a viewer makes viser
do costs the process that serves it the CPU and the GIL: inside the web process a
viewer's flood delayed STOP's answer (issue 15). The scene runs in a child process at a
lower CPU priority, so on a busy machine the web side and the loop win; the web side
only hands it the newest sample, the trail and plan changes, and the lab pages' own
replay times (:meth:`SceneProcess.show_view`) through a small bounded queue, merging what
does not fit into the next message instead of waiting. This module imports no viser: the
child does.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import signal
import threading
from pathlib import Path
from typing import Any

from sim import Params

TRAIL_LENGTH = 60  # points of the ball's trail the view keeps (2 s at 30 Hz)
#: what the view draws from a sample: the beam, the reference, the ball (true or seen)
#: and the twin's ghost (server.twin: its beam, its ball on a face, on an end, in flight)
VIEW_KEYS = ("theta", "d_ref", "ball_x", "ball_y", "ball_x_measured", "ball_y_measured", "contact",
             "theta_twin", "d_twin", "ball_x_twin", "ball_y_twin")  # fmt: skip
MAX_VIEWERS = 64  # simultaneous connections to the viser port (a class); more are closed
NICENESS = 10  # the child's CPU priority below the web side's and the loop's
_FEED_LEN = 4  # messages in flight to the child; more are merged into the next one
_POLL = 0.5  # s between the child's checks that its parent still runs


def view_sample(sample: dict[str, Any]) -> dict[str, Any]:
    """The part of a loop sample the view draws (:data:`VIEW_KEYS`), sent to its process."""
    return {k: sample[k] for k in VIEW_KEYS if k in sample}


def merge(older: dict[str, Any], newer: dict[str, Any]) -> dict[str, Any]:
    """One feed message standing for two: the newer sample and plan (where it has one),
    both trails (their newest ``TRAIL_LENGTH`` points), each page's newest replay time
    (of the ``MAX_VIEWERS`` pages that asked last)."""
    trail = [*older.get("trail", ()), *newer.get("trail", ())][-TRAIL_LENGTH:]
    merged = {**older, **newer, "trail": trail}
    views = {**older.get("views", {}), **newer.get("views", {})}
    if views:
        merged["views"] = dict(list(views.items())[-MAX_VIEWERS:])
    return merged


def _scene_main(
    host: str,
    port: int,
    params: Params | None,
    recordings: Path | None,
    feed: mp.Queue,
    replies: mp.Queue,
    stop: Any,
) -> None:
    """The 3D view's process: start the scene, report its port (or why it failed), then
    show what the feed brings until told to stop or the web process dies."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops us
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    parent = os.getppid()
    with contextlib.suppress(OSError):
        os.nice(NICENESS)
    try:
        from server.viz import Scene

        scene = Scene(host, port, params=params, recordings=recordings)
    except Exception as exc:  # the page's viser_note says why
        replies.put(("error", str(exc)))
        return
    replies.put(("port", scene.port))
    try:
        while not stop.is_set() and os.getppid() == parent:
            try:
                message = feed.get(timeout=_POLL)
            except queue.Empty:
                continue
            with contextlib.suppress(queue.Empty):  # behind: only the newest counts
                while True:
                    message = merge(message, feed.get_nowait())
            if "plan" in message:
                scene.show_plan(message["plan"])
            if "sample" in message:
                scene.update(message["sample"], message["trail"])
            for viewer, (recording, t) in message.get("views", {}).items():
                scene.show_view(viewer, recording, t)
    finally:
        scene.close()


class SceneProcess:
    """:class:`server.viz.Scene`'s interface, the scene in a child process.

    The constructor returns once viser listens (``port``: the port it bound; 0 asks for a
    free one) and raises ``RuntimeError`` with the child's reason if it failed.
    :meth:`update`, :meth:`show_plan` and :meth:`show_view` never block (any thread).
    """

    def __init__(
        self,
        host: str = "0.0.0.0",
        port: int = 8080,
        params: Params | None = None,
        recordings: Path | None = None,
        timeout: float = 60.0,
    ) -> None:
        ctx = mp.get_context("spawn")
        self._feed: mp.Queue = ctx.Queue(_FEED_LEN)
        self._stop = ctx.Event()
        self._lock = threading.Lock()
        self._pending: dict[str, Any] | None = None  # what did not fit into the feed
        self._closed = False
        replies: mp.Queue = ctx.Queue()
        self._proc = ctx.Process(
            target=_scene_main,
            args=(host, port, params, recordings, self._feed, replies, self._stop),
            name="flyingball-scene",
            daemon=True,
        )
        self._proc.start()
        self.port = self._await_port(replies, timeout)

    def _await_port(self, replies: mp.Queue, timeout: float) -> int:
        """The port the child reports; ``RuntimeError`` if it fails, dies or is too slow."""
        for _ in range(max(1, int(timeout / 0.1))):
            try:
                kind, value = replies.get(timeout=0.1)
            except queue.Empty:
                if self._proc.is_alive():
                    continue
                self.close()
                raise RuntimeError(f"its process ended (exit code {self._proc.exitcode})") from None
            if kind == "port":
                return int(value)
            self.close()
            raise RuntimeError(value)
        self.close()
        raise RuntimeError(f"it did not start within {timeout} s")

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def update(self, sample: dict[str, Any], trail: list[tuple[float, float]]) -> None:
        """Show one loop sample; ``trail`` are the ball positions since the last update."""
        self._send(
            {"sample": view_sample(sample), "trail": [(float(x), float(y)) for x, y in trail]}
        )

    def show_plan(self, points: list[list[float]] | None) -> None:
        """Draw the planned throw parabola (world x, y points), or hide it with None."""
        self._send({"plan": points})

    def show_view(self, viewer: str, recording: str | None, t: float) -> None:
        """Show lab page ``viewer``'s own view at ``t`` s into ``recording`` (None: live)."""
        self._send({"views": {viewer: (recording, float(t))}})

    def _send(self, message: dict[str, Any]) -> None:
        """Into the feed if it has room, else merged into the next message."""
        with self._lock:
            if self._closed:
                return
            if self._pending is not None:
                message = merge(self._pending, message)
            try:
                self._feed.put_nowait(message)
                self._pending = None
            except queue.Full:  # the child is behind (it runs at a lower priority)
                self._pending = message

    def close(self, timeout: float = 5.0) -> None:
        """Stop the child (killed if it has not within ``timeout`` s)."""
        with self._lock:
            self._closed = True
        self._stop.set()
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        self._feed.cancel_join_thread()  # what the child never read must not hold our exit
        self._feed.close()
