"""Synthetic camera frames of the rig, as the Pi camera sees it (thesis section 3.5).

A dark background, the beam (a stadium: flat faces of length ``d1``, half-round ends of
radius ``r1``) rotated by ``theta`` about the pivot, and a lit reddish ball of radius
``r2``, all seen through a :class:`sim.camera.CameraModel` (upside-down pixel frame).

Accuracy: the ball is rendered by 4x4 supersampling of the exact world disc through the
camera's inverse homography, so its image is anti-aliased to 1/16 px^2 per pixel (the
detector's binary-moments centroid finds the projected centre within 0.07 px RMS, see
``benchmarks/detect_speed.py``); the beam is an anti-aliased polygon with 1/16 px vertex
precision.

Colours: the detector's grey image is ``[1, -0.5, -0.5] . RGB`` (the original rig's
weights for a reddish ball). Background and beam are neutral grey, so both give grey 0:
the ball's anti-aliased edge blends to the same grey whether it lies over the beam or
over the background, and a ball partly in front of the beam is not biased.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from sim.camera import CameraModel
from sim.params import Params

BACKGROUND_RGB = (22, 22, 22)
BEAM_RGB = (105, 105, 105)
BALL_RGB = (215, 55, 45)

#: Sub-samples per pixel side for the ball.
_SUPERSAMPLE = 4
#: Fixed-point bits for the beam polygon's vertices (cv2 ``shift``).
_SHIFT = 4
#: Vertices per half-round end of the beam.
_END_VERTICES = 24
#: Brightness at the ball's rim relative to its centre (a sphere lit from the camera).
_RIM_BRIGHTNESS = 0.6


def camera_frame(
    theta: float,
    ball_xy: tuple[float, float] | np.ndarray | None,
    camera: CameraModel | None = None,
    params: Params | None = None,
    *,
    noise_std: float = 0.0,
    rng: np.random.Generator | None = None,
    background_rgb: tuple[int, int, int] = BACKGROUND_RGB,
    beam_rgb: tuple[int, int, int] = BEAM_RGB,
    ball_rgb: tuple[int, int, int] = BALL_RGB,
) -> np.ndarray:
    """Render one ``height x width x 3`` uint8 RGB frame.

    ``theta``: beam angle, rad (counter-clockwise as seen facing the rig); ``ball_xy``:
    ball centre in the world frame, m, or ``None`` for a frame without the ball; an
    ``N x 2`` array of centres is the ball's path over the exposure, rendered as the mean
    of their images (motion blur); ``noise_std``: Gaussian pixel noise in grey levels
    (0-255) drawn from ``rng``.
    """
    camera = camera or CameraModel.default()
    params = params or Params.thesis()
    if not math.isfinite(theta):
        raise ValueError(f"camera_frame theta: must be finite, got {theta!r}")
    if ball_xy is not None:
        centres = np.array(ball_xy, dtype=float).reshape(-1, 2)
        if not (len(centres) and np.all(np.isfinite(centres))):
            raise ValueError(f"camera_frame ball_xy: must be finite (x, y) in m, got {ball_xy!r}")
    if not 0.0 <= noise_std <= 100.0:
        raise ValueError(
            f"camera_frame noise_std: must be in 0..100 grey levels, got {noise_std!r}"
        )
    if noise_std > 0 and rng is None:
        raise ValueError("camera_frame rng: a numpy Generator is needed when noise_std > 0")

    frame = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
    frame[:] = background_rgb
    _draw_beam(frame, camera, params, theta, beam_rgb)
    if ball_xy is not None:
        _draw_disc(frame, camera, centres, params.r2, ball_rgb)
    if noise_std > 0:
        frame = _add_noise(frame, noise_std, rng)
    return frame


def _add_noise(frame: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """Add Gaussian noise rounded to grey levels, by inverse-CDF lookup of random uint16.

    Exact for the rounded output (quantiles of 65536 equal-probability bins, tails to
    4.3 std) and about 4x faster than drawing float normals for a whole frame.
    """
    idx = np.frombuffer(rng.bytes(2 * frame.size), dtype=np.uint16).reshape(frame.shape)
    noisy = frame.astype(np.int16) + _noise_table(std)[idx]
    np.clip(noisy, 0, 255, out=noisy)
    return noisy.astype(np.uint8)


@functools.lru_cache(maxsize=8)
def _noise_table(std: float) -> np.ndarray:
    from scipy import special  # here: a module that imports this one need not load scipy

    p = (np.arange(65536) + 0.5) / 65536
    return np.rint(std * special.ndtri(p)).astype(np.int16)


def beam_outline(theta: float, params: Params) -> np.ndarray:
    """World coordinates (m) of the beam's stadium outline, shape ``(2 * 24, 2)``."""
    half, r = params.d1 / 2, params.r1
    a = np.linspace(-math.pi / 2, math.pi / 2, _END_VERTICES)
    right = np.column_stack((half + r * np.cos(a), r * np.sin(a)))
    left = np.column_stack((-half - r * np.cos(a), -r * np.sin(a)))
    pts = np.vstack((right, left))
    c, s = math.cos(theta), math.sin(theta)
    return pts @ np.array([[c, s], [-s, c]])


