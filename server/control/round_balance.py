"""Balancing the ball on the tip of the right rounded end (thesis section 7.3).

The beam stands at theta = pi/2 and the ball sits on the end's tip, alpha = 0: an
unstable equilibrium. Each controller takes the supervisor's raw :class:`Estimate`
(``alpha_measured``: the newest frame through (5.29)-(5.30) at the capture-time angle)
and own their estimator:

- ``controller="pid"``, the thesis's scheme: the linear estimator (7.2)-(7.3) between
  frames, a PID on alpha giving the beam-angle reference ``pi/2 + u`` for the section
  7.1 cascade. No delay compensation.
- ``controller="lqr"``: :func:`server.control.lqr.revolving_lqr` (integral action) on
  ``sim.linearize("revolving")``, torque output, fed by
  :class:`server.control.kalman.BallKalman` on the alpha row of the same model (the
  camera's alpha applied at its capture time, predicted to now with the encoder and
  the torques applied).
- ``controller="lqr-beam"`` (:data:`TIP_CONTROLLER`, the default): the same LQR with
  a third of the torque (:data:`BEAM_MAXIMA`) fed by
  :class:`server.control.tip_kalman.TipKalman`, which also reads the ball from the
  beam (the encoder every tick sees the ball's push on the beam) and models the
  motor's command latency. With the identified ``b2`` and the default camera it keeps
  a ball placed 0.01 rad off within 0.1 rad (rms about 0.01 rad, the LQG floor 0.005),
  where ``lqr`` walks it 0.2-0.3 rad; but only while the beam's model is right: 2 % of
  inertia off and the filter chases a ball that is not there, the beam whipping round
  within 0.15 s. The camera-only ``BallKalman`` therefore runs alongside, and when the
  beam turns faster than the right model ever lets it (:data:`FALLBACK_RATE`) the
  balancing goes on as ``lqr`` in the same tick (:data:`FALLBACK_NOTE` in the event log).

Physics that shapes the design (``docs/manoeuvres.md`` has the numbers): the ball
leaves the 27 mm end as soon as the beam moves fast (a few rad/s), so the LQR weights
keep the torque tiny (about 0.5 N m/rad) and the torque is limited to 0.1 N m. With
the default parameters the tuned ball friction ``b2`` nearly cancels the unstable
pole (9.68 rad/s) with a zero in every channel (8.2 rad/s to psi, 9.67 rad/s to
theta): the tip is stabilizable (this LQR holds the ball with a noise-free camera up
to 30 ms latency) but only from within about 0.01 rad, and the default camera's
0.25 mm noise alone walks the ball off: no controller can keep ``rms alpha`` below
0.24 rad there (:func:`server.control.tip_limits.tip_floor`). With the identified
``b2`` it balances with the default camera.

The ball gets onto the tip by starting there in simulation (contact "rounded"), or as
the middle of a revolve (:mod:`server.control.revolve` passes theta = pi/2 with the
ball on the tip).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from server.control import designs
from server.control.behaviour import Action, Estimate
from server.control.kalman import BallKalman
from server.control.lqr import revolving_lqr
from server.control.pid import PID
from server.control.thesis_blocks import LinearEstimator
from server.control.timing import LOOP_PERIOD
from server.control.tip_kalman import TipKalman
from sim import Params
from sim.state import State

#: Beyond this |alpha| the ball is falling off the end: the manoeuvre has failed, rad.
ALPHA_LIMIT = math.pi / 3
#: Bryson maxima of the tip LQR: theta - pi/2, theta_dot, alpha, alpha_dot, integral of
#: alpha, torque. The small torque keeps the beam slow enough for the ball to stay on.
ROUND_MAXIMA = (0.1, 0.2, 0.1, 0.1, 0.1, 0.003)
#: The same for ``lqr-beam``, with a third of the torque: each step of the torque is
#: felt for an uncertain command latency, which the filter reads as the ball's push,
#: so the gentler the torque the better the beam shows the ball.
BEAM_MAXIMA = (*ROUND_MAXIMA[:5], 0.001)
#: Standard deviation of the camera's alpha (0.25 mm noise on the 27.3 mm radius), rad.
ALPHA_NOISE = 0.01
#: Start of the tip trials, rad (0.14 mm off the tip). On the default plant the region
#: from which even a perfect-state LQR recovers ends between 0.01 and 0.02 rad.
TIP_START = 0.005
#: Frames without the ball after which the manoeuvre has failed, s.
LOST_AFTER = 0.2

#: Beam rate beyond which ``lqr-beam``'s model of the beam is taken to be off and the
#: balancing falls back to ``lqr``, rad/s. With the right model a ball placed within
#: 0.01 rad keeps the beam below 0.37 rad/s, within 0.03 rad below 0.89 (50 seeds
#: each); with 2 % of inertia off the filter chases a ball that is not there and the
#: beam passes this within 0.15 s, from where ``lqr`` still holds the ball. (The
#: encoder's innovation grows no earlier: the filter explains it as the ghost ball.)
FALLBACK_RATE = 1.0
#: The event of the fallback (the page's event line shows it).
FALLBACK_NOTE = "lqr-beam: the beam's model is off, balancing on the camera (lqr)"

CONTROLLERS = ("lqr", "lqr-beam", "pid")
#: The controller that balances on the tip when the request names none (the carry onto
#: the end, :mod:`server.control.onto_end`, has its own default). ``lqr-beam`` holds the
#: ball 20 times closer to the tip than ``lqr`` with the default camera.
TIP_CONTROLLER = "lqr-beam"


class RoundBalanceBehaviour:
    """Hold the ball on the right end's tip; ``controller`` is one of :data:`CONTROLLERS`,
    designed for the loop's ``period`` (s)."""

    def __init__(
        self,
        params: Params | None = None,
        controller: str = TIP_CONTROLLER,
        torque_limit: float = 0.1,
        pid_gains: tuple[float, float, float] = (1.0, 0.0, 0.05),
        accel_noise: float = 5.0,
        period: float = LOOP_PERIOD,
    ) -> None:
        if controller not in CONTROLLERS:
            raise ValueError(
                f"controller: must be one of {', '.join(CONTROLLERS)}, got {controller!r}"
            )
        if not 0 < torque_limit <= 10:
            raise ValueError(f"torque_limit: must be within (0, 10] N m, got {torque_limit!r}")
        self.params = params or Params.thesis()
        self.controller = controller
        self.requested = controller
        A, B = designs.linearized("revolving", self.params)  # made once per parameter set
        #: the LQR of each estimator this controller may run: lqr-beam falls back to lqr
        self.lqrs = {
            name: revolving_lqr(A, B, dt=period, maxima=maxima, u_limit=torque_limit)
            for name, maxima in (("lqr", ROUND_MAXIMA), ("lqr-beam", BEAM_MAXIMA))
            if name in (controller, "lqr")
        }
        self.lqr, self.design = self.lqrs.get(controller, self.lqrs["lqr"])
        self.kalman = BallKalman(A, B, camera_noise=ALPHA_NOISE, accel_noise=accel_noise)
        self.tip = TipKalman(A, B, camera_noise=ALPHA_NOISE)
        kp, ki, kd = pid_gains
        self.pid = PID(kp, ki, kd, output_min=-0.6, output_max=0.6, integral_limit=0.1)
        self.linear = LinearEstimator(loop_period=period)
        self.seq = -1
        self.tau = 0.0
        self.beam = (0.5 * math.pi, 0.0)
        self.last_seen = math.nan

    def start(
        self,
        est: Estimate,
        ball: tuple[float, float] | None = None,
        ball_cov: np.ndarray | None = None,
    ) -> None:
        """Start at ``est``; the filters' ball from ``ball`` (``alpha`` rad, ``alpha_dot``
        rad/s, with its 2x2 covariance ``ball_cov``: a manoeuvre's own estimate, now), else
        the newest frame's ``alpha`` at rest (a ball placed on the tip)."""
        a0 = est.alpha_measured if math.isfinite(est.alpha_measured) else 0.0
        ball = (a0, 0.0) if ball is None else ball
        cov = np.diag([ALPHA_NOISE**2, 0.1**2]) if ball_cov is None else ball_cov
        self.kalman.reset(ball[0], ball[1], est.t, P0=cov)
        x0 = np.array([est.theta - 0.5 * math.pi, est.theta_dot, *ball])
        P0 = np.diag([1e-6, 1e-4, 0.0, 0.0])
        P0[2:, 2:] = cov
        self.tip.reset(x0, P0, est.t)
        self.controller = self.requested
        self.lqr, self.design = self.lqrs.get(self.controller, self.lqrs["lqr"])
        self.lqr.reset()
        self.pid.reset()
        self.linear.reset()
        self.seq, self.tau = -1, 0.0
        self.beam = (est.theta, est.theta_dot)
        self.last_seen = est.t

    def update(self, est: Estimate, dt: float) -> Action:
        new = est.frame_seq != self.seq
        self.seq = est.frame_seq
        if est.ball_found and math.isfinite(est.alpha_measured):
            self.last_seen = est.t
        if est.t - self.last_seen > LOST_AFTER:
            return Action(torque=0.0, phase="balance_round", failed="ball lost")
        if self.controller == "pid":
            return self._pid(est, new, dt)
        if self.controller == "lqr-beam":
            return self._lqr_beam(est, new, dt)
        return self._lqr(est, new, dt)

    def _lqr_beam(self, est: Estimate, new: bool, dt: float) -> Action:
        x = self.tip.tick(est.t, est.theta - 0.5 * math.pi, est.theta_dot, self.tau)
        if new and est.ball_found and math.isfinite(est.alpha_measured):
            self.tip.correct(est.alpha_measured, est.t_capture, est.frame_seq)
            x = self.tip.x
        self._camera(est, new)  # kept current for the fallback
        if abs(self.kalman.d) > ALPHA_LIMIT:
            return Action(torque=0.0, phase="balance_round", failed="ball fell off")
        if abs(est.theta_dot) > FALLBACK_RATE or abs(x[2]) > ALPHA_LIMIT:
            return replace(self._fall_back(est, dt), note=FALLBACK_NOTE)
        self.tau = self.lqr.update(np.array([est.theta, est.theta_dot, x[2], x[3]]), 0.0, dt)
        return Action(torque=self.tau, phase="balance_round")

    def _fall_back(self, est: Estimate, dt: float) -> Action:
        """Go on as ``lqr`` from this tick: its LQR takes over the integral of ``alpha``
        (the same state of the same augmented model) and acts on the camera's filter."""
        z = self.lqr.z
        self.controller = "lqr"
        self.lqr, self.design = self.lqrs["lqr"]
        self.lqr.reset()
        self.lqr.z = z
        return self._lqr_act(est, dt)

    def _camera(self, est: Estimate, new: bool) -> None:
        """Advance the camera-only ``BallKalman`` to this tick and apply a new frame."""
        kf = self.kalman
        if est.t > kf.filter.t + 1e-9:  # the torque held since the last tick
            kf.predict(self.beam[0] - 0.5 * math.pi, self.beam[1], self.tau, est.t - kf.filter.t)
        self.beam = (est.theta, est.theta_dot)
        if new and est.ball_found and math.isfinite(est.alpha_measured):
            kf.correct(est.alpha_measured, est.t_capture, est.frame_seq)

    def _lqr(self, est: Estimate, new: bool, dt: float) -> Action:
        self._camera(est, new)
        return self._lqr_act(est, dt)

    def _lqr_act(self, est: Estimate, dt: float) -> Action:
        kf = self.kalman
        if abs(kf.d) > ALPHA_LIMIT:
            return Action(torque=0.0, phase="balance_round", failed="ball fell off")
        x = np.array([est.theta, est.theta_dot, kf.d, kf.d_dot])
        self.tau = self.lqr.update(x, 0.0, dt)
        return Action(torque=self.tau, phase="balance_round")

    def _pid(self, est: Estimate, new: bool, dt: float) -> Action:
        if not math.isfinite(est.alpha_measured):
            return Action(theta_ref=0.5 * math.pi, phase="balance_round")
        alpha = self.linear.update(est.alpha_measured, new, est.frame_period)
        if abs(alpha) > ALPHA_LIMIT:
            return Action(theta_ref=0.5 * math.pi, phase="balance_round", failed="ball fell off")
        # theta follows theta_ref through the cascade, so the beam is a cart under the
        # ball's world angle psi = theta + alpha - pi/2 (psi'' = 257 psi - 2.05 theta''):
        # theta = -k alpha = -k/(1-k) psi stabilizes only for k in (0.33, 1), i.e. the
        # beam turns *against* alpha and overshoots under the ball
        u = self.pid.update(0.0, alpha, dt)
        return Action(theta_ref=0.5 * math.pi + u, phase="balance_round")

    def state_estimate(self) -> State | None:
        """The ball on the right end as this controller's filter has it now, the beam from
        the encoder (the twin starts from it); None for the PID, whose estimator (7.2)-(7.3)
        keeps no rate, and for a ball beyond the end's quarter turns."""
        if self.controller == "pid":
            return None
        if self.controller == "lqr-beam":
            th, thd, alpha, alpha_dot = (float(v) for v in self.tip.x)
            th += 0.5 * math.pi
        else:
            (th, thd), alpha, alpha_dot = self.beam, self.kalman.d, self.kalman.d_dot
        if not abs(alpha) <= 0.5 * math.pi:
            return None
        return State("rounded", th, thd, alpha=alpha, alpha_dot=alpha_dot, end="right")
