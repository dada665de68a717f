"""The camera's view of the rig as a plane homography (thesis section 3.5).

World frame: the beam plane, metres, origin at the pivot, ``x`` to the right and ``y``
up as a person facing the rig sees it (the frame of ``sim.geometry`` rotated by the beam
angle ``theta``).

Pixel frame: ``(u, v)`` with ``u`` the column and ``v`` the row of the image array
(``image[v, u]``), pixel centres at integer coordinates, so the 480x480 image covers
``-0.5 <= u, v <= 479.5``. The Pi camera delivers the image upside down, so the origin
pixel ``[0, 0]`` is the *bottom right* corner of the scene: ``u`` grows to the left in
the scene (towards world ``-x``) and ``v`` grows upwards (towards world ``+y``). An image
array shown as-is therefore looks rotated by 180 degrees; ``image[::-1, ::-1]`` is the
upright view.

``H`` maps homogeneous world points to homogeneous pixels:
``(u w, v w, w) = H (x, y, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

#: Image size of the rig's camera (the original RaspiBallPos crop), px.
IMAGE_SIZE = 480

#: Default scale, px/m: about 0.32 m of the beam plane across 480 px, enough for the
#: 0.204 m beam at any angle plus a ball at either end (reach 0.12 m from the pivot).
DEFAULT_SCALE = 1500.0

#: Largest condition number of ``H`` accepted as invertible.
_MAX_COND = 1e12


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Pinhole view of the beam plane: homography ``H`` (world m -> pixel) and image size."""

    H: np.ndarray
    width: int = IMAGE_SIZE
    height: int = IMAGE_SIZE
    _H_inv: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        H = np.array(self.H, dtype=float)
        if H.shape != (3, 3):
            raise ValueError(f"CameraModel.H: expected a 3x3 matrix, got shape {H.shape}")
        if not np.all(np.isfinite(H)):
            raise ValueError("CameraModel.H: all entries must be finite")
        cond = np.linalg.cond(H)
        if not np.isfinite(cond) or cond > _MAX_COND:
            raise ValueError(
                f"CameraModel.H: must be invertible (condition number <= {_MAX_COND:g}), "
                f"got {cond:g}"
            )
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 10000:
                raise ValueError(
                    f"CameraModel.{name}: expected an integer in 1..10000, got {value!r}"
                )
        H.setflags(write=False)
        H_inv = np.linalg.inv(H)
        H_inv.setflags(write=False)
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "_H_inv", H_inv)

    @classmethod
    def default(cls, scale: float = DEFAULT_SCALE) -> CameraModel:
        """The simulated rig's camera: no perspective, ``scale`` px/m, pivot at the centre.

        ``u = 239.5 - scale x`` and ``v = 239.5 + scale y`` (the upside-down image of
        section 3.5); the real rig replaces this with a calibrated ``H``.
        """
        if not 1.0 <= scale <= 1e6:
            raise ValueError(f"CameraModel.default scale: must be in 1..1e6 px/m, got {scale!r}")
        c = (IMAGE_SIZE - 1) / 2
        return cls(H=np.array([[-scale, 0.0, c], [0.0, scale, c], [0.0, 0.0, 1.0]]))

    @property
    def H_inv(self) -> np.ndarray:
        """Pixel -> world homography."""
        return self._H_inv

    def world_to_pixel(self, x: ArrayLike, y: ArrayLike) -> tuple[Any, Any]:
        """Pixel coordinates ``(u, v)`` of world points (m): floats for scalars, else arrays."""
        return _apply(self.H, x, y)

    def pixel_to_world(self, u: ArrayLike, v: ArrayLike) -> tuple[Any, Any]:
        """World coordinates ``(x, y)`` (m) of pixels: floats for scalars, else arrays."""
        return _apply(self._H_inv, u, v)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (
            self.width == other.width
            and self.height == other.height
            and bool(np.array_equal(self.H, other.H))
        )

    def __hash__(self) -> int:
        return hash((self.width, self.height, self.H.tobytes()))


def _apply(M: np.ndarray, a: ArrayLike, b: ArrayLike) -> tuple[Any, Any]:
    if isinstance(a, float | int) and isinstance(b, float | int):  # one point: no arrays
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = M.tolist()
        w = m20 * a + m21 * b + m22
        return (m00 * a + m01 * b + m02) / w, (m10 * a + m11 * b + m12) / w
    a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    w = M[2, 0] * a + M[2, 1] * b + M[2, 2]
    p = (M[0, 0] * a + M[0, 1] * b + M[0, 2]) / w
    q = (M[1, 0] * a + M[1, 1] * b + M[1, 2]) / w
    if p.ndim == 0:
        return float(p), float(q)
    return p, q
