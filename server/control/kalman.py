"""A linear Kalman filter that applies camera measurements at their capture time.

The camera reports the ball with a latency of tens of milliseconds. :class:`DelayedKalman`
keeps a short history of its estimates and of the inputs it was driven with; a
measurement taken at ``t_capture`` rewinds to the stored estimate just before that time,
is applied there, and the stored inputs are replayed up to now. Measurements older than
the history, not newer than the last one applied, from the future, or duplicates are
ignored and counted.

:class:`BallKalman` is the filter the model-based pipeline uses: the ball's ``(d, d_dot)``
driven by the encoder's ``(theta, theta_dot)`` and the torque. The beam states need no
estimation (the encoder measures them every tick, far better than a model could predict
them); the ball row of the linearized balancing model, ``d'' = a . (theta, theta_dot,
d, d_dot) + b tau``, is exact to first order given those measured inputs, so a 2-state
filter carries all the model knowledge of a 4-state one without being pulled by motor
model errors in the beam rows.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from server.control.discrete import process_noise, zoh
from server.control.pid import check_dt

#: Camera noise the defaults are tuned for (the thesis saw +-0.5 mm at rest), m.
CAMERA_NOISE = 5e-4
#: Default white-noise acceleration density on the ball, (m/s^2)^2 s.
BALL_ACCEL_NOISE = 0.01


@dataclass
class _Node:
    t: float
    x: np.ndarray
    P: np.ndarray
    u: np.ndarray | None  # input held from t until the next node (None: not yet known)


@dataclass
class MeasurementCounters:
    """How many measurements were applied, and why the others were not."""

    applied: int = 0
    no_ball: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    too_old: int = 0
    future: int = 0


class DelayedKalman:
    """Continuous linear model ``x' = A x + B u + w``, discrete measurements ``z = H x + v``.

    ``Q`` is the continuous process-noise density (discretized exactly, Van Loan), ``R``
    the measurement covariance. ``history`` (s) bounds how far back a measurement may be.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        H: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        history: float = 0.25,
    ) -> None:
        self.A, self.B = np.atleast_2d(A).astype(float), np.atleast_2d(B).astype(float)
        self.H, self.Q = np.atleast_2d(H).astype(float), np.atleast_2d(Q).astype(float)
        self.R = np.atleast_2d(R).astype(float)
        n, m = self.A.shape[0], self.B.shape[1]
        if self.A.shape != (n, n) or self.B.shape[0] != n or self.H.shape[1] != n:
            raise ValueError(
                f"A, B, H: shapes {self.A.shape}, {self.B.shape}, {self.H.shape} do not fit"
            )
        if self.Q.shape != (n, n) or self.R.shape != (self.H.shape[0],) * 2:
            raise ValueError(f"Q, R: need shapes {(n, n)} and {(self.H.shape[0],) * 2}")
        if not history > 0:
            raise ValueError(f"history: must be > 0 s, got {history!r}")
        self.n, self.m, self.history = n, m, float(history)
        self._cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.reset(np.zeros(n), np.eye(n))

    # -- state ----------------------------------------------------------------------------
    def reset(self, x0: np.ndarray, P0: np.ndarray, t: float = 0.0) -> None:
        """Start over at time ``t`` with estimate ``x0`` and covariance ``P0``."""
        self.t = float(t)
        self._nodes: deque[_Node] = deque(
            [_Node(self.t, np.array(x0, float), np.array(P0, float), None)]
        )
        self._last_capture = -math.inf
        self._last_seq: int | None = None
        self.counters = MeasurementCounters()

    @property
    def x(self) -> np.ndarray:
        """The estimate at the current time."""
        return self._nodes[-1].x

    @property
    def P(self) -> np.ndarray:
        return self._nodes[-1].P

    # -- prediction -----------------------------------------------------------------------
    def _discrete(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = round(dt, 12)
        if key in self._cache:
            return self._cache[key]
        out = (*zoh(self.A, self.B, dt), process_noise(self.A, self.Q, dt))
        if len(self._cache) < 64:
            self._cache[key] = out
        return out

    def _propagate(self, x: np.ndarray, P: np.ndarray, u: np.ndarray, dt: float):
        if dt <= 0:
            return x, P
        Phi, Gam, Qd = self._discrete(dt)
        return Phi @ x + Gam @ u, Phi @ P @ Phi.T + Qd

    def predict(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Advance ``dt`` s with input ``u`` held (the input applied since the last call)."""
        dt = check_dt(dt)
        u = np.asarray(u, float).reshape(self.m)
        last = self._nodes[-1]
        last.u = u
        x, P = self._propagate(last.x, last.P, u, dt)
        self.t += dt
        self._nodes.append(_Node(self.t, x, P, None))
        while len(self._nodes) > 2 and self._nodes[1].t < self.t - self.history:
            self._nodes.popleft()
        return x

    # -- correction -----------------------------------------------------------------------
    def correct(
        self, z: float | np.ndarray | None, t_capture: float, seq: int | None = None
    ) -> bool:
        """Apply a measurement taken at ``t_capture``; True if it was used.

        ``z`` None or NaN means a frame without the ball (counted, nothing changes).
        """
        if seq is not None and seq == self._last_seq:
            self.counters.duplicate += 1
            return False
        if z is None or np.any(np.isnan(np.asarray(z, float))):
            self.counters.no_ball += 1
            self._last_seq = seq if seq is not None else self._last_seq
            return False
        if t_capture > self.t + 1e-9:
            self.counters.future += 1
            return False
        if t_capture == self._last_capture:
            self.counters.duplicate += 1
            return False
        if t_capture < self._last_capture:
            self.counters.out_of_order += 1
            return False
        if t_capture < self._nodes[0].t:
            self.counters.too_old += 1
            return False
        self._last_seq = seq if seq is not None else self._last_seq
        self._last_capture = t_capture
        nodes = self._nodes
        j = max(i for i, nd in enumerate(nodes) if nd.t <= t_capture + 1e-12)
        base = nodes[j]
        if base.u is None:  # at the current time
            x, P = base.x, base.P
        else:
            x, P = self._propagate(base.x, base.P, base.u, t_capture - base.t)
        x, P = self._update(x, P, np.asarray(z, float).reshape(-1))
        if abs(t_capture - base.t) < 1e-12:
            base.x, base.P = x, P
            k = j
        else:
            nodes.insert(j + 1, _Node(t_capture, x, P, base.u))
            k = j + 1
        for i in range(k, len(nodes) - 1):  # replay the inputs up to now
            nd = nodes[i]
            nodes[i + 1].x, nodes[i + 1].P = self._propagate(
                nd.x, nd.P, nd.u, nodes[i + 1].t - nd.t
            )
        self.counters.applied += 1
        return True

    def _update(self, x: np.ndarray, P: np.ndarray, z: np.ndarray):
        H = self.H
        S = H @ P @ H.T + self.R
        K = np.linalg.solve(S, H @ P).T
        x = x + K @ (z - H @ x)
        IKH = np.eye(self.n) - K @ H
        return x, IKH @ P @ IKH.T + K @ self.R @ K.T  # Joseph form


def ball_beam_model(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of a 4-state, 1-input linearization as float arrays (B flattened).

    Raises ValueError naming both when the shapes are not (4, 4) and (4, 1).
    """
    A, B = np.asarray(A, float), np.asarray(B, float).reshape(-1)
    if A.shape != (4, 4) or B.shape != (4,):
        raise ValueError(f"A, B: need shapes (4, 4) and (4, 1), got {A.shape}, {B.shape}")
    return A, B


class BallKalman:
    """The ball's ``(d, d_dot)`` from delayed camera ``d`` and the encoder, on the linear model.

    ``A``, ``B`` are the balancing model's matrices (``sim.linearize("balancing")``, state
    ``(theta, theta_dot, d, d_dot)``); ``ball_index`` is the row of ``d``.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        camera_noise: float = CAMERA_NOISE,
        accel_noise: float = BALL_ACCEL_NOISE,
        history: float = 0.25,
        ball_index: int = 2,
    ) -> None:
        A, B = ball_beam_model(A, B)
        if not camera_noise > 0 or not accel_noise > 0:
            raise ValueError(
                f"camera_noise, accel_noise: must be > 0, got {camera_noise!r}, {accel_noise!r}"
            )
        i = ball_index
        beam = [k for k in range(4) if k not in (i, i + 1)]
        row = A[i + 1]
        Ar = np.array([[0.0, 1.0], [row[i], row[i + 1]]])
        # inputs: theta, theta_dot, tau
        Br = np.zeros((2, 3))
        Br[1, :2] = row[beam]
        Br[1, 2] = B[i + 1]
        self.filter = DelayedKalman(
            Ar,
            Br,
            H=np.array([[1.0, 0.0]]),
            Q=np.diag([0.0, accel_noise]),
            R=np.array([[camera_noise**2]]),
            history=history,
        )
        self.camera_noise = camera_noise
        self.reset()

    def reset(
        self, d: float = 0.0, d_dot: float = 0.0, t: float = 0.0, P0: np.ndarray | None = None
    ) -> None:
        P = np.diag([0.01**2, 0.1**2]) if P0 is None else P0
        self.filter.reset(np.array([d, d_dot]), P, t)

    def predict(self, theta: float, theta_dot: float, tau: float, dt: float) -> None:
        """Advance one tick with the encoder reading and torque of the previous tick."""
        self.filter.predict(np.array([theta, theta_dot, tau]), dt)

    def correct(self, d: float | None, t_capture: float, seq: int | None = None) -> bool:
        return self.filter.correct(d, t_capture, seq)

    @property
    def d(self) -> float:
        return float(self.filter.x[0])

    @property
    def d_dot(self) -> float:
        return float(self.filter.x[1])

    @property
    def counters(self) -> MeasurementCounters:
        return self.filter.counters
