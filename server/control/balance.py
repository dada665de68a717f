"""Flat-part modes: hold the beam level, and balance the ball with either pipeline."""

from __future__ import annotations

import math
from typing import Any

from server.control.behaviour import Action, Estimate
from server.control.pid import check_dt
from server.control.thesis_blocks import DeadZone, LinearEstimator, MovingMean, ThesisPID


class Hold:
    """Beam level, ball ignored: the level angle nearest to the beam (either face up),
    so a beam that turned while the motor was off is not unwound through whole turns."""

    def __init__(self) -> None:
        self.level = 0.0

    def start(self, est: Estimate) -> None:
        self.level = math.pi * round(est.theta / math.pi)

    def update(self, est: Estimate, dt: float) -> Action:
        return Action(theta_ref=self.level, phase="level")


class ThesisBalance:
    """Section 7.2 as built in Simulink: estimator (7.2)-(7.3) -> moving mean (7.4) ->
    dead zone (7.5) -> PID (7.1) -> beam-angle reference for the cascade. T_c is the
    camera's measured frame period (``Estimate.frame_period``), T_m ``loop_period``."""

    def __init__(self, gains: dict[str, Any], loop_period: float) -> None:
        self.estimator = LinearEstimator(
            loop_period=check_dt(loop_period), enabled=gains["estimator"]
        )
        self.mean = MovingMean(6, enabled=gains["moving_mean"])
        self.pid = ThesisPID(
            gains["kp"], gains["ki"], gains["kd"],
            angle_limit=gains["tilt_limit"], dead_zone=DeadZone(enabled=gains["dead_zone"]),
        )  # fmt: skip
        self.d_ref = 0.0
        self._seq = -1
        self.d_filtered = math.nan

    def start(self, est: Estimate) -> None:
        self.estimator.reset()
        self.mean.reset()
        self.pid.reset()
        self._seq = -1

    def update(self, est: Estimate, dt: float) -> Action:
        if math.isnan(est.d_measured):
            return Action(theta_ref=0.0, d_ref=self.d_ref, phase="no ball")
        new = est.frame_seq != self._seq
        self._seq = est.frame_seq
        between = self.estimator.update(est.d_measured, new, est.frame_period)
        d = self.mean.update(between)
        self.d_filtered = d
        theta_ref = self.pid.update(self.d_ref, d, dt)
        return Action(
            theta_ref=theta_ref, d_ref=self.d_ref, phase="balancing", d_est=d,
            d_estimator=between,
        )  # fmt: skip
