"""Camera homography from the 12 marker positions of thesis section 3.5.

Two markers sit on the beam's axis at 30 and 60 mm from the pivot; the beam is turned to
``k pi / 3`` (k = 0..5) and each marker is shown alone, giving 12 point pairs (world
``(d cos a, d sin a)``, pixel ``(u, v)``). ``cv2.findHomography`` (normalised DLT, all
points, method 0) fits ``H`` (world m -> pixel); the reprojection error is reported in
mm in the beam plane (pixels mapped back through ``H^-1``). The result lives in the rig
config TOML as a ``[camera]`` table.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from server import tomlio
from server.rig.camera import CameraSource
from server.rig.detect import BallDetector
from sim.camera import CameraModel

#: Marker distances from the pivot along the beam, m.
MARKER_DISTANCES = (0.030, 0.060)
#: Beam angles of the calibration steps, rad.
MARKER_ANGLES = tuple(k * math.pi / 3 for k in range(6))
#: Smallest ratio of the point cloud's two spreads (guards collinear points).
_MIN_SPREAD_RATIO = 1e-3


@dataclass(frozen=True)
class Calibration:
    """A fitted homography with its date, reprojection error and the points behind it."""

    H: tuple[tuple[float, float, float], ...]  # world m -> pixel
    date: str  # ISO 8601 with time zone
    rms_mm: float  # RMS reprojection error in the beam plane, mm
    max_mm: float  # largest reprojection error, mm
    points: tuple[tuple[float, float, float, float], ...]  # (x m, y m, u px, v px)

    def __post_init__(self) -> None:
        H = _matrix("H", self.H)
        try:
            CameraModel(H=H)
        except ValueError as exc:
            raise ValueError(f"camera.H: {exc}") from None
        object.__setattr__(self, "H", tuple(tuple(float(c) for c in row) for row in H))
        try:
            datetime.fromisoformat(self.date)
        except (TypeError, ValueError):
            raise ValueError(f"camera.date: expected an ISO 8601 date, got {self.date!r}") from None
        for name in ("rms_mm", "max_mm"):
            value = getattr(self, name)
            if not _finite_number(value) or not 0 <= value <= 1000:
                raise ValueError(f"camera.{name}: must be a number in 0..1000 mm, got {value!r}")
        rows = self.points if isinstance(self.points, list | tuple) else ()
        if len(rows) < 4 or not all(isinstance(p, list | tuple) and len(p) == 4 for p in rows):
            raise ValueError("camera.points: expected at least 4 rows of [x, y, u, v]")
        if not all(_finite_number(c) for p in rows for c in p):
            raise ValueError("camera.points: all entries must be finite numbers")
        object.__setattr__(self, "points", tuple(tuple(float(c) for c in p) for p in self.points))

    def camera(self) -> CameraModel:
        """The calibrated camera model."""
        return CameraModel(H=np.array(self.H))

    def to_table(self) -> dict[str, Any]:
        return {
            "date": self.date,
            "rms_mm": self.rms_mm,
            "max_mm": self.max_mm,
            "H": [list(row) for row in self.H],
            "points": [list(p) for p in self.points],
        }

    @classmethod
    def from_table(cls, table: dict[str, Any]) -> Calibration:
        """Build from a ``[camera]`` table; a missing or bad field raises ``ValueError``."""
        if not isinstance(table, dict):
            raise ValueError("camera: expected a table")
        fields = ("H", "date", "rms_mm", "max_mm", "points")
        for name in fields:
            if name not in table:
                raise ValueError(f"camera.{name}: missing")
        return cls(**{name: table[name] for name in fields})


def marker_steps() -> list[tuple[float, float]]:
    """The 12 calibration steps in order: ``(beam angle rad, marker distance m)``."""
    return [(a, d) for a in MARKER_ANGLES for d in MARKER_DISTANCES]


def marker_world_points() -> np.ndarray:
    """World coordinates (m) of the markers for the 12 steps, shape ``(12, 2)``."""
    return np.array([(d * math.cos(a), d * math.sin(a)) for a, d in marker_steps()])


def fit_homography(world: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """``H`` (world m -> pixel) by OpenCV's normalised DLT over all point pairs."""
    world = _points("world points", world)
    pixels = _points("pixel points", pixels)
    if len(world) != len(pixels):
        raise ValueError(f"pixel points: expected {len(world)} points, got {len(pixels)}")
    H, _ = cv2.findHomography(world, pixels, 0)
    if H is None or not np.all(np.isfinite(H)):
        raise ValueError("pixel points: no homography fits these points (degenerate layout)")
    return H / H[2, 2]


