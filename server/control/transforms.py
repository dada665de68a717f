"""Camera world coordinates to the thesis's generalized coordinates, and back (section 5.5).

Frames and signs follow :mod:`sim.geometry`: the world frame has its origin at the pivot,
x to the right and y up; the beam frame is the world frame turned by ``theta``
(counter-clockwise positive), x along the beam (the thesis's ``d``), y out of the top face.
On a rounded end ``alpha`` grows counter-clockwise and is 0 at the tip.

``height`` is the distance of the ball centre from the beam's core segment. It defaults
to ``Params.h12`` (24.3 mm: the ball centre in the groove, as in (5.28)); the simulation's
contact model puts the centre at ``Params.R = r1 + r2`` (27.3 mm), so pass
``height=params.R`` to draw a marker exactly where the simulated ball sits. ``d`` and
``alpha`` themselves do not depend on the height: the point P of (5.28) lies on the beam's
normal through the pivot, so it drops out of the projection (5.27), and the angle on the
end is measured about the end's centre.
"""

from __future__ import annotations

import math

from sim import Params

_DEFAULT = Params.thesis()
ENDS = ("right", "left")
FACES = ("top", "bottom")


def to_beam_frame(x: float, y: float, theta: float) -> tuple[float, float]:
    """A world point (m) in the beam frame: ``Rot(-theta) (x, y)``."""
    c, s = math.cos(theta), math.sin(theta)
    return c * x + s * y, -s * x + c * y


def signed_distance(x: float, y: float, theta: float, height: float = _DEFAULT.h12) -> float:
    """Eq. (5.27)-(5.28): ``d = (cos th, sin th) . ((x, y) - Rot(th) (0, height))``, m."""
    px, py = -height * math.sin(theta), height * math.cos(theta)
    return math.cos(theta) * (x - px) + math.sin(theta) * (y - py)


def distance_to_world(
    d: float, theta: float, height: float = _DEFAULT.h12, face: str = "top"
) -> tuple[float, float]:
    """Inverse of :func:`signed_distance`: the world point of a ball at ``d`` on a face, m.

    ``face="bottom"`` puts the point on the other flat face (beam-frame y = -height).
    """
    if face not in FACES:
        raise ValueError(f"face: must be one of {', '.join(FACES)}, got {face!r}")
    by = height if face == "top" else -height
    c, s = math.cos(theta), math.sin(theta)
    return c * d - s * by, s * d + c * by


def _end_centre_x(end: str, params: Params) -> float:
    if end not in ENDS:
        raise ValueError(f"end: must be one of {', '.join(ENDS)}, got {end!r}")
    return 0.5 * params.d1 if end == "right" else -0.5 * params.d1


def end_angle(
    x: float, y: float, theta: float, end: str = "right", params: Params = _DEFAULT
) -> float:
    """Eq. (5.29)-(5.30) for any ``theta``: the ball's angle on a rounded end, rad.

    The thesis writes ``alpha = -atan((x - Px) / (y - Py))`` for the vertical beam
    (theta = pi/2, P the end's centre); here the point is taken relative to the end's
    centre in the beam frame and ``atan2`` gives the angle from the tip, counter-clockwise,
    in (-pi, pi].
    """
    cx = _end_centre_x(end, params)
    bx, by = to_beam_frame(x, y, theta)
    if end == "right":
        return math.atan2(by, bx - cx)
    return math.atan2(-by, cx - bx)


def end_angle_to_world(
    alpha: float,
    theta: float,
    end: str = "right",
    height: float = _DEFAULT.h12,
    params: Params = _DEFAULT,
) -> tuple[float, float]:
    """Inverse of :func:`end_angle`: the world point at ``alpha`` on an end, ``height`` out."""
    cx = _end_centre_x(end, params)
    sign = 1.0 if end == "right" else -1.0
    bx = cx + sign * height * math.cos(alpha)
    by = sign * height * math.sin(alpha)
    c, s = math.cos(theta), math.sin(theta)
    return c * bx - s * by, s * bx + c * by
