"""The model beside the rig: a digital twin that predicts, and says where the rig left it.

Every :data:`HORIZON` seconds the twin takes the loop's estimate of the state (the beam
from the encoder, the ball from the twin's own delay-compensating Kalman filter, the
LQR pipeline's, whatever pipeline the exercise runs) and runs the lab's model forward on
the loop's commands, tick by tick, until the next restart: a noise-free simulated rig
(:class:`~server.rig.simrig.SimRig`, its motor controller's position loop included, so a
position-mode command acts as it does inside the motor). Each tick it gives
its prediction for now (``theta_twin``, ``d_twin``); at the end of each horizon it
compares the prediction with the measurement (the encoder, the camera's newest d at its
capture time). Where the two part by more than :data:`THETA_BOUND` or :data:`D_BOUND`
it raises an event: a teaching tool (where the model is wrong) and a fault detector (a
slipping coupling, a ball that sticks). It predicts in hold and balance (and the open-loop
drop); without a ball on a face to start from (no ball seen, the ball on an end or in
flight: a throw, a revolve, the rounded end) there is no prediction: the ball's weight
acts on the beam, and a beam-only model would part from the rig at once.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from server.control.behaviour import Estimate
from server.control.face_frame import FaceFrame
from server.control.kalman import BallKalman
from server.rig.simrig import SimRig
from server.rig_io import MotorCommand
from sim import Params, linearize
from sim.sensors import SensorSettings

NAN = math.nan
#: Seconds each prediction runs before the twin starts again from the estimate.
HORIZON = 0.3
#: Residuals at a horizon's end beyond which the rig has left its model: beam angle, rad;
#: ball position, m. On its own model, steps of the reference gave at most 0.023 rad and
#: 2 mm (thesis-pid, the revolve's LQR) and 0.088 rad and 4.3 mm (ex04's printed gains,
#: which swing the beam hard); a beam 25 % heavier than modelled gave 0.09-0.61 rad, 50 %
#: heavier 0.19-1.2 rad.
THETA_BOUND = 0.15
D_BOUND = 0.015
#: At most one event per this many seconds (a rig that left its model stays left).
EVENT_GAP = 5.0
#: The modes the twin predicts in: the ball on a face, where its filter's flat-face model
#: holds (in a throw, a revolve or on the rounded end the ball leaves the face, and a
#: prediction started from the face's filter would part from a rig that is right).
PREDICTED_MODES = ("hold", "balance")
#: Frames the filter takes after a (re)start before its speed is good enough to start
#: from (it starts at rest: a rolling ball's first prediction would part at once).
SETTLE_FRAMES = 6


class Twin:
    """The model run forward beside one rig (see the module docstring)."""

    def __init__(self, params: Params, period: float, model: str = "exact") -> None:
        self.params, self.period = params, period
        settings = SensorSettings(torque_limit=params.torque_limit, noise=0.0)
        self._world = SimRig(params, settings, model=model, compiled=False)
        self._running = False
        self._horizon = HORIZON  # the running prediction's length, s
        self._following = False  # the running prediction is a drop's: judged, reported
        self._t0 = -math.inf
        self._path: list[tuple[float, float]] = []  # (t, predicted d) since the restart
        self._last_event = -math.inf
        A, B = linearize("balancing", params)
        self._kalman = BallKalman(A, B)
        self._seen = 0  # frames with the ball since the filter (re)started (0: stopped)
        self._prev: tuple[float, float, float] | None = None  # last tick's theta, rate, tau
        self._seq = -1
        self._frame = FaceFrame()  # the face the filter runs on (a revolve turns it over)
        self.events: list[dict[str, Any]] = []
        #: the newest horizon's residuals (measured - predicted): beam rad, ball m
        self.residual = {"theta": NAN, "d": NAN}

    def update(self, sample: dict[str, Any], cmd: MotorCommand, est: Estimate) -> dict[str, float]:
        """The twin's columns for one tick: ``sample`` its telemetry (``t``, ``mode``,
        ``theta``, ``theta_dot``, ``tau``, ``d_measured``), ``cmd`` its motor command,
        ``est`` the supervisor's estimate (the newest frame's number and capture time)."""
        t = float(sample["t"])
        self._track(sample, est)
        if self._running and t - self._t0 >= self._horizon - 1e-9:
            if self._following or sample.get("mode") in PREDICTED_MODES:
                self._judge(sample, est.t_capture)
            self._running = False
        if not self._running:
            self._running = self._seed(sample)
            self._t0 = t
            self._path = []
            if not self._running:
                self._horizon, self._following = HORIZON, False
        if not self._running:
            return {"theta_twin": NAN, "d_twin": NAN}
        world = self._world
        st = world.truth()
        predicted = {"theta_twin": st.theta, "d_twin": st.d if st.contact == "flat" else NAN}
        self._path.append((t, predicted["d_twin"]))
        world.command(cmd)
        world.advance(world.t + self.period)
        return predicted

    def forget(self) -> None:
        """The ball was put somewhere by hand (a reset, a placement): start afresh from
        its next frame, as the filter's estimate of the old place means nothing now."""
        self._seen, self._running = 0, False

    def follow(self, duration: float) -> None:
        """Start a prediction at the next tick that runs ``duration`` s (the open-loop
        drop: the motor off, so a stopped loop is followed too) and is always reported."""
        self._running = False
        self._horizon, self._following = duration, True

    def drain_events(self) -> list[dict[str, Any]]:
        out, self.events = self.events, []
        return out

    def _track(self, s: dict[str, Any], est: Estimate) -> None:
        """The ball's (d, d_dot) now from the camera's delayed frames and the encoder,
        on the tick's clock, in the frame of the face that is up (the filter's linear
        model is the top face's); a ball no frame sees any more is forgotten."""
        k = self._kalman
        frame = FaceFrame.at(float(s["theta"]))
        if frame != self._frame:
            self._frame, self._seen = frame, 0
        theta, omega = frame.theta(float(s["theta"])), float(s["theta_dot"])
        tau = float(s["tau"])
        if self._seen and self._prev is not None:
            th0, om0, tau0 = self._prev
            k.predict(0.5 * (th0 + theta), 0.5 * (om0 + omega), tau0, self.period)
        self._prev = (theta, omega, tau if math.isfinite(tau) else 0.0)
        if est.frame_seq == self._seq:
            return
        self._seq = est.frame_seq
        if not est.ball_found or not math.isfinite(est.d_measured):
            self._seen = 0
        elif not self._seen:
            k.reset(frame.d_sign * est.d_measured, 0.0, est.t)
            self._seen = 1
        else:
            k.correct(frame.d_sign * est.d_measured, est.t_capture, est.frame_seq)
            self._seen += 1

    def _ball(self, s: dict[str, Any]) -> tuple[float, float]:
        """The ball's d and d_dot now from the twin's filter (NaN before a frame)."""
        if self._seen < SETTLE_FRAMES:
            return NAN, NAN
        k = self._frame.d_sign
        return k * self._kalman.d, k * self._kalman.d_dot

    def _seed(self, s: dict[str, Any]) -> bool:
        """Put the twin's world at the estimate; False when the ball is not known to be
        on a face (or the motor is off)."""
        theta, omega = float(s["theta"]), float(s["theta_dot"])
        d, d_dot = self._ball(s)
        other = s.get("mode") not in PREDICTED_MODES and not self._following
        if other or not all(map(math.isfinite, (theta, omega, d, d_dot))):
            return False
        if abs(d) > 0.5 * self.params.d1:
            return False
        face = "top" if math.cos(theta) >= 0 else "bottom"
        self._world.reset({"contact": "flat", "theta": theta, "theta_dot": omega, "d": d,
                           "d_dot": d_dot, "face": face})  # fmt: skip
        return True

    def _judge(self, s: dict[str, Any], t_cap: float) -> None:
        """Compare the ended horizon's prediction with the measurement; raise an event
        when they part beyond the bounds."""
        theta_res = float(s["theta"]) - self._world.truth().theta
        d_res = NAN
        d_cam = float(s.get("d_measured", NAN))
        times = np.array([p[0] for p in self._path])
        if math.isfinite(d_cam) and len(times) and times[0] <= t_cap <= times[-1]:
            d_pred = float(np.interp(t_cap, times, [p[1] for p in self._path]))
            d_res = d_cam - d_pred
        self.residual = {"theta": theta_res, "d": d_res}
        t = float(s["t"])
        if self._following:
            self._following, self._horizon = False, HORIZON
            ball = "off the face" if math.isnan(d_res) else f"{1e3 * d_res:+.1f} mm"
            self.events.append({
                "kind": "drop", "t": t,
                "message": f"drop: after {t - self._t0:.2f} s the beam is at "
                f"{float(s['theta']):+.3f} rad, the model at {self._world.truth().theta:+.3f} "
                f"rad (residual {theta_res:+.3f} rad); the ball's residual {ball}",
                "theta_residual": theta_res, "d_residual": d_res,
            })  # fmt: skip
            return
        parted = []
        if abs(theta_res) > THETA_BOUND:
            parted.append(f"the beam {theta_res:+.3f} rad (bound {THETA_BOUND:g})")
        if math.isfinite(d_res) and abs(d_res) > D_BOUND:
            parted.append(f"the ball {1e3 * d_res:+.1f} mm (bound {1e3 * D_BOUND:g} mm)")
        if parted and t - self._last_event >= EVENT_GAP:
            self._last_event = t
            self.events.append({
                "kind": "twin", "t": t,
                "message": f"the rig left its model: {' and '.join(parted)} off the "
                f"prediction {HORIZON:g} s ahead",
                "theta_residual": theta_res, "d_residual": d_res,
            })  # fmt: skip
