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

The beam's row is only as good as the torque it is told: the motor applies a command
``command_latency`` s after the tick that sent it (the CAN round trip; 0.5 ms in the
simulated rig's sensor model), so for that long each tick the previous torque still
acts. Left out, that is an unknown torque of a tenth of each tick's torque change, and
the filter then had to distrust the beam (``torque_noise`` 3e-3 N m) and lost most of
its view of the ball: rms ``alpha`` 0.1 rad with the default camera where the model with
the latency gives 0.004 rad (``docs/manoeuvres.md``).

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
from sim.sensors import SensorSettings

#: Delay from a torque command to the motor's shaft the filter assumes, s: the middle of
#: the rigs' range (the emulated moteus applies a command at once, the simulated rig
#: after its CAN round trip).
COMMAND_LATENCY = 0.5 * SensorSettings().command_latency
#: How far (rms, s) the rig's command latency may be from :data:`COMMAND_LATENCY`.
LATENCY_SPREAD = COMMAND_LATENCY
#: Longest command latency the filter models (the fastest loop's 1 ms tick), s.
MAX_COMMAND_LATENCY = 1e-3


@dataclass
class _Tick:
    t: float
    x: np.ndarray  # prior estimate at t (before this tick's encoder reading)
    P: np.ndarray
    encoder: tuple[float, float]  # theta - theta_eq, theta_dot read at t
    tau: float = 0.0  # torque commanded at t (it acts from t + command_latency)
    held: float = 0.0  # torque commanded at the tick before, still acting just after t


class TipKalman:
    """State ``(theta - theta_eq, theta_dot, alpha, alpha_dot)`` of ``x' = A x + B tau``."""

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        camera_noise: float,
        torque_noise: float = 1e-4,
        encoder_noise: float = 1e-4,
        rate_noise: float = 1e-3,
        accel_noise: float = 1.0,
        history: int = 64,
        command_latency: float = COMMAND_LATENCY,
        latency_spread: float = LATENCY_SPREAD,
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
        if not 0 <= command_latency <= MAX_COMMAND_LATENCY:
            raise ValueError(
                f"command_latency: must be within [0, {MAX_COMMAND_LATENCY:g}] s, "
                f"got {command_latency!r}"
            )
        if not 0 <= latency_spread <= MAX_COMMAND_LATENCY:
            raise ValueError(
                f"latency_spread: must be within [0, {MAX_COMMAND_LATENCY:g}] s, "
                f"got {latency_spread!r}"
            )
        if history < 2:
            raise ValueError(f"history: must be >= 2 ticks, got {history!r}")
        self.A, self.B = A, B
        self.camera_var = camera_noise**2
        self.encoder_var, self.rate_var = encoder_noise**2, rate_noise**2
        self.torque_noise, self.accel_noise = torque_noise, accel_noise
        self.history, self.command_latency = history, float(command_latency)
        self.latency_spread = float(latency_spread)
        self._cache: dict[float, tuple[np.ndarray, ...]] = {}
        self.reset(np.zeros(4), np.eye(4) * 1e-2, 0.0)

    def reset(self, x0: np.ndarray, P0: np.ndarray, t: float) -> None:
        """Start over at time ``t`` (no tick stored yet)."""
        self.x, self.P, self.t = np.array(x0, float), np.array(P0, float), float(t)
        self._ticks: deque[_Tick] = deque(maxlen=self.history)
        self._last_seq: int | None = None

    def _model(self, dt: float) -> tuple[np.ndarray, ...]:
        """``(Phi, g_held, g_new, g_lag, W)`` over a tick of ``dt`` s: ``x' = Phi x + g_held
        held + g_new tau`` (the previous torque for the command latency, then the new);
        ``g_lag``: the change of ``x'`` per second of latency per N m of torque step."""
        key = round(dt, 9)
        if key not in self._cache:
            B = self.B.reshape(4, 1)
            lag = min(self.command_latency, dt)
            Phi, Gam = zoh(self.A, B, dt)
            Phi_new, g_new = zoh(self.A, B, dt - lag) if lag < dt else (np.eye(4), 0 * B)
            g_held = Phi_new @ zoh(self.A, B, lag)[1] if lag > 0 else 0 * B
            W = self.torque_noise**2 * (Gam @ Gam.T)
            W[3, 3] += self.accel_noise * dt  # unmodelled ball acceleration
            self._cache[key] = (Phi, g_held[:, 0], g_new[:, 0], (Phi_new @ B)[:, 0], W)
        return self._cache[key]

    def _predict(
        self, x: np.ndarray, P: np.ndarray, held: float, tau: float, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The prior a tick of ``dt`` s on, ``held`` acting for the command latency, then
        ``tau``; the latency's uncertainty is an unknown torque in proportion to the step."""
        Phi, g_held, g_new, g_lag, W = self._model(dt)
        lag = self.latency_spread * (tau - held) * g_lag
        return Phi @ x + g_held * held + g_new * tau, Phi @ P @ Phi.T + W + np.outer(lag, lag)

    def _encoder(self, x: np.ndarray, P: np.ndarray, z: tuple[float, float]):
        for i, (value, var) in enumerate(zip(z, (self.encoder_var, self.rate_var), strict=True)):
            gain = P[:, i] / (P[i, i] + var)
            x = x + gain * (value - x[i])
            P = P - np.outer(gain, P[i])
        return x, P

    def tick(self, t: float, theta: float, theta_dot: float, tau: float) -> np.ndarray:
        """Advance to ``t`` with ``tau`` held since the last tick, then read the encoder
        (``theta`` relative to the equilibrium). Returns the estimate at ``t``."""
        held = 0.0
        if self._ticks:
            last = self._ticks[-1]
            last.tau = held = tau
            self.x, self.P = self._predict(self.x, self.P, last.held, tau, check_dt(t - last.t))
        self._ticks.append(_Tick(t, self.x.copy(), self.P.copy(), (theta, theta_dot), held=held))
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
            x, P = self._predict(x, P, prev.held, prev.tau, nxt.t - prev.t)
            nxt.x, nxt.P = x.copy(), P.copy()
            x, P = self._encoder(x, P, nxt.encoder)
        self.x, self.P = x, P
        return True
