"""The manoeuvres' beam-angle tracking law, in torque.

The throw's planner simulates exactly this law, so a plan is reproduced on the nominal
plant; the manoeuvres output its torque directly rather than a reference for the
supervisor's cascade (a launch needs the full 1 N m within 20 ms, faster than the
cascade's 30 rad/s angle loop).
"""

from __future__ import annotations


class TrackingPD:
    """``tau = kp (theta_ref - theta) + kd (theta_dot_ref - theta_dot) + ff``, N m."""

    def __init__(self, kp: float = 3.0, kd: float = 0.08) -> None:
        self.kp, self.kd = kp, kd

    def torque(
        self,
        theta_ref: float,
        theta_dot_ref: float,
        theta: float,
        theta_dot: float,
        ff: float = 0.0,
    ) -> float:
        return self.kp * (theta_ref - theta) + self.kd * (theta_dot_ref - theta_dot) + ff
