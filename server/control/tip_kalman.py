"""A Kalman filter for the ball on the tip that also reads the ball from the beam.

:class:`server.control.kalman.BallKalman` treats the encoder's ``(theta, theta_dot)`` as
known inputs of the ball's row of the model, so between camera frames the ball is
predicted open loop. But the rolling ball pushes the beam back (the ``alpha`` and
``alpha_dot`` columns of the beam's row of ``sim.linearize("revolving")``), and the
encoder measures the beam every tick without latency. :class:`TipKalman` keeps all four
states, applies the encoder's angle and rate as measurements every tick and each
camera ``alpha`` at its capture time (rewinding to the stored tick and replaying the
encoder readings and torques to now). The LQG floor of ``server.control.tip_limits``
predicts the gain: with the identified ball friction the floor no longer grows with the
camera's latency.

The price is trust in the beam's model: the reaction is a small term (18 rad/s^2 of beam
acceleration per rad of ``alpha``), so a wrong motor friction or inertia reads as a
ball that is not there. ``torque_noise`` (N m rms per tick of unknown torque) says how
far the beam's row is trusted.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from server.control.discrete import zoh
from server.control.kalman import ball_beam_model
from server.control.pid import check_dt


@dataclass
class _Tick:
    t: float
    x: np.ndarray  # prior estimate at t (before this tick's encoder reading)
    P: np.ndarray
    encoder: tuple[float, float]  # theta - theta_eq, theta_dot read at t
    tau: float = 0.0  # torque applied from t to the next tick


class TipKalman:
    """State ``(theta - theta_eq, theta_dot, alpha, alpha_dot)`` of ``x' = A x + B tau``."""

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        camera_noise: float,
        torque_noise: float = 3e-3,
        encoder_noise: float = 1e-4,
        rate_noise: float = 1e-3,
        accel_noise: float = 1.0,
        history: int = 64,
    ) -> None:
        A, B = ball_beam_model(A, B)
        for name, value in (
            ("camera_noise", camera_noise),
            ("torque_noise", torque_noise),
            ("encoder_noise", encoder_noise),
            ("rate_noise", rate_noise),
            ("accel_noise", accel_noise),
        ):
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name}: must be a positive number, got {value!r}")
        if history < 2:
            raise ValueError(f"history: must be >= 2 ticks, got {history!r}")
        self.A, self.B = A, B
        self.camera_var = camera_noise**2
        self.encoder_var, self.rate_var = encoder_noise**2, rate_noise**2
        self.torque_noise, self.accel_noise = torque_noise, accel_noise
        self.history = history
        self._cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.reset(np.zeros(4), np.eye(4) * 1e-2, 0.0)

    def reset(self, x0: np.ndarray, P0: np.ndarray, t: float) -> None:
        """Start over at time ``t`` (no tick stored yet)."""
        self.x, self.P, self.t = np.array(x0, float), np.array(P0, float), float(t)
        self._ticks: deque[_Tick] = deque(maxlen=self.history)
        self._last_seq: int | None = None

    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = round(dt, 9)
        if key not in self._cache:
            Phi, Gam = zoh(self.A, self.B.reshape(4, 1), dt)
            g = Gam[:, 0]
            W = self.torque_noise**2 * np.outer(g, g)
            W[3, 3] += self.accel_noise * dt  # unmodelled ball acceleration
            self._cache[key] = (Phi, g, W)
        return self._cache[key]

    def _encoder(self, x: np.ndarray, P: np.ndarray, z: tuple[float, float]):
        for i, (value, var) in enumerate(zip(z, (self.encoder_var, self.rate_var), strict=True)):
            gain = P[:, i] / (P[i, i] + var)
            x = x + gain * (value - x[i])
            P = P - np.outer(gain, P[i])
        return x, P

    def tick(self, t: float, theta: float, theta_dot: float, tau: float) -> np.ndarray:
        """Advance to ``t`` with ``tau`` held since the last tick, then read the encoder
        (``theta`` relative to the equilibrium). Returns the estimate at ``t``."""
        if self._ticks:
            last = self._ticks[-1]
            last.tau = tau
            Phi, g, W = self._model(check_dt(t - last.t))
            self.x, self.P = Phi @ self.x + g * tau, Phi @ self.P @ Phi.T + W
        self._ticks.append(_Tick(t, self.x.copy(), self.P.copy(), (theta, theta_dot)))
        self.x, self.P = self._encoder(self.x, self.P, (theta, theta_dot))
        self.t = t
        return self.x

    def correct(self, alpha: float, t_capture: float, seq: int) -> bool:
        """Apply the camera's ``alpha`` taken at ``t_capture``; True if it was used (a new
        frame within the stored ticks)."""
        if seq == self._last_seq or not math.isfinite(alpha):
            return False
        ticks = [k for k, tk in enumerate(self._ticks) if tk.t <= t_capture + 1e-9]
        if not ticks:
            return False
        self._last_seq = seq
        k = ticks[-1]
        tk = self._ticks[k]
        x, P = self._encoder(tk.x, tk.P, tk.encoder)
        gain = P[:, 2] / (P[2, 2] + self.camera_var)
        x, P = x + gain * (alpha - x[2]), P - np.outer(gain, P[2])
        for j in range(k + 1, len(self._ticks)):  # replay to now
            prev, nxt = self._ticks[j - 1], self._ticks[j]
            Phi, g, W = self._model(nxt.t - prev.t)
            x, P = Phi @ x + g * prev.tau, Phi @ P @ Phi.T + W
            nxt.x, nxt.P = x.copy(), P.copy()
            x, P = self._encoder(x, P, nxt.encoder)
        self.x, self.P = x, P
        return True
