"""Ball detection in camera frames: the coarse-then-window trick of RaspiBallPos.

1. Grey image as a weighted channel sum (``[1, -0.5, -0.5] . RGB`` for a reddish ball).
2. Coarse pass: the grey value of every ``downsample``-th pixel; the brightest sample
   above the threshold is the coarse hit (no hit: "not found").
3. Fine pass: a ``window`` x ``window`` full-resolution crop around the hit, thresholded;
   the largest connected blob's moments give the centroid and area. A blob that touches
   the crop's border is re-centred once (the coarse hit may lie off the ball's centre);
   one that still touches it is larger than the window and not the ball.
4. Area gate: a blob outside ``[min_area, max_area]`` px is "not found".

Pixel coordinates follow :mod:`sim.camera`: ``u`` is the column, ``v`` the row, pixel
centres at integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DetectorConfig:
    """Tuning of :class:`BallDetector`; every field is checked with its range."""

    weights: tuple[float, float, float] = (1.0, -0.5, -0.5)  # grey = weights . (R, G, B)
    threshold: float = 50.0  # grey level a ball pixel exceeds, 0..255 scale
    min_area: float = 20.0  # smallest blob accepted as the ball, px
    max_area: float = 2500.0  # largest blob accepted as the ball, px
    downsample: int = 8  # coarse pass samples every n-th pixel
    window: int = 64  # side of the full-resolution window, px

    def __post_init__(self) -> None:
        w = tuple(self.weights)
        if len(w) != 3 or not all(_is_number(c) and math.isfinite(c) for c in w):
            raise ValueError(f"DetectorConfig.weights: expected 3 finite numbers, got {w!r}")
        if not any(c > 0 for c in w) or max(abs(c) for c in w) > 10:
            raise ValueError(
                f"DetectorConfig.weights: need a positive weight and all |w| <= 10, got {w!r}"
            )
        object.__setattr__(self, "weights", tuple(float(c) for c in w))
        for name, low, high in (("downsample", 1, 32), ("window", 8, 480)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ValueError(
                    f"DetectorConfig.{name}: expected an integer in {low}..{high}, got {value!r}"
                )
        _check_range("threshold", self.threshold, 0.0, 2550.0, strict_low=True)
        _check_range("min_area", self.min_area, 1.0, 1e6)
        _check_range("max_area", self.max_area, self.min_area, float(self.window) ** 2)


@dataclass(frozen=True)
class Detection:
    """Result for one frame: centroid (px) and blob area (px^2); NaN when not found."""

    found: bool
    u: float = math.nan
    v: float = math.nan
    area: float = 0.0


NOT_FOUND = Detection(False)


class BallDetector:
    """Finds the ball's centroid in an RGB frame (``H x W x 3`` uint8)."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        self._w = np.asarray(self.config.weights, dtype=np.float32)

    def grey(self, rgb: np.ndarray) -> np.ndarray:
        """Weighted channel sum as float32 (the image the threshold applies to)."""
        return rgb.astype(np.float32) @ self._w

    def detect(self, frame: np.ndarray) -> Detection:
        """Centroid of the ball in ``frame``; ``found=False`` when there is none."""
        if not (
            isinstance(frame, np.ndarray)
            and frame.ndim == 3
            and frame.shape[2] == 3
            and frame.dtype == np.uint8
        ):
            shape = getattr(frame, "shape", None)
            raise ValueError(f"detect frame: expected an HxWx3 uint8 array, got {shape!r}")
        cfg = self.config
        n = cfg.downsample
        coarse = self.grey(frame[n // 2 :: n, n // 2 :: n])
        k = int(np.argmax(coarse))
        i, j = divmod(k, coarse.shape[1])
        if coarse[i, j] <= cfg.threshold:
            return NOT_FOUND
        cu, cv = n // 2 + j * n, n // 2 + i * n
        blob = self._window_blob(frame, cu, cv)
        if blob is not None and blob[3]:
            blob = self._window_blob(frame, round(blob[0]), round(blob[1]))
        if blob is None or blob[3]:  # nothing, or a blob larger than the window
            return NOT_FOUND
        u, v, area, _ = blob
        if not cfg.min_area <= area <= cfg.max_area:
            return NOT_FOUND
        return Detection(True, u, v, area)

    def _window_blob(
        self, frame: np.ndarray, cu: int, cv: int
    ) -> tuple[float, float, float, bool] | None:
        """``(u, v, area, touches_border)`` of the largest blob in the window, or None."""
        h, w = frame.shape[:2]
        half = self.config.window // 2
        u0, v0 = max(cu - half, 0), max(cv - half, 0)
        u1, v1 = min(cu + half, w), min(cv + half, h)
        mask = (self.grey(frame[v0:v1, u0:u1]) > self.config.threshold).astype(np.uint8)
        count, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if count < 2:
            return None
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, bw, bh, area = stats[best]
        touches = (x == 0 and u0 > 0) or (y == 0 and v0 > 0)
        touches |= (x + bw == mask.shape[1] and u1 < w) or (y + bh == mask.shape[0] and v1 < h)
        cx, cy = centroids[best]
        return u0 + float(cx), v0 + float(cy), float(area), bool(touches)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_range(name: str, value: object, low: float, high: float, strict_low=False) -> None:
    ok = _is_number(value) and math.isfinite(value)
    ok = ok and (value > low if strict_low else value >= low) and value <= high
    if not ok:
        lo = f"> {low:g}" if strict_low else f">= {low:g}"
        raise ValueError(f"DetectorConfig.{name}: must be {lo} and <= {high:g}, got {value!r}")
