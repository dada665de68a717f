"""The path of the ball centre around the beam, in the beam frame, by arc length.

The beam frame has its origin at the pivot, x along the beam (the thesis's d) and y
out of the top face. A ball in contact has its centre on a stadium at distance
``R = r1 + r2`` from the beam's core segment ``[-d1/2, d1/2] x {0}``. The arc length
``s`` runs counter-clockwise from the right edge of the top face through four
segments:

====  ==========  ==========================================  ========================
seg   contact     position                                    thesis coordinate
====  ==========  ==========================================  ========================
0     top face    ``(d, R)``                                  ``d = d1/2 - s``
1     left end    ``(-d1/2 - R cos a, -R sin a)``             ``alpha`` from -pi/2 to pi/2
2     bottom face ``(d, -R)``                                 ``d`` from -d1/2 to d1/2
3     right end   ``(d1/2 + R cos a, R sin a)``               ``alpha`` from -pi/2 to pi/2
====  ==========  ==========================================  ========================

On both ends ``alpha`` grows counter-clockwise and is 0 at the tip, as in eq. 5.15 for
the right end (which the thesis balances at theta = pi/2). Each segment's formulas are
valid beyond its ends too, so an integrator step may overshoot a boundary while an
event is being located.
"""

from __future__ import annotations

import math

FLAT_SEGMENTS = (0, 2)
SEGMENT_NAMES = ("top", "left", "bottom", "right")


class Stadium:
    """Arc-length geometry of the ball-centre path for one set of dimensions."""

    def __init__(self, d1: float, R: float) -> None:
        self.d1 = d1
        self.R = R
        half_turn = math.pi * R
        #: Start of each segment's arc length; ``bounds[4]`` is the perimeter.
        self.bounds = (0.0, d1, d1 + half_turn, 2 * d1 + half_turn, 2 * d1 + 2 * half_turn)
        self.perimeter = self.bounds[4]

    def segment_of(self, s: float) -> int:
        s = s % self.perimeter
        for seg in range(3, -1, -1):
            if s >= self.bounds[seg]:
                return seg
        return 0

    def frame(self, seg: int, s: float) -> tuple[float, float, float, float, float]:
        """``(px, py, tx, ty, kappa)``: position, unit tangent and curvature at ``s``.

        The outward normal is ``(ty, -tx)``.
        """
        d1, R = self.d1, self.R
        u = s - self.bounds[seg]
        if seg == 0:
            return 0.5 * d1 - u, R, -1.0, 0.0, 0.0
        if seg == 2:
            return -0.5 * d1 + u, -R, 1.0, 0.0, 0.0
        beta = 0.5 * math.pi + u / R if seg == 1 else -0.5 * math.pi + u / R
        c, sn = math.cos(beta), math.sin(beta)
        cx = -0.5 * d1 if seg == 1 else 0.5 * d1
        return cx + R * c, R * sn, -sn, c, 1.0 / R

    # -- thesis coordinates -------------------------------------------------------------
    def to_thesis(self, seg: int, s: float, s_dot: float) -> tuple[float, float]:
        """``(d, d_dot)`` on a face or ``(alpha, alpha_dot)`` on an end."""
        u = s - self.bounds[seg]
        if seg == 0:
            return 0.5 * self.d1 - u, -s_dot
        if seg == 2:
            return -0.5 * self.d1 + u, s_dot
        return -0.5 * math.pi + u / self.R, s_dot / self.R

    def from_thesis(self, seg: int, q: float, q_dot: float) -> tuple[float, float]:
        """Inverse of :meth:`to_thesis`: ``(s, s_dot)``."""
        b = self.bounds[seg]
        if seg == 0:
            return b + 0.5 * self.d1 - q, -q_dot
        if seg == 2:
            return b + q + 0.5 * self.d1, q_dot
        return b + (q + 0.5 * math.pi) * self.R, q_dot * self.R

    def closest(self, bx: float, by: float) -> tuple[int, float, float]:
        """Closest point of the path to a beam-frame point: ``(seg, s, signed distance)``.

        The distance is from the core segment minus ``R``: negative inside the path.
        """
        half = 0.5 * self.d1
        cx = min(max(bx, -half), half)
        dist = math.hypot(bx - cx, by) - self.R
        if -half < bx < half:
            seg = 0 if by >= 0 else 2
            s, _ = self.from_thesis(seg, bx, 0.0)
        else:
            seg = 3 if bx >= half else 1
            # alpha measured from the tip, counter-clockwise (see the module table)
            alpha = math.atan2(by, bx - cx) if seg == 3 else math.atan2(-by, cx - bx)
            alpha = min(max(alpha, -0.5 * math.pi), 0.5 * math.pi)
            s, _ = self.from_thesis(seg, alpha, 0.0)
        return seg, s, dist

    def core_distance(self, bx: float, by: float) -> float:
        """Distance of a beam-frame point from the path (negative inside)."""
        half = 0.5 * self.d1
        cx = min(max(bx, -half), half)
        return math.hypot(bx - cx, by) - self.R
