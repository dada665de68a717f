"""The model beside the rig: a digital twin that predicts, and says where the rig left it.

Every :data:`HORIZON` seconds (:data:`HORIZONS` for the tip) the twin takes the loop's
estimate of the state and runs the lab's model forward on the loop's commands, tick by
tick, until the next restart: a noise-free simulated rig
(:class:`~server.rig.simrig.SimRig`, its motor controller's position loop included, so a
position-mode command acts as it does inside the motor).
The estimate is, in hold and balance (and the open-loop drop), the encoder's beam and
the twin's own delay-compensating Kalman filter's ball on the face, whatever pipeline
the exercise runs; in a throw, a revolve and on the rounded end it is the running
behaviour's own estimator's whole hybrid state (the model predictor's through lift-off,
flight, the catch and over the end; the tip filter's alpha), taken into the world's
frame (:meth:`~server.control.supervisor.Supervisor.state_estimate`), so the prediction
follows the ball off the face. Each tick it gives its prediction for now
(:data:`TWIN_COLUMNS`: the beam, ``d`` on a face, ``alpha`` on an end, the ball's centre
everywhere); at the end of each horizon it compares the prediction with the measurement
(the encoder; the camera's newest frame at its capture time: its d on a face in hold
and balance, its ball centre's distance from the model's in a manoeuvre). Where the two
part by more than the mode's :data:`BOUNDS` it raises an event: a teaching tool (where
the model is wrong) and a fault detector (a slipping coupling, a ball that sticks).
Without an estimate to start from (no ball seen, a revolve waiting for a calm beam, the
rounded end's PID, whose estimator keeps no rate) there is no prediction: the ball's
weight acts on the beam, and a beam-only model would part from the rig at once. A
preset's ``twin = false`` turns it off (its columns empty, no model run: its cost is a
SimRig step per tick, ``benchmarks/twin_cost.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from server.control.behaviour import Estimate
from server.control.face_frame import FaceFrame
from server.control.kalman import BallKalman
from server.rig.simrig import SimRig
from server.rig_io import MotorCommand
from sim import Params, linearize
from sim.sensors import SensorSettings
from sim.state import State

NAN = math.nan
#: Seconds each prediction runs before the twin starts again from the estimate.
HORIZON = 0.3
#: Shorter horizons: on the tip the ball sits on an unstable equilibrium (9.7 rad/s), so
#: an estimate's error grows 18-fold in 0.3 s: there the lab's own model's ball parted
#: by 68-94 mm (the shipped exercise on its solution's b2, seeds 0-1), in 0.1 s by 4.4 mm.
HORIZONS = {"balance_round": 0.1}
#: Residuals at a horizon's end beyond which the rig has left its model: beam angle, rad;
#: ball position, m. On its own model, steps of the reference gave at most 0.023 rad and
#: 2 mm (thesis-pid, the revolve's LQR) and 0.088 rad and 4.3 mm (ex04's printed gains,
#: which swing the beam hard); a beam 25 % heavier than modelled gave 0.09-0.61 rad, 50 %
#: heavier 0.19-1.2 rad.
THETA_BOUND = 0.15
D_BOUND = 0.015
#: The bounds per mode: beam angle, rad; the ball, m (in hold and balance its d, as
#: above; in the manoeuvres, seeded from the behaviour's own estimator, the camera's ball
#: centre's distance from the model's at the frame's capture time, on a face, on an end
#: and in flight alike). Measured on the shipped exercises, seeds 0-4 on the sim rig
#: (tests/test_twin.py runs seed 0) and 0-3 on the emulated one (real moteus code, the
#: rendered camera), on the lab's own model, and on the sim rig with a beam 25 % heavier:
#: throw (throw and ex08; a catch a tick early or late moves the ball most): own at most
#: 0.14 rad and 15 mm (emulated 0.096 rad, 10.5 mm), heavier 0.086-0.64 rad and 28-186 mm
#: (caught in every run, by the ball); revolve: own 0.009 rad and 1.2 mm, emulated 0.044
#: rad and 4.6 mm (its motor's beam through the turn), heavier: 4 of 5 turns failed by
#: themselves (the friction fit, the ball off), the one that turned parted by 0.29 rad and
#: 20 mm (caught); rounded end (0.1 s horizon): on the solution's b2 own 0.009 rad and
#: 4.4 mm (emulated 0.011 rad, 5.6 mm), on the default b2 (the ball walks off) 0.001 rad
#: and 1.6 mm, heavier 0.023-0.11 rad (caught in every run; the ball 1-10 mm: the beam is
#: what tells).
BOUNDS = {"hold": (THETA_BOUND, D_BOUND), "balance": (THETA_BOUND, D_BOUND),
          "throw": (0.25, 0.025), "revolve": (0.08, 0.008),
          "balance_round": (0.02, 0.01)}  # fmt: skip
#: At most one event per this many seconds (a rig that left its model stays left).
EVENT_GAP = 5.0
#: The modes the twin's own filter starts it in: the ball on a face, where its flat-face
#: model holds (in a throw, a revolve or on the rounded end the ball leaves the face, and
#: a prediction started from the face's filter would part from a rig that is right).
PREDICTED_MODES = ("hold", "balance")
#: The modes the running behaviour's own estimator starts it in (the ball anywhere).
SEEDED_MODES = ("throw", "revolve", "balance_round")
#: The twin's telemetry columns (server.telemetry): the beam, the ball's d on a face,
#: alpha on an end, its centre in the world (every contact: the 3D view's ghost).
TWIN_COLUMNS = ("theta_twin", "d_twin", "alpha_twin", "ball_x_twin", "ball_y_twin")
NO_PREDICTION = dict.fromkeys(TWIN_COLUMNS, NAN)
#: Frames the filter takes after a (re)start before its speed is good enough to start
#: from (it starts at rest: a rolling ball's first prediction would part at once).
SETTLE_FRAMES = 6


class Twin:
    """The model run forward beside one rig (see the module docstring)."""

    def __init__(
        self, params: Params, period: float, model: str = "exact", compiled: bool = False
    ) -> None:
        """``compiled``: run the model with numba's kernel, as a simulated rig that already
        compiled it does (half the twin's cost on the virtual clock); the python steps
        otherwise, so that a lab's start never waits for numba."""
        self.params, self.period = params, period
        settings = SensorSettings(torque_limit=params.torque_limit, noise=0.0)
        self._world = SimRig(params, settings, model=model, compiled=compiled)
        self._running = False
        self._horizon = HORIZON  # the running prediction's length, s
        self._following = False  # the running prediction is a drop's: judged, reported
        self._t0 = -math.inf
        #: (t, predicted d, ball x, ball y) since the restart
        self._path: list[tuple[float, float, float, float]] = []
        self._mode = ""  # the mode the running prediction started in
        self._last_event = -math.inf
        A, B = linearize("balancing", params)
        self._kalman = BallKalman(A, B)
        self._seen = 0  # frames with the ball since the filter (re)started (0: stopped)
        self._prev: tuple[float, float, float] | None = None  # last tick's theta, rate, tau
        self._seq = -1
        self._frame = FaceFrame()  # the face the filter runs on (a revolve turns it over)
        self.events: list[dict[str, Any]] = []
        #: the newest judged horizon (a new dict each): the mode it started in and the
        #: residuals (measured - predicted): beam rad, ball d m, ball centre distance m
        self.residual: dict[str, Any] = {"mode": "", "theta": NAN, "d": NAN, "ball": NAN}
        #: ticks the model has run (each one SimRig step: the twin's cost)
        self.ticks = 0

    def update(
        self,
        sample: dict[str, Any],
        cmd: MotorCommand,
        est: Estimate,
        estimate: Callable[[], State | None] = lambda: None,
    ) -> dict[str, float]:
        """The twin's columns for one tick: ``sample`` its telemetry (``t``, ``mode``,
        ``theta``, ``theta_dot``, ``tau``, ``d_measured``, ``ball_x_measured``,
        ``ball_y_measured``), ``cmd`` its motor command, ``est`` the supervisor's estimate
        (the newest frame's number and capture time), ``estimate`` the running behaviour's
        whole state in the world (called at a restart in :data:`SEEDED_MODES`)."""
        t = float(sample["t"])
        self._track(sample, est)
        if self._running and t - self._t0 >= self._horizon - 1e-9:
            if self._following or sample.get("mode") == self._mode:
                self._judge(sample, est.t_capture)
            self._running = False
        if not self._running:
            self._running = self._seed(sample, estimate)
            self._t0, self._mode = t, str(sample.get("mode"))
            self._path = []
            if not self._following:
                self._horizon = HORIZONS.get(self._mode, HORIZON)
            if not self._running:
                self._horizon, self._following = HORIZON, False
        if not self._running:
            return dict(NO_PREDICTION)
        world = self._world
        st = world.truth()
        predicted = dict(zip(TWIN_COLUMNS, (st.theta, st.d, st.alpha, st.x, st.y), strict=True))
        self._path.append((t, st.d, st.x, st.y))
        self.ticks += 1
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

    def _seed(self, s: dict[str, Any], estimate: Callable[[], State | None]) -> bool:
        """Put the twin's world at the estimate; False without one (the ball not known to
        be on a face in hold and balance, no behaviour's estimate, the motor off)."""
        mode = s.get("mode")
        if mode in SEEDED_MODES and not self._following:
            st = estimate()
            if st is None:
                return False
            try:  # the model's range (the ball on its face or end, in flight off the beam)
                self._world.reset(st)
            except ValueError:
                return False
            return True
        theta, omega = float(s["theta"]), float(s["theta_dot"])
        d, d_dot = self._ball(s)
        other = mode not in PREDICTED_MODES and not self._following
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
        d_res = ball_res = NAN
        times = np.array([p[0] for p in self._path])
        if len(times) and times[0] <= t_cap <= times[-1]:
            path = np.array(self._path)
            d_cam = float(s.get("d_measured", NAN))
            if math.isfinite(d_cam):
                d_res = d_cam - float(np.interp(t_cap, times, path[:, 1]))
            cam = float(s.get("ball_x_measured", NAN)), float(s.get("ball_y_measured", NAN))
            if all(map(math.isfinite, cam)):
                model = (float(np.interp(t_cap, times, path[:, k])) for k in (2, 3))
                ball_res = math.dist(cam, model)
        self.residual = {"mode": self._mode, "theta": theta_res, "d": d_res, "ball": ball_res}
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
        theta_bound, ball_bound = BOUNDS[self._mode]
        parted = []
        if abs(theta_res) > theta_bound:
            parted.append(f"the beam {theta_res:+.3f} rad (bound {theta_bound:g})")
        if self._mode in PREDICTED_MODES and math.isfinite(d_res) and abs(d_res) > ball_bound:
            parted.append(f"the ball {1e3 * d_res:+.1f} mm (bound {1e3 * ball_bound:g} mm)")
        elif self._mode in SEEDED_MODES and ball_res > ball_bound:
            parted.append(f"the ball {1e3 * ball_res:.1f} mm from the model's "
                          f"(bound {1e3 * ball_bound:g} mm)")  # fmt: skip
        if parted and t - self._last_event >= EVENT_GAP:
            self._last_event = t
            self.events.append({
                "kind": "twin", "t": t,
                "message": f"the rig left its model: {' and '.join(parted)} off the "
                f"prediction {self._horizon:g} s ahead in {self._mode}",
                "theta_residual": theta_res, "d_residual": d_res, "ball_residual": ball_res,
            })  # fmt: skip
