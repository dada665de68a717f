"""The ball's rolling friction fitted to its motion on the top face, before the revolve.

The revolve's turn works only within about 12 % of the model's ``b2/m2`` (the friction
drags the ball along with the turning beam; ``docs/manoeuvres.md``), and the tuned and
identified frictions of the thesis differ thirtyfold. On a face the friction is the
ball's only strong damping (time constant ``m22 / (e^2 b2)`` = 0.06 s with the tuned
value), so the ball's speed follows the beam's tilt closely and the ratio of the two
measures the friction.

:class:`FrictionFit` integrates the face's ball equation (the model's row for ``s``,
:func:`sim.model.flat_accel`) along the encoder's beam angle for a grid of friction
scales at once. The equation is linear in the ball's state, so for each scale the ball's
path is a particular solution plus the initial place and rate times two homogeneous
ones; a least-squares fit of those two to the camera frames leaves a residual per scale,
and the scale with the least residual (refined by a parabola) is the estimate. The
ball's mass enters only as ``b2 / m2`` (the face's ``m12`` and ``m22`` scale with it), so
what is fitted is the friction relative to the mass, reported as the ``b2`` that goes
with the nominal mass.
"""

from __future__ import annotations

import math

import numpy as np

from sim.model import Dynamics

#: The friction scales tried, as multiples of the nominal b2.
SCALES = np.linspace(0.5, 1.5, 101)
#: Fewest camera frames, and least ball travel (m), to trust a fit.
MIN_FRAMES, MIN_TRAVEL = 20, 0.004


class FrictionFit:
    """Collects the beam's ticks and the ball's frames on the top face; :meth:`scale` fits.

    ``start(t, theta, theta_dot)`` begins at a tick, ``tick(t, theta, theta_dot)`` adds
    each later one, ``frame(t_capture, d)`` a camera measurement of the ball's place.
    """

    def __init__(self, dyn: Dynamics) -> None:
        k = dyn.constants(0)
        self.k = k
        self.b2 = SCALES * k.b2  # (M,)
        self.ticks: list[tuple[float, float, float]] = []
        self.paths: list[np.ndarray] = []  # per tick: s of (particular, unit s0, unit v0)
        self.frames: list[tuple[float, float]] = []
        self._y: np.ndarray | None = None

    def start(self, t: float, theta: float, theta_dot: float) -> None:
        k, m = self.k, len(SCALES)
        y = np.zeros((2, 3, m))  # (s, w) of the particular and the two homogeneous paths
        y[1, 0] = k.m12c * theta_dot  # w = m12 theta_dot + m22 s_dot with s_dot = 0
        y[0, 1] = 1.0
        y[1, 2] = k.m22
        self._y = y
        self.ticks, self.paths, self.frames = [(t, theta, theta_dot)], [y[0].copy()], []

    def _rate(self, y: np.ndarray, th: float, thd: float) -> np.ndarray:
        """``(s_dot, w_dot)``; ``w`` is the ball row's momentum ``m12 theta_dot + m22 s_dot``."""
        k = self.k
        forced = np.array([1.0, 0.0, 0.0])[:, None]  # the beam's terms drive only the first
        s, w = y
        sd = (w - forced * k.m12c * thd) / k.m22
        wd = -self.b2 * k.e * (k.c * thd * forced + k.e * sd) + k.m2 * k.tx * k.tx * thd**2 * s
        wd = wd + forced * k.m2 * k.tx * (k.x0 * thd**2 - k.g * math.sin(th))
        return np.stack([sd, wd])

    def tick(self, t: float, theta: float, theta_dot: float) -> None:
        """Step every path to ``t`` (RK4, the beam linear in between)."""
        if self._y is None:
            return
        t0, th0, thd0 = self.ticks[-1]
        h = t - t0
        if h <= 0:
            return
        mid = (0.5 * (th0 + theta), 0.5 * (thd0 + theta_dot))
        y = self._y
        k1 = self._rate(y, th0, thd0)
        k2 = self._rate(y + 0.5 * h * k1, *mid)
        k3 = self._rate(y + 0.5 * h * k2, *mid)
        k4 = self._rate(y + h * k3, theta, theta_dot)
        self._y = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.ticks.append((t, theta, theta_dot))
        self.paths.append(self._y[0].copy())

    def frame(self, t_capture: float, d: float) -> None:
        """A camera frame of the ball at ``d`` m on the top face, captured at ``t_capture``."""
        if self._y is not None and math.isfinite(d) and t_capture >= self.ticks[0][0]:
            self.frames.append((t_capture, d))

    def scale(self) -> float | None:
        """The fitted b2 as a multiple of the nominal, or None if the data cannot tell.

        Only frames captured up to the newest tick count. None with fewer than
        :data:`MIN_FRAMES` frames, less than :data:`MIN_TRAVEL` of travel, or the best
        fit at the grid's edge.
        """
        t_last = self.ticks[-1][0] if self.ticks else -math.inf
        frames = [(tc, d) for tc, d in self.frames if tc <= t_last]
        if len(frames) < MIN_FRAMES:
            return None
        tc, d = np.array(frames).T
        if np.ptp(d) < MIN_TRAVEL:
            return None
        times = np.array([t for t, _, _ in self.ticks])
        paths = np.array(self.paths)  # (ticks, 3, M)
        i = np.clip(np.searchsorted(times, tc), 1, len(times) - 1)
        f = ((tc - times[i - 1]) / (times[i] - times[i - 1]))[:, None, None]
        at = paths[i - 1] * (1 - f) + paths[i] * f  # (frames, 3, M)
        s = (d - self.k.x0) / self.k.tx
        res = np.empty(len(SCALES))
        for j in range(len(SCALES)):
            A = at[:, 1:, j]
            r = s - at[:, 0, j]
            coef, *_ = np.linalg.lstsq(A, r, rcond=None)
            res[j] = float(np.sum((r - A @ coef) ** 2))
        j = int(np.argmin(res))
        if j in (0, len(SCALES) - 1):
            return None
        a, b, c = res[j - 1 : j + 2]
        shift = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c > 0 else 0.0
        step = SCALES[1] - SCALES[0]
        return float(SCALES[j] + shift * step)
