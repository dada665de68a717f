"""The tunable values of each control pipeline: defaults, hard ranges and units.

A preset narrows these ranges and sets initial values; it cannot widen them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from server.control.cascade import CascadeGains


@dataclass(frozen=True)
class Gain:
    """One tunable value: a number within ``[min, max]`` or an on/off switch."""

    value: float | bool
    min: float = -math.inf
    max: float = math.inf
    unit: str = ""
    locked: bool = False
    help: str = ""

    @property
    def is_switch(self) -> bool:
        return isinstance(self.value, bool)


_CASCADE = CascadeGains.default()
CASCADE_GAINS = {
    "angle_kp": Gain(_CASCADE.kp_angle, 0.0, 400.0, "1/s", help="angle error -> rate reference"),
    "angle_kd": Gain(_CASCADE.kd_angle, 0.0, 5.0, "", help="beam rate feedback in the angle loop"),
    "rate_kp": Gain(_CASCADE.kp_velocity, 0.0, 1.0, "N m s/rad", help="rate error -> torque"),
    "rate_kd": Gain(_CASCADE.kd_velocity, 0.0, 0.01, "N m s^2/rad", help="beam acceleration"),
    "tilt_limit": Gain(0.35, 0.02, 1.0, "rad", help="largest beam angle the ball loop may ask"),
    "position_mode": Gain(
        False, help="track the beam angle in the motor controller (moteus position mode)"
    ),
}

#: The thesis pipeline defaults to the printed gains (7.1), read as error in mm and angle
#: in rad (docs/control.md); the LQR weights were tuned on the exact model with the
#: default sensor (30 ms frames, 30 ms latency): 0.5 s settling on 50 mm steps.
PIPELINE_GAINS: dict[str, dict[str, Gain]] = {
    "thesis": {
        "kp": Gain(0.0031, 0.0, 0.05, "rad/mm", help="proportional gain (7.1)"),
        "ki": Gain(0.0021, 0.0, 0.05, "rad/(mm s)", help="integral gain (7.1)"),
        "kd": Gain(0.0029, 0.0, 0.05, "rad s/mm", help="derivative gain (7.1)"),
        "estimator": Gain(True, help="linear estimator between camera frames (7.2)-(7.3)"),
        "moving_mean": Gain(True, help="6-sample moving mean (7.4)"),
        "dead_zone": Gain(True, help="1.5 mm dead zone (7.5)"),
        **CASCADE_GAINS,
    },
    "lqr": {
        "q_d": Gain(2e5, 0.0, 1e7, "1/m^2", help="LQR weight on the ball position error"),
        "q_d_dot": Gain(10.0, 0.0, 1e5, "s^2/m^2", help="LQR weight on the ball speed"),
        "q_theta": Gain(100.0, 0.0, 1e4, "1/rad^2", help="LQR weight on the beam angle"),
        "q_theta_dot": Gain(0.01, 0.0, 1e3, "s^2/rad^2", help="LQR weight on the beam rate"),
        "q_int": Gain(2000.0, 0.0, 1e8, "1/(m^2 s^2)", help="LQR weight on the integral"),
        "r": Gain(400.0, 1e-3, 1e7, "1/(N m)^2", help="LQR weight on the torque"),
        "ref_rate": Gain(0.3, 0.005, 1.0, "m/s", help="how fast the set point follows a step"),
        "kalman": Gain(True, help="delay-compensating Kalman filter (off: raw camera)"),
    },
}

#: What people read for each gain (the page, messages); the snake_case name stays the API's.
LABELS: dict[str, str] = {
    "kp": "Kp, proportional",
    "ki": "Ki, integral",
    "kd": "Kd, derivative",
    "estimator": "Estimator between camera frames",
    "moving_mean": "Moving mean (6 samples)",
    "dead_zone": "Dead zone (1.5 mm)",
    "angle_kp": "Angle loop gain",
    "angle_kd": "Angle loop rate feedback",
    "rate_kp": "Rate loop gain",
    "rate_kd": "Rate loop acceleration gain",
    "tilt_limit": "Largest beam tilt",
    "position_mode": "Motor position mode",
    "q_d": "Weight: ball position",
    "q_d_dot": "Weight: ball speed",
    "q_theta": "Weight: beam angle",
    "q_theta_dot": "Weight: beam rate",
    "q_int": "Weight: integral of the error",
    "r": "Weight: torque",
    "ref_rate": "Set-point speed",
    "kalman": "Kalman filter (delay compensation)",
}