def _draw_beam(
    frame: np.ndarray, camera: CameraModel, params: Params, theta: float, rgb: tuple[int, int, int]
) -> None:
    pts = beam_outline(theta, params)
    u, v = camera.world_to_pixel(pts[:, 0], pts[:, 1])
    poly = np.rint(np.column_stack((u, v)) * (1 << _SHIFT)).astype(np.int32)
    cv2.fillPoly(frame, [poly], rgb, lineType=cv2.LINE_AA, shift=_SHIFT)


def _draw_disc(
    frame: np.ndarray,
    camera: CameraModel,
    centres: np.ndarray,
    radius: float,
    rgb: tuple[int, int, int],
) -> None:
    """Blend a shaded world disc into ``frame`` by supersampling its pixel bounding box;
    several ``centres`` (``N x 2``, m) blend the mean of their discs (a blurred ball)."""
    a = np.linspace(0, 2 * math.pi, 32, endpoint=False)
    u, v = camera.world_to_pixel(
        (centres[:, :1] + radius * np.cos(a)).ravel(), (centres[:, 1:] + radius * np.sin(a)).ravel()
    )
    h, w = frame.shape[:2]
    u0, u1 = max(int(np.floor(u.min())) - 2, 0), min(int(np.ceil(u.max())) + 3, w)
    v0, v1 = max(int(np.floor(v.min())) - 2, 0), min(int(np.ceil(v.max())) + 3, h)
    if u0 >= u1 or v0 >= v1:
        return
    n = _SUPERSAMPLE
    offsets = (np.arange(n) + 0.5) / n - 0.5
    su = (np.arange(u0, u1)[:, None] + offsets).ravel()
    sv = (np.arange(v0, v1)[:, None] + offsets).ravel()
    x, y = camera.pixel_to_world(su[None, :], sv[:, None])
    rows, cols = v1 - v0, u1 - u0
    cover = np.zeros((rows, cols, 1))
    light = np.zeros((rows, cols, 1))
    for cx, cy in centres:
        rho2 = ((x - cx) ** 2 + (y - cy) ** 2) / radius**2
        inside = rho2 < 1.0
        shade = np.where(
            inside, _RIM_BRIGHTNESS + (1 - _RIM_BRIGHTNESS) * np.sqrt(np.clip(1 - rho2, 0, 1)), 0.0
        )
        cover += inside.reshape(rows, n, cols, n).mean(axis=(1, 3))[..., None]
        light += shade.reshape(rows, n, cols, n).mean(axis=(1, 3))[..., None]
    cover /= len(centres)
    light /= len(centres)
    patch = frame[v0:v1, u0:u1].astype(np.float64)
    patch = patch * (1 - cover) + light * np.asarray(rgb, dtype=np.float64)
    frame[v0:v1, u0:u1] = np.rint(np.clip(patch, 0, 255)).astype(np.uint8)
