"""The telemetry sample of one tick: its columns, what each means on every rig, and how
run.csv and recordings write a value.

A column means the same on every rig. What only a simulation can know (the ball's true
position, its contact, the normal force) sits in the *truth* columns, empty on hardware;
what the camera saw, what the controller used and what the motor reports are measured
the same way on the simulated, the emulated and the real rig. Grading
(:mod:`server.metrics`) names the columns each criterion needs, so a criterion a rig
cannot measure says so instead of passing.
"""

from __future__ import annotations

import math
from typing import Any

from server.control.behaviour import Action, Estimate
from server.rig_io import MotorCommand, RigReading

#: Every column, in the order of run.csv and recordings, with what it holds. The first
#: sixteen are the contract of run.csv (scripts read them); new ones go at the end.
COLUMN_MEANINGS: dict[str, str] = {
    "t": "loop time, s (monotonic for the life of the server)",
    "mode": "the supervisor's mode (`calibrate` while the calibration page turns the beam)",
    "phase": "the mode's step, e.g. wind-up, flight",
    "contact": "truth: flat, rounded, flight or lost (unknown on hardware)",
    "theta": "beam angle from the encoder, rad",
    "theta_ref": "beam-angle reference, rad (empty when the mode commands torque)",
    "theta_dot": "beam rate from the encoder, rad/s",
    "ball_x": "truth: ball centre x, m (empty on hardware)",
    "ball_y": "truth: ball centre y, m (empty on hardware)",
    "d": (
        "truth: ball position d on the face it is on (beam-frame x: after a revolve, "
        "positive towards the viewer's left), m (empty on hardware)"
    ),
    "d_ref": "ball reference, m (beam-frame d, as `d`)",
    "d_measured": "camera: d of the newest frame, m (empty without the ball)",
    "alpha": "truth: ball angle on the right end, rad (empty on hardware)",
    "tau": "torque the motor reports (the model's applied torque on the sim), N m",
    "normal_force": "truth: the beam's normal force on the ball, N (empty on hardware)",
    "ball_found": "camera: the newest frame saw the ball",
    "ball_x_measured": "camera: ball centre x of the newest frame, m",
    "ball_y_measured": "camera: ball centre y of the newest frame, m",
    "alpha_measured": "camera: ball angle on the right end of the newest frame, rad",
    "d_estimate": "controller: the ball position the mode used (its filter's: the thesis "
    "pipeline's moving mean, the LQR's Kalman filter), m",
    "d_dot_estimate": "controller: the ball velocity the mode used, m/s",
    "tau_command": "controller: the torque commanded (feed-forward in position mode), N m",
    "theta_twin": "model: the beam angle the lab's model predicts for now, run forward "
    "from the estimate of up to 0.5 s before on the reported torques (empty without an "
    "estimate to start from, or with the preset's twin = false), rad",
    "d_twin": "model: the ball position the model predicts for now, likewise, on the face it "
    "is on (beam-frame, as `d`; empty with the model's ball on an end or in flight), m",
    "d_estimator": "controller, thesis pipeline: the estimator's (7.2)-(7.3) d between "
    "frames, before the moving mean (d_estimate is after it: Fig. 7.2's three curves "
    "with d_measured), m",
    "alpha_twin": "model: the ball angle the model predicts for now on the end it is on "
    "(sim.geometry's: 0 at the tip, counter-clockwise, on either end; empty off an end), rad",
    "ball_x_twin": "model: the ball centre x the model predicts for now, on a face, on an "
    "end or in flight (as `ball_x`: the 3D view's ghost ball), m",
    "ball_y_twin": "model: the ball centre y, likewise, m",
}
COLUMNS = tuple(COLUMN_MEANINGS)
#: The columns only a simulated world has.
TRUTH = ("contact", "ball_x", "ball_y", "d", "alpha", "normal_force")

NAN = math.nan


def csv_cell(value: Any) -> Any:
    """One telemetry value as run.csv and recordings write it: NaN empty, booleans 0/1,
    floats to 9 significant digits (0.1 ms of time resolution after a day of uptime)."""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.9g}"
    return value


def _first(*values: float) -> float:
    return next((v for v in values if not math.isnan(v)), NAN)


def make_sample(
    t: float,
    mode: str,
    reading: RigReading,
    est: Estimate,
    action: Action,
    theta_ref: float,
    d_ref: float,
    cmd: MotorCommand,
    truth: dict[str, Any] | None,
) -> dict[str, Any]:
    """The sample of one tick. ``est``: the supervisor's estimate (the camera's newest
    frame); ``action``: what the mode did (its own filter's ball state where it has
    one); ``truth``: the simulated world's truth columns, None on hardware."""
    cam = reading.camera
    seen = cam is not None and cam.found
    sample: dict[str, Any] = {
        "t": t, "mode": mode, "phase": action.phase, "contact": "unknown",
        "theta": reading.theta, "theta_ref": theta_ref, "theta_dot": reading.theta_dot,
        "ball_x": NAN, "ball_y": NAN, "d": NAN, "d_ref": d_ref,
        "d_measured": est.d_measured, "alpha": NAN, "tau": reading.torque,
        "normal_force": NAN, "ball_found": est.ball_found,
        "ball_x_measured": cam.x if seen else NAN, "ball_y_measured": cam.y if seen else NAN,
        "alpha_measured": est.alpha_measured,
        "d_estimate": _first(action.d_est, est.d),
        "d_dot_estimate": _first(action.d_dot_est, est.d_dot),
        "tau_command": NAN if cmd.stop else cmd.torque,
        "d_estimator": action.d_estimator,
    }  # fmt: skip
    if truth is not None:
        sample.update(truth)
    return sample


def ball_position(sample: dict[str, Any]) -> tuple[float, float]:
    """Where to draw the ball, m: the simulated truth where the rig has one, else where
    the camera saw it (a real rig)."""
    x, y = float(sample.get("ball_x", NAN)), float(sample.get("ball_y", NAN))
    if math.isfinite(x) and math.isfinite(y):
        return x, y
    return float(sample.get("ball_x_measured", NAN)), float(sample.get("ball_y_measured", NAN))
