"""The model-based pipeline on the flat part: delay-compensating Kalman filter + LQR.

At start-up the balancing model is linearized (``sim.linearize``, exact model) and an
LQR with integral action on the ball position is designed from the preset's weights
(both once per input: :mod:`server.control.designs`).
Each tick the ball filter is predicted with the encoder and the last torque; a new
camera frame is applied at its capture time (the filter rewinds and replays,
see :class:`~server.control.kalman.BallKalman`); the LQR acts on
``(theta, theta_dot, d, d_dot)`` with ``d, d_dot`` from the filter and outputs torque.
With the ``kalman`` switch off the raw camera ``d`` and its frame-to-frame rate are used.
A reference step is followed at ``ref_rate`` (m/s): the LQR's set point moves towards
the new reference at that speed, so a step does not kick the ball with the beam.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from server.control import designs
from server.control.behaviour import Action, Estimate
from server.control.kalman import BallKalman
from server.control.lqr import design_tracking_lqr
from sim.params import Params


class LqrBalance:
    """Balance the ball at ``d_ref`` on the top face with torque from LQR."""

    def __init__(self, gains: dict[str, Any], params: Params, period: float) -> None:
        A, B = designs.linearized("balancing", params)  # made once per parameter set
        q = [gains["q_theta"], gains["q_theta_dot"], gains["q_d"], gains["q_d_dot"]]
        self.lqr, self.design = design_tracking_lqr(
            A, B, 2, np.array(q), gains["q_int"], gains["r"], period, u_limit=params.torque_limit
        )
        self.kalman = BallKalman(A, B) if gains["kalman"] else None
        self.period = period
        self.ref_rate = gains["ref_rate"]
        self.d_ref = 0.0
        self.d_set = 0.0  # the reference moved towards d_ref at ref_rate
        self._started = False
        self.tau = 0.0
        self._seq = -1
        self._prev: tuple[float, float] | None = None
        self._raw: tuple[float, float] | None = None  # (t_capture, d) of the last frame
        self._raw_rate = 0.0

    def start(self, est: Estimate) -> None:
        self.lqr.reset()
        self._started = False
        self._prev, self._raw, self._raw_rate, self.tau = None, None, 0.0, 0.0

    def _first_frame(self, est: Estimate) -> None:
        """Start the filter and the set point where the first frame saw the ball."""
        self._started = True
        self.d_set = est.d_measured
        if self.kalman is not None:
            self.kalman.reset(est.d_measured, 0.0, est.t)  # the filter runs on tick times

    def _ball(self, est: Estimate) -> tuple[float, float]:
        new = est.frame_seq != self._seq and est.ball_found
        self._seq = est.frame_seq
        if self.kalman is not None:
            if self._prev is not None:  # the interval's mean encoder values and its torque
                th = 0.5 * (self._prev[0] + est.theta)
                thd = 0.5 * (self._prev[1] + est.theta_dot)
                self.kalman.predict(th, thd, self.tau, self.period)
            self._prev = (est.theta, est.theta_dot)
            if new:
                self.kalman.correct(est.d_measured, est.t_capture, est.frame_seq)
            return self.kalman.d, self.kalman.d_dot
        if new:
            if self._raw is not None and est.t_capture > self._raw[0]:
                self._raw_rate = (est.d_measured - self._raw[1]) / (est.t_capture - self._raw[0])
            self._raw = (est.t_capture, est.d_measured)
        return (self._raw[1] if self._raw else 0.0), self._raw_rate

    def update(self, est: Estimate, dt: float) -> Action:
        if not self._started:
            if not (est.ball_found and math.isfinite(est.d_measured)):
                return Action(theta_ref=0.0, d_ref=self.d_ref, phase="waiting for the ball")
            self._first_frame(est)
        d, d_dot = self._ball(est)
        step = self.ref_rate * dt
        self.d_set += min(max(self.d_ref - self.d_set, -step), step)
        x = np.array([est.theta, est.theta_dot, d, d_dot])
        self.tau = self.lqr.update(x, self.d_set, dt)
        return Action(
            torque=self.tau, d_ref=self.d_ref, phase="balancing", d_est=d, d_dot_est=d_dot
        )
