"""Cascade motor control of section 7.1: beam angle -> velocity -> torque.

Outer loop: a PD on the beam angle gives a velocity reference (limited); inner loop: a
PD on the velocity gives the motor torque (limited). Both derivatives act on the
measurement (the encoder's velocity for the outer loop, the differenced velocity for the
inner one), so reference steps do not kick.

Tuning (:meth:`CascadeGains.for_rotor`): the beam with the ball at the pivot is a rotor
``I w' = tau - b1 w`` with ``I = I1 + m2 (r1 + r2)^2 + I2 = 9.12e-4 kg m^2``. A
proportional velocity loop puts its pole at ``(kp_velocity + b1) / I``; the angle loop
around it adds a pole near ``kp_angle``. The defaults place them at 150 rad/s and
30 rad/s: with the 5 ms loop the inner pole keeps 20 degrees of phase to the zero-order
hold, and the angle step response is monotone with a 10-90 % rise time of 58 ms
(``tests/test_control_blocks.py`` checks it on ``sim.Plant``). The derivative gains
default to 0: with a velocity loop inside, an outer D only re-scales the inner
feedback, and an inner D differentiates a quantised encoder velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from server.control.pid import PD
from sim import Params

#: Default inner (velocity) and outer (angle) loop bandwidths, rad/s.
INNER_BANDWIDTH = 150.0
OUTER_BANDWIDTH = 30.0


@dataclass(frozen=True)
class CascadeGains:
    """Gains and limits of the two PD loops, SI units."""

    kp_angle: float  # velocity reference per angle error, (rad/s)/rad = 1/s
    kp_velocity: float  # torque per velocity error, N m s/rad
    kd_angle: float = 0.0  # velocity reference per beam velocity, dimensionless
    kd_velocity: float = 0.0  # torque per beam acceleration, N m s^2/rad
    velocity_limit: float = 20.0  # largest velocity reference, rad/s
    torque_limit: float = 1.0  # largest torque command, N m
    derivative_filter: float = 0.0  # time constant of the inner D's low-pass, s

    def __post_init__(self) -> None:
        for name in ("kp_angle", "kp_velocity", "kd_angle", "kd_velocity", "derivative_filter"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"CascadeGains.{name}: must be finite and >= 0, got {value!r}")
        for name in ("velocity_limit", "torque_limit"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"CascadeGains.{name}: must be > 0, got {value!r}")

    @classmethod
    def for_rotor(
        cls,
        inertia: float,
        friction: float = 0.0,
        inner: float = INNER_BANDWIDTH,
        outer: float = OUTER_BANDWIDTH,
        **limits: float,
    ) -> CascadeGains:
        """Gains that put the velocity-loop pole at ``inner`` and the angle loop at ``outer``."""
        if not inertia > 0:
            raise ValueError(f"inertia: must be > 0 kg m^2, got {inertia!r}")
        if not 0 < outer < inner:
            raise ValueError(
                f"outer, inner: need 0 < outer < inner rad/s, got {outer!r}, {inner!r}"
            )
        kp_velocity = max(inertia * inner - friction, 0.0)
        return cls(kp_angle=outer, kp_velocity=kp_velocity, **limits)

    @classmethod
    def default(cls, params: Params | None = None) -> CascadeGains:
        """The tuning above for a parameter set (the thesis's by default)."""
        p = params or Params.thesis()
        inertia = p.I1 + p.m2 * p.R**2 + p.I2
        return cls.for_rotor(inertia, p.b1, torque_limit=p.torque_limit)


@dataclass(frozen=True)
class PositionModeGains:
    """The cascade as one moteus-style position loop: ``kp e + kd (v_target - w) + ff``.

    SI units (N m/rad, N m s/rad) as in ``MotorCommand``; moteus's own registers use
    revolutions, so its ``kp``/``kd`` are these times 2 pi.
    """

    kp: float  # N m/rad
    kd: float  # N m s/rad
    velocity_scale: float  # v_target = velocity_scale * theta_dot_ref


def position_mode_gains(gains: CascadeGains) -> PositionModeGains:
    """The same loop without its limits, as position-mode gains for the motor controller.

    Expanding ``tau = kv (ka e - kda w + w_ff - w)`` gives ``kp = kv ka`` and
    ``kd = kv (1 + kda)``; the inner D (on acceleration) has no counterpart and is left out.
    """
    kd = gains.kp_velocity * (1.0 + gains.kd_angle)
    return PositionModeGains(
        kp=gains.kp_velocity * gains.kp_angle,
        kd=kd,
        velocity_scale=gains.kp_velocity / kd if kd else 0.0,
    )


class CascadeController:
    """Beam-angle reference to motor torque through two limited PD loops."""

    def __init__(self, gains: CascadeGains | None = None) -> None:
        self.gains = g = gains or CascadeGains.default()
        self.angle_loop = PD(
            g.kp_angle, g.kd_angle, output_min=-g.velocity_limit, output_max=g.velocity_limit
        )
        self.velocity_loop = PD(
            g.kp_velocity,
            g.kd_velocity,
            output_min=-g.torque_limit,
            output_max=g.torque_limit,
            derivative_filter=g.derivative_filter,
        )
        self.velocity_ref = 0.0
        self.torque = 0.0

    def reset(self, theta_dot: float | None = None) -> None:
        """Forget the loops' memories (seed the inner derivative with ``theta_dot``)."""
        self.angle_loop.reset()
        self.velocity_loop.reset(measurement=theta_dot)
        self.velocity_ref = 0.0
        self.torque = 0.0

    def update(
        self,
        theta_ref: float,
        theta: float,
        theta_dot: float,
        dt: float,
        theta_dot_ref: float = 0.0,
        torque_ff: float = 0.0,
    ) -> float:
        """The torque (N m) for this tick; ``theta_dot_ref`` and ``torque_ff`` feed forward."""
        g = self.gains
        w_ref = self.angle_loop.update(theta_ref, theta, dt, rate=theta_dot) + theta_dot_ref
        self.velocity_ref = w_ref = min(max(w_ref, -g.velocity_limit), g.velocity_limit)
        tau = self.velocity_loop.update(w_ref, theta_dot, dt) + torque_ff
        self.torque = min(max(tau, -g.torque_limit), g.torque_limit)
        return self.torque
