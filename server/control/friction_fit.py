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

import bisect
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
    Each frame goes into every scale's normal equations as it comes (a few microseconds),
    so :meth:`scale`, called in the tick that starts the turn, only solves them.
    """

    def __init__(self, dyn: Dynamics) -> None:
        k = dyn.constants(0)
        self.k = k
        self._be = SCALES * k.b2 * k.e  # (M,): the friction's terms of each scale
        self._bee = self._be * k.e
        self.ticks: list[tuple[float, float, float]] = []
        self.paths: list[np.ndarray] = []  # per tick: s of (particular, unit s0, unit v0)
        self._y: tuple[np.ndarray, np.ndarray] | None = None
        self._clear()

    def _clear(self) -> None:
        m = len(SCALES)
        self._pending: list[tuple[float, float]] = []  # frames captured after the last tick
        self._ata, self._atr, self._rr = np.zeros((m, 2, 2)), np.zeros((m, 2)), np.zeros(m)
        self.n_frames = 0
        self._d_range = (math.inf, -math.inf)

    def start(self, t: float, theta: float, theta_dot: float) -> None:
        k, m = self.k, len(SCALES)
        s, w = np.zeros((3, m)), np.zeros((3, m))  # the particular and two homogeneous paths
        w[0] = k.m12c * theta_dot  # w = m12 theta_dot + m22 s_dot with s_dot = 0
        s[1] = 1.0
        w[2] = k.m22
        self._y = (s, w)
        self.ticks, self.paths = [(t, theta, theta_dot)], [s.copy()]
        self._clear()

    def _rate(self, s: np.ndarray, w: np.ndarray, th: float, thd: float):
        """``(s_dot, w_dot)``; ``w`` is the ball row's momentum ``m12 theta_dot + m22 s_dot``.
        The beam's own terms drive only the particular path (row 0)."""
        k = self.k
        sd = w / k.m22
        sd[0] -= k.m12c * thd / k.m22
        wd = k.m2 * k.tx * k.tx * thd * thd * s - self._bee * sd
        wd[0] += -self._be * k.c * thd + k.m2 * k.tx * (k.x0 * thd * thd - k.g * math.sin(th))
        return sd, wd

    def tick(self, t: float, theta: float, theta_dot: float) -> None:
        """Step every path to ``t`` (RK4, the beam linear in between)."""
        if self._y is None:
            return
        t0, th0, thd0 = self.ticks[-1]
        h = t - t0
        if h <= 0:
            return
        mid = (0.5 * (th0 + theta), 0.5 * (thd0 + theta_dot))
        s, w = self._y
        a1, b1 = self._rate(s, w, th0, thd0)
        a2, b2 = self._rate(s + 0.5 * h * a1, w + 0.5 * h * b1, *mid)
        a3, b3 = self._rate(s + 0.5 * h * a2, w + 0.5 * h * b2, *mid)
        a4, b4 = self._rate(s + h * a3, w + h * b3, theta, theta_dot)
        s = s + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        w = w + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
        self._y = (s, w)
        self.ticks.append((t, theta, theta_dot))
        self.paths.append(s)
        if self._pending:
            waiting, self._pending = self._pending, []
            for frame in waiting:
                self.frame(*frame)

    def frame(self, t_capture: float, d: float) -> None:
        """A camera frame of the ball at ``d`` m on the top face, captured at ``t_capture``:
        added to the fit once a tick at or after its capture is in."""
        ticks = self.ticks
        if self._y is None or not math.isfinite(d) or t_capture < ticks[0][0]:
            return
        if t_capture > ticks[-1][0] or len(ticks) < 2:
            self._pending.append((t_capture, d))
            return
        i = bisect.bisect_left(ticks, t_capture, key=lambda tick: tick[0])
        i = min(max(i, 1), len(ticks) - 1)
        f = (t_capture - ticks[i - 1][0]) / (ticks[i][0] - ticks[i - 1][0])
        at = self.paths[i - 1] * (1 - f) + self.paths[i] * f  # (3, M): the paths then
        A = at[1:]  # (2, M): the initial place's and rate's paths
        r = (d - self.k.x0) / self.k.tx - at[0]  # (M,): what they must explain
        self._ata += np.einsum("im,jm->mij", A, A)
        self._atr += (A * r).T
        self._rr += r * r
        self.n_frames += 1
        lo, hi = self._d_range
        self._d_range = (min(lo, d), max(hi, d))

    def scale(self) -> float | None:
        """The fitted b2 as a multiple of the nominal, or None if the data cannot tell.

        Only frames captured up to the newest tick count. None with fewer than
        :data:`MIN_FRAMES` frames, less than :data:`MIN_TRAVEL` of travel, or the best
        fit at the grid's edge.
        """
        lo, hi = self._d_range
        if self.n_frames < MIN_FRAMES or hi - lo < MIN_TRAVEL:
            return None
        # every scale's two-parameter least squares at once (its normal equations)
        coef = np.linalg.solve(self._ata, self._atr[..., None])[..., 0]
        res = self._rr - np.einsum("mi,mi->m", coef, self._atr)
        j = int(np.argmin(res))
        if j in (0, len(SCALES) - 1):
            return None
        a, b, c = res[j - 1 : j + 2]
        shift = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c > 0 else 0.0
        step = SCALES[1] - SCALES[0]
        return float(SCALES[j] + shift * step)
