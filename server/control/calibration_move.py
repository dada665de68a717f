"""The calibrate mode's behaviour: the beam held at a target angle reached by a ramp.

The camera calibration (:mod:`server.rig.calibration_session`) shows the camera a marker
at each of 12 beam angles with the ball taken off, so like hold it ignores the ball; the
session sets the target through :meth:`server.control.supervisor.Supervisor.turn_beam`.
"""

from __future__ import annotations

import math

from server.control.balance import Hold
from server.control.behaviour import Action, Estimate

RAMP_RATE = 2.0  # rad/s, how fast the beam turns to a new target


class CalibrationMove(Hold):
    """Beam at ``target`` (rad), reached at ``RAMP_RATE``; until a target is set, at the
    level angle nearest the beam (hold's, so entering the mode moves nothing). ``level``
    is the beam-angle reference, rad."""

    def __init__(self) -> None:
        super().__init__()
        self.target: float | None = None

    def turn_to(self, angle: float) -> None:
        """Ramp the beam from where the reference is to ``angle``, rad."""
        self.target = angle

    def update(self, est: Estimate, dt: float) -> Action:
        if self.target is None or self.level == self.target:
            return Action(theta_ref=self.level, phase="holding")
        step = RAMP_RATE * dt
        gap = self.target - self.level
        self.level = self.target if abs(gap) <= step else self.level + math.copysign(step, gap)
        return Action(theta_ref=self.level, phase="turning")