def reprojection_errors_mm(H: np.ndarray, world: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Distance (mm) in the beam plane between each world point and its pixel mapped back."""
    x, y = CameraModel(H=H).pixel_to_world(pixels[:, 0], pixels[:, 1])
    return 1000.0 * np.hypot(x - world[:, 0], y - world[:, 1])


def calibrate(
    pixels: Sequence[Sequence[float]] | np.ndarray,
    world: np.ndarray | None = None,
    date: str | None = None,
) -> Calibration:
    """The calibration for measured marker pixels (default world: :func:`marker_world_points`)."""
    world = marker_world_points() if world is None else world
    world = _points("world points", world)
    pixels = _points("pixel points", pixels)
    H = fit_homography(world, pixels)
    err = reprojection_errors_mm(H, world, pixels)
    return Calibration(
        H=tuple(map(tuple, H)),
        date=date or datetime.now(UTC).isoformat(timespec="seconds"),
        rms_mm=float(np.sqrt(np.mean(err**2))),
        max_mm=float(err.max()),
        points=tuple(tuple(w) + tuple(p) for w, p in zip(world, pixels, strict=True)),
    )


# -- the rig config file -----------------------------------------------------------------
def load_calibration(path: str | Path) -> Calibration | None:
    """The ``[camera]`` calibration of a rig config, or None when it has none."""
    table = tomlio.read_table(path, "camera")
    return Calibration.from_table(table) if table else None


def save_calibration(path: str | Path, calibration: Calibration) -> None:
    """Write the ``[camera]`` table into the rig config, keeping its other tables."""
    tomlio.update_table(path, "camera", calibration.to_table())


# -- the terminal procedure ----------------------------------------------------------------
def run_terminal_calibration(
    source: CameraSource,
    detector: BallDetector,
    input_fn: Callable[[str], str] = input,
    print_fn: Callable[[str], None] = print,
    samples: int = 15,
    max_frames: int = 60,
) -> Calibration:
    """Guide the user through the 12 marker steps and fit the homography.

    Each step asks for the beam angle and the marker to show, then reads frames until
    ``samples`` detections (at most ``max_frames`` frames) and takes their median. A step
    with too few detections is repeated; answering ``q`` aborts with ``RuntimeError``.
    """
    if not 1 <= samples <= max_frames:
        raise ValueError(f"samples: must be in 1..max_frames={max_frames}, got {samples!r}")
    print_fn("Calibration: 12 steps. Show ONE marker at a time; everything else non-red.")
    pixels: list[tuple[float, float]] = []
    steps = marker_steps()
    for i, (angle, d) in enumerate(steps, 1):
        while True:
            answer = input_fn(
                f"Step {i}/{len(steps)}: turn the beam to {math.degrees(angle):.0f} deg, show "
                f"the marker at {1000 * d:.0f} mm from the pivot, press Enter (q quits): "
            )
            if answer.strip().lower() == "q":
                raise RuntimeError("calibration aborted by the user")
            found = _collect(source, detector, samples, max_frames)
            if len(found) >= samples:
                break
            print_fn(f"  marker found in {len(found)} of {max_frames} frames; adjust and retry")
        u = statistics.median(p[0] for p in found)
        v = statistics.median(p[1] for p in found)
        print_fn(f"  marker at u = {u:.2f} px, v = {v:.2f} px")
        pixels.append((u, v))
    result = calibrate(pixels)
    print_fn(f"Reprojection error: RMS {result.rms_mm:.3f} mm, max {result.max_mm:.3f} mm")
    return result


def _collect(
    source: CameraSource, detector: BallDetector, samples: int, max_frames: int
) -> list[tuple[float, float]]:
    found: list[tuple[float, float]] = []
    for _ in range(max_frames):
        frame = source.read()
        if frame is None:
            raise RuntimeError("calibration: the camera source ended")
        det = detector.detect(frame.image)
        if det.found:
            found.append((det.u, det.v))
            if len(found) >= samples:
                break
    return found


# -- validation helpers --------------------------------------------------------------------
def _finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _matrix(name: str, value: Any) -> np.ndarray:
    try:
        M = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"camera.{name}: expected a 3x3 array of numbers") from None
    if M.shape != (3, 3):
        raise ValueError(f"camera.{name}: expected a 3x3 array, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"camera.{name}: all entries must be finite")
    return M


def _points(name: str, value: Any) -> np.ndarray:
    try:
        P = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected an (N, 2) array of numbers") from None
    if P.ndim != 2 or P.shape[1] != 2:
        raise ValueError(f"{name}: expected an (N, 2) array, got shape {P.shape}")
    if len(P) < 4:
        raise ValueError(f"{name}: need at least 4 points, got {len(P)}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name}: all coordinates must be finite")
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    if s[0] == 0 or s[1] / s[0] < _MIN_SPREAD_RATIO:
        raise ValueError(f"{name}: the points are collinear (or coincide); need a 2-D spread")
    return P
