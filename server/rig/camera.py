"""Camera sources: RGB frames with their capture (exposure) timestamps.

Every source has ``read() -> Frame | None`` (None: the stream ended) and ``close()``.
Hardware sources stamp frames on the ``time.monotonic`` clock; the replay and rendered
sources use the stream's own time (video time, or the time the scene callable returns).
Images are ``H x W x 3`` uint8 in RGB order.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from sim.camera import IMAGE_SIZE, CameraModel
from sim.params import Params
from sim.render import camera_frame


@dataclass(frozen=True)
class Frame:
    """One camera image and when it was exposed."""

    image: np.ndarray  # H x W x 3 uint8, RGB
    t_capture: float  # exposure start, s
    seq: int  # frame counter from 0
    exposure: float = 0.0  # s; a moving ball's blurred image is where it was at its middle


@runtime_checkable
class CameraSource(Protocol):
    """What the rig and the calibration read frames from."""

    def read(self) -> Frame | None: ...

    def close(self) -> None: ...


def center_crop(image: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """The central ``size x size`` part of an image at least that large."""
    h, w = image.shape[:2]
    if h < size or w < size:
        raise ValueError(f"crop size: must be <= the image's {w}x{h} px, got {size}")
    top, left = (h - size) // 2, (w - size) // 2
    return image[top : top + size, left : left + size]


class RenderedCameraSource:
    """Frames rendered by :func:`sim.render.camera_frame` from a scene callable.

    ``scene()`` returns ``(t, theta, ball)`` for the frame to render, or None to end the
    stream: ``ball`` is the ball's centre ``(x, y)`` in m, its path over the exposure
    (``N x 2``, blurred) or None; ``t`` becomes ``t_capture``. ``noise_std``: pixel noise,
    grey levels; ``shake``: standard deviation of the whole picture's displacement in the
    beam plane per frame, m (the camera's mount vibrating: the beam and ball move in the
    image together, the homography does not), both drawn from ``seed``; ``exposure``: how
    long the scene's ball path was exposed, s (it goes with each frame). Used by the
    emulated rig and by tests (the calibration test renders a marker as the "ball").
    """

    def __init__(
        self,
        scene: Callable[[], tuple[float, float, Any] | None],
        camera: CameraModel | None = None,
        params: Params | None = None,
        noise_std: float = 0.0,
        seed: int = 0,
        shake: float = 0.0,
        exposure: float = 0.0,
    ) -> None:
        if not (math.isfinite(shake) and 0.0 <= shake <= 0.01):
            raise ValueError(f"shake: must be within [0, 0.01] m, got {shake!r}")
        self.scene = scene
        self.camera = camera or CameraModel.default()
        self.params = params or Params.thesis()
        self.noise_std = noise_std
        self.shake = shake
        self.exposure = exposure
        self._rng = np.random.default_rng(seed)
        self._seq = 0

    def read(self) -> Frame | None:
        shot = self.scene()
        if shot is None:
            return None
        t, theta, ball = shot
        camera = self.camera
        if self.shake > 0:
            ex, ey = self.shake * self._rng.standard_normal(2)
            moved = camera.H @ np.array([[1.0, 0.0, ex], [0.0, 1.0, ey], [0.0, 0.0, 1.0]])
            camera = CameraModel(moved, camera.width, camera.height)
        image = camera_frame(
            theta, ball, camera, self.params, noise_std=self.noise_std, rng=self._rng
        )
        frame = Frame(image, float(t), self._seq, self.exposure)
        self._seq += 1
        return frame

    def close(self) -> None:
        """Nothing to release."""


class VideoFileSource:
    """Replays a video file; ``speed`` 1 is its own frame rate, ``math.inf`` no pacing.

    ``t_capture`` is the frame's time in the video (frame index / fps), so a replay gives
    the same timestamps at any speed. ``size`` centre-crops each frame (None: keep).
    """

    def __init__(self, path: str | Path, speed: float = 1.0, size: int | None = IMAGE_SIZE) -> None:
        if not (speed > 0):
            raise ValueError(f"VideoFileSource speed: must be > 0 (inf: no pacing), got {speed!r}")
        if not Path(path).is_file():
            raise ValueError(f"VideoFileSource path: no such file {str(path)!r}")
        self._cap = cv2.VideoCapture(str(path))
        if not self._cap.isOpened():
            raise ValueError(f"VideoFileSource path: OpenCV cannot open {str(path)!r}")
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps if math.isfinite(fps) and fps > 0 else 30.0
        self.speed = speed
        self.size = size
        self._seq = 0
        self._start: float | None = None

    def read(self) -> Frame | None:
        ok, bgr = self._cap.read()
        if not ok:
            return None
        t = self._seq / self.fps
        if math.isfinite(self.speed):
            now = time.monotonic()
            self._start = now if self._start is None else self._start
            delay = self._start + t / self.speed - now
            if delay > 0:
                time.sleep(delay)
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        frame = Frame(center_crop(image, self.size) if self.size else image, t, self._seq)
        self._seq += 1
        return frame

    def close(self) -> None:
        self._cap.release()


class OpenCVSource:
    """A USB camera through ``cv2.VideoCapture``, centre-cropped to ``size`` px.

    ``t_capture`` is ``time.monotonic()`` when the frame was grabbed minus ``latency``
    (the camera's exposure-to-delivery delay, which OpenCV does not report; measure it
    with ``flyingball check-rig``).
    """

    def __init__(
        self, device: int | str = 0, size: int = IMAGE_SIZE, fps: float = 30.0, latency: float = 0
    ) -> None:
        if not 0 <= latency <= 1:
            raise ValueError(f"OpenCVSource latency: must be in 0..1 s, got {latency!r}")
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise ValueError(f"OpenCVSource device: cannot open camera {device!r}")
        self._cap.set(cv2.CAP_PROP_FPS, fps)
        self.size = size
        self.latency = latency
        self._seq = 0

    def read(self) -> Frame | None:
        if not self._cap.grab():
            return None
        t = time.monotonic() - self.latency
        ok, bgr = self._cap.retrieve()
        if not ok:
            return None
        image = center_crop(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.size)
        frame = Frame(image, t, self._seq)
        self._seq += 1
        return frame

    def close(self) -> None:
        self._cap.release()


class Picamera2Source:
    """The Pi camera through picamera2 (Pi only; not exercised by the tests here).

    640x480 RGB at ``fps``; after ``warmup`` s of automatic exposure and white balance
    both are switched off: fixed exposure ``exposure_us`` and analogue gain ``gain``
    (the original rig: 5 ms, ISO 200), and the colour gains the automatic white balance
    settled on. Frames are centre-cropped to 480x480;
    ``t_capture`` is the exposure start, ``SensorTimestamp - ExposureTime``, on the
    ``time.monotonic`` clock, plus ``stamp_offset`` s (the correction ``check-rig
    --write`` measures when the sensor's stamps disagree with the encoder's view), and
    ``exposure`` the frame's ``ExposureTime``.
    """

    def __init__(
        self,
        fps: float = 60.0,
        exposure_us: int = 5000,
        gain: float = 2.0,
        warmup: float = 2.0,
        stamp_offset: float = 0.0,
    ) -> None:
        from picamera2 import Picamera2  # only on the Pi (optional extra "pi")

        self._cam: Any = Picamera2()
        # picamera2's "BGR888" is stored in R, G, B byte order.
        config = self._cam.create_video_configuration(
            main={"size": (640, 480), "format": "BGR888"},
            controls={"FrameDurationLimits": (round(1e6 / fps), round(1e6 / fps))},
            buffer_count=4,
        )
        self._cam.configure(config)
        self._cam.start()
        time.sleep(warmup)
        settled = self._cam.capture_metadata()
        self._cam.set_controls(
            {
                "AeEnable": False,
                "AwbEnable": False,
                "ExposureTime": exposure_us,
                "AnalogueGain": gain,
                "ColourGains": settled["ColourGains"],
            }
        )
        self._seq = 0
        self._offset = stamp_offset

    def read(self) -> Frame | None:
        with self._cam.captured_request() as request:
            image = center_crop(request.make_array("main"))
            md = request.get_metadata()
        t = (md["SensorTimestamp"] - 1000 * md["ExposureTime"]) * 1e-9 + self._offset
        frame = Frame(np.ascontiguousarray(image), t, self._seq, 1e-6 * md["ExposureTime"])
        self._seq += 1
        return frame

    def close(self) -> None:
        self._cam.stop()
        self._cam.close()
