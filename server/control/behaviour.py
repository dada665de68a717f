"""What a mode's controller sees each tick (:class:`Estimate`) and returns (:class:`Action`).

Every mode (hold, balance, balance_round, throw, revolve, calibrate) is a
:class:`Behaviour`: the supervisor feeds it the current estimate and turns its action
into a motor command (a beam-angle reference goes through the cascade motor control; a
torque goes to the motor directly, plus ``torque_ff``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from server.control.timing import CAMERA_PERIOD

NAN = math.nan


@dataclass(frozen=True)
class Estimate:
    """Best knowledge of the state at tick time ``t`` (SI, world frame at the pivot)."""

    t: float
    theta: float  # beam angle from the encoder, rad
    theta_dot: float  # rad/s
    d: float = NAN  # ball position along the top face (thesis d), m; NaN if not on a face
    d_dot: float = NAN
    alpha: float = NAN  # ball angle on the right end (thesis alpha), rad; NaN if not there
    alpha_dot: float = NAN
    x: float = NAN  # ball centre, m (latest camera measurement, predicted to t if known)
    y: float = NAN
    x_dot: float = NAN
    y_dot: float = NAN
    ball_found: bool = False  # the newest camera frame saw the ball
    ball_age: float = math.inf  # s since the capture of the newest frame with the ball
    d_measured: float = NAN  # the raw camera d of the newest frame, m
    alpha_measured: float = NAN  # the raw camera alpha (right end) of the newest frame, rad
    frame_seq: int = -1  # sequence number of the newest frame (changes on a new frame)
    t_capture: float = NAN  # exposure time of the newest frame, s
    frame_period: float = CAMERA_PERIOD  # the camera's frame period as measured, s


@dataclass(frozen=True)
class Action:
    """A mode's output for one tick."""

    theta_ref: float | None = None  # beam-angle reference for the cascade, rad
    theta_dot_ref: float = 0.0  # velocity feed-forward for the cascade, rad/s
    torque: float | None = None  # direct torque, N m (bypasses the cascade)
    torque_ff: float = 0.0  # torque feed-forward added to either path, N m
    d_ref: float = NAN  # the ball reference this tick (for telemetry), m
    d_est: float = NAN  # the ball position the mode's own filter used, m (NaN: none)
    d_dot_est: float = NAN  # and its velocity, m/s
    #: the thesis pipeline's estimator (7.2)-(7.3) output before its moving mean, m (the
    #: middle curve of Fig. 7.2; NaN for other modes)
    d_estimator: float = NAN
    phase: str = ""  # sub-step shown to users, e.g. "wind-up", "flight"
    done: bool = False  # the manoeuvre finished; the supervisor moves on
    failed: str = ""  # non-empty: the manoeuvre failed, with the reason
    note: str = ""  # non-empty: a finding for the event log (e.g. a fitted friction)
    #: the mode expects no ball this tick (the beam held still for a person to place it):
    #: the ball-not-seen rule counts from the first tick that expects one
    ball_off: bool = False


class Behaviour(Protocol):
    """One mode's controller. A manoeuvre with its own estimator of the whole hybrid
    state also has ``state_estimate() -> sim.state.State | None`` (in its frame), which
    the twin starts from (:meth:`~server.control.supervisor.Supervisor.state_estimate`)."""

    def start(self, est: Estimate) -> None:
        """Called once when the mode is entered."""
        ...

    def update(self, est: Estimate, dt: float) -> Action: ...
