"""Revolve: half a turn of the beam carrying the ball over the right rounded end.

The turn is planned on the nonlinear model with the ball friction
(:class:`~server.control.turn_plan.TurnPlan`, direct collocation) and tracked with a
time-varying LQR (:class:`~server.control.turn_tracker.TurnTracker`), the torque clipped
to the range that keeps the model's normal force above :data:`N_MARGIN`
(:func:`torque_bounds`).

:class:`RevolveBehaviour` runs it on the supervisor's raw estimate with its own
:class:`~server.control.model_predictor.ModelPredictor` (the delay-compensating model
estimator follows the ball across the face/end edges): ``wait`` (level the beam until it
is calm), ``approach`` (face LQR to the plan's start point by the corner), ``turn`` (the
plan), ``balance`` (``FaceBalancer`` on the bottom face, now on top, at theta = pi).

It is written for the top face up and the right end; the supervisor runs it in the
:class:`~server.control.face_frame.FaceFrame` of the face up and the end requested, so
the one planned family carries the ball over either end from either face.
"""

from __future__ import annotations

import math

import numpy as np

from server.control.behaviour import Action, Estimate
from server.control.face_balancer import FaceBalancer
from server.control.friction_fit import FrictionFit
from server.control.model_predictor import ModelPredictor
from server.control.turn_plan import START_GAP
from server.control.turn_tracker import TrackerFamily
from sim import Params
from sim.model import Dynamics, dynamics
from sim.sensors import Frame
from sim.state import State

#: Where the face LQR parks the ball before the turn: this far from the corner, m (the
#: plan starts there).
CORNER_GAP = START_GAP
#: Set-point acceleration of the approach, m/s^2: at 0.5 the face LQR's lag let the
#: ball overshoot the start point by 3 mm and over the corner (half the lab's seeds).
APPROACH_ACCEL = 0.1
#: The plan is taken for this much more friction than the fit: the turn tolerates about
#: 8 % less ball friction than planned but only 4 % more, so this centres the window on
#: the fit (its error: mean 0.9 %, max 3.4 % in benchmarks/revolve_success.py).
PLAN_FRICTION_BIAS = 1.02
#: A fit beyond the family's frictions that would move the planned ball path by more than
#: this (m, by the family's sensitivity) stops the revolve before the turn: the nearest
#: plan would lose the ball (with the default friction 2 mm is 5 % beyond; with the
#: identified one, whose plans hardly depend on it, 2 mm is never reached).
PLAN_SHIFT_LIMIT = 0.002
#: Torque limit during the turn, N m (the plan's torque stays within 0.35 N m).
TURN_TORQUE = 0.5
#: The turn's torque keeps the model's normal force above this, N (m2 g = 0.32 N; the
#: plan keeps 0.12). At 0.1 the clip held back the feedback on perturbed plants, whose
#: normal force the nominal model mispredicts: 7 of 50 completed, at 0.05 15 of 50.
N_MARGIN = 0.05


def torque_bounds(
    dyn: Dynamics, seg: int, th: float, thd: float, s: float, sd: float, limit: float
) -> tuple[float, float]:
    """Torque range within ``+-limit`` that keeps the normal force >= ``N_MARGIN``.

    The normal force is affine in the torque (through the beam's acceleration).
    """
    n0 = dyn.normal_force(seg, th, thd, s, sd, dyn.accel(seg, th, thd, s, sd, 0.0)[0])
    n1 = dyn.normal_force(seg, th, thd, s, sd, dyn.accel(seg, th, thd, s, sd, 1.0)[0])
    lo, hi = -limit, limit
    slope = n1 - n0
    if abs(slope) > 1e-12:
        edge = (N_MARGIN - n0) / slope
        lo, hi = (max(lo, edge), hi) if slope > 0 else (lo, min(hi, edge))
    return (lo, hi) if lo <= hi else (0.5 * (lo + hi),) * 2


def final_balancer(params: Params) -> FaceBalancer:
    """The balancer of the bottom face, up after the turn (its set point's rate ramps);
    :func:`server.commands.prepare` designs its gains at a requested target."""
    return FaceBalancer(params, "bottom", ref_accel=0.5)


class RevolveBehaviour:
    """Approach, carry the ball over the right end with the half turn, balance on top."""

    #: Approach: within this of the start point and slower than APPROACH_SPEED for 0.2 s.
    APPROACH_TOL, APPROACH_SPEED, APPROACH_TIMEOUT = 0.002, 0.005, 8.0
    #: Done after this long within DONE_TOL of the final point on the bottom face.
    DONE_TIME, DONE_TOL = 0.5, 0.003
    #: The approach starts on a beam within CALM_ANGLE (rad) of level turning slower than
    #: CALM_RATE (rad/s), with the ball slower than CALM_SPEED (m/s) between the last two
    #: frames, the predictor's starting rate. The lab's LQR balance swings the beam by
    #: +-0.03 rad at up to 1.3 rad/s: started there, the predictor had the ball at rest on
    #: a moving beam and the face LQR's answer to the rate (-0.4 N m) threw it off.
    CALM_ANGLE, CALM_RATE, CALM_SPEED = 0.02, 0.1, 0.02
    #: Torque limit while levelling the beam for the approach, N m.
    LEVEL_TORQUE = 0.2
    #: A tracking error beyond this (ball arc, m) means the ball is falling off.
    FALL_TOL = 0.02

    def __init__(self, params: Params, family: TrackerFamily, final_d: float = 0.05) -> None:
        self.params = p = params
        half = 0.5 * p.d1
        if not (math.isfinite(final_d) and abs(final_d) < half):
            raise ValueError(f"final_d: must be within (-{half:g}, {half:g}) m, got {final_d!r}")
        self.family = family
        self.tracker = self.family.at(1.0)  # until the approach has fitted the friction
        self.dyn = dynamics(p)
        self.start_d, self.final_d = 0.5 * p.d1 - CORNER_GAP, final_d
        # the set point's rate ramps: a step in it would kick the ball over the corner
        self.top = FaceBalancer(p, "top", ref_accel=APPROACH_ACCEL)
        self.bottom = final_balancer(p)
        self.top.design(self.start_d)  # now, not in the tick that starts the phase
        self.bottom.design(final_d)
        self.predictor = ModelPredictor(p)
        self.fit = FrictionFit(self.dyn)
        self.friction_scale: float | None = None  # the fitted b2 / the model's
        self.tau = 0.0
        self.phase = "approach"
        self.since = 0.0
        self.good_since = math.nan

    def start(self, est: Estimate) -> None:
        """(Re)start from ``wait``: a fresh predictor on the model's friction, no fit yet."""
        self.tau = 0.0
        self._frame = (-1, math.nan, math.nan)  # (seq, capture time, d) of the last frame
        self.friction_scale = None
        self.tracker = self.family.at(1.0)
        self.predictor = ModelPredictor(self.params)
        self._enter("wait", est.t)

    def state_estimate(self) -> State | None:
        """The model predictor's state now, over the end and onto the other face (the
        twin starts from it); None while waiting for a calm beam (not started yet)."""
        return self.predictor.state()

    def _wait(self, est: Estimate, dt: float) -> Action:
        """Level the beam (keeping the ball pressed on) until it is calm with the ball in
        view; then start the predictor at the ball's measured place and rate."""
        seen = est.ball_found and math.isfinite(est.d_measured)
        v = math.nan
        if seen and est.frame_seq != self._frame[0]:
            seq, tc, d0 = self._frame
            if seq >= 0 and est.t_capture > tc:
                v = (est.d_measured - d0) / (est.t_capture - tc)
            self._frame = (est.frame_seq, est.t_capture, est.d_measured)
        calm = abs(est.theta) < self.CALM_ANGLE and abs(est.theta_dot) < self.CALM_RATE
        if seen and calm and abs(v) < self.CALM_SPEED:
            d = est.d_measured + v * (est.t - est.t_capture)
            self.predictor.start(State("flat", est.theta, est.theta_dot, d=d, d_dot=v), est.t)
            near = abs(d - self.start_d) < 0.002  # no ramp (and no set-point kick) if close
            self.top.set_reference(self.start_d, ramp_from=None if near else d)
            self.top.reset()
            self.fit.start(est.t, est.theta, est.theta_dot)
            self._enter("approach", est.t)
        elif est.t - self.since > self.APPROACH_TIMEOUT:
            return Action(torque=0.0, phase="approach", failed="no camera frame with the ball")
        tau = -3.0 * est.theta - 0.08 * est.theta_dot
        if est.ball_found and math.isfinite(est.d_measured):  # keep the ball pressed on
            lo, hi = torque_bounds(
                self.dyn,
                0,
                est.theta,
                est.theta_dot,
                0.5 * self.params.d1 - est.d_measured,
                0.0,
                self.LEVEL_TORQUE,
            )
            tau = min(max(tau, lo), hi)
        return Action(torque=tau, phase="approach")

    def _enter(self, phase: str, t: float) -> None:
        self.phase, self.since, self.good_since = phase, t, math.nan

    def _predict(self, est: Estimate) -> Estimate:
        frame = None
        if est.frame_seq >= 0:
            frame = Frame(est.frame_seq, est.t_capture, est.t, est.ball_found, est.x, est.y)
        return self.predictor.update(
            est.t, est.theta, est.theta_dot, frame, self.tau, est.frame_period
        )

    def _arc(self) -> tuple[float, float] | None:
        """The predicted ball's ``(u, u_dot)``; None off the beam or on the left end."""
        pl = self.predictor.plant
        if pl.contact != "contact" or pl.seg == 1:
            return None
        if pl.seg == 0:
            return pl.s, pl.sd
        return pl.s - pl.path.perimeter, pl.sd

    def update(self, est: Estimate, dt: float) -> Action:
        if self.phase == "wait":
            action = self._wait(est, dt)
            self.tau = action.torque or 0.0
            if self.phase == "wait":
                return action
        if self.phase == "approach":
            self.fit.tick(est.t, est.theta, est.theta_dot)
            if est.ball_found and est.frame_seq != self._frame[0]:
                self._frame = (est.frame_seq, est.t_capture, est.d_measured)
                self.fit.frame(est.t_capture, est.d_measured)
        e = self._predict(est)
        action = getattr(self, "_" + self.phase.replace("-", "_"))(e, dt)
        tau = (action.torque or 0.0) + action.torque_ff
        self.tau = min(max(tau, -self.params.torque_limit), self.params.torque_limit)
        self.predictor.applied(self.tau)
        return action

    def _approach(self, e: Estimate, dt: float) -> Action:
        tau = self.top.torque(e, dt)
        near = abs(e.d - self.start_d) < self.APPROACH_TOL and abs(e.d_dot) < self.APPROACH_SPEED
        if not near:
            self.good_since = math.nan
        elif math.isnan(self.good_since):
            self.good_since = e.t
        if near and e.t - self.good_since >= 0.2:
            self.friction_scale = scale = self.fit.scale()
            fitted = scale or 1.0
            planned = fitted * PLAN_FRICTION_BIAS
            lo, hi = self.family.scales[0], self.family.scales[-1]
            beyond = max(planned - hi, lo - planned, 0.0)
            if beyond * self.family.sensitivity > PLAN_SHIFT_LIMIT:
                why = (
                    f"ball friction fitted at {fitted:.3f} of the model's b2/m2, beyond the "
                    f"plans for {lo:g}-{hi:g}: not turning (is the model's b2 right?)"
                )
                return Action(torque=tau, phase="approach", failed=why)
            self.tracker = self.family.at(planned)
            if scale is not None:
                p = self.params
                self.predictor.use_params(p.replace(b2=p.b2 * scale))
            self._enter("turn", e.t)
            return Action(torque=tau, d_ref=self.start_d, phase="approach", note=self._fitted())
        elif e.t - self.since > self.APPROACH_TIMEOUT:
            return Action(torque=tau, phase="approach", failed="approach timed out")
        return Action(torque=tau, d_ref=self.start_d, phase="approach")

    def _fitted(self) -> str:
        if self.friction_scale is None:
            return (
                "revolve: the approach could not tell the ball friction; turning with the plan "
                f"for {PLAN_FRICTION_BIAS:g} of the model's"
            )
        return f"revolve: ball friction fitted at {self.friction_scale:.3f} of the model's b2/m2"

    def _turn(self, e: Estimate, dt: float) -> Action:
        action = self._track(e)
        if not action.failed and e.t - self.since >= self.tracker.duration:
            half = 0.5 * self.params.d1
            d = e.d if math.isfinite(e.d) else half
            self.bottom.set_reference(self.final_d, ramp_from=d)
            self.bottom.reset()
            self._enter("balance", e.t)
        return action

    def _track(self, e: Estimate) -> Action:
        ref, ff, K = self.tracker.at(e.t - self.since)
        arc = self._arc()
        if arc is None or abs(arc[0] - ref[2]) > self.FALL_TOL:
            return Action(torque=0.0, phase=self.phase, failed="ball fell off the end")
        err = np.array([e.theta - ref[0], e.theta_dot - ref[1], arc[0] - ref[2], arc[1] - ref[3]])
        tau = ff - float(K @ err)
        pl = self.predictor.plant
        lo, hi = torque_bounds(self.dyn, pl.seg, pl.th, pl.thd, pl.s, pl.sd, TURN_TORQUE)
        tau = min(max(tau, lo), hi)
        return Action(torque=tau, theta_dot_ref=float(ref[1]), phase=self.phase)

    def _balance(self, e: Estimate, dt: float) -> Action:
        tau = self.bottom.torque(e, dt)
        pl = self.predictor.plant
        if pl.contact == "contact":  # the beam is still stopping: keep the ball pressed on
            lim = self.params.torque_limit
            lo, hi = torque_bounds(self.dyn, pl.seg, pl.th, pl.thd, pl.s, pl.sd, lim)
            tau = min(max(tau, lo), hi)
        d = e.d if math.isfinite(e.d) else math.nan
        if math.isfinite(d) and abs(d - self.final_d) < self.DONE_TOL:
            if math.isnan(self.good_since):
                self.good_since = e.t
        else:
            self.good_since = math.nan
        done = math.isfinite(self.good_since) and e.t - self.good_since >= self.DONE_TIME
        return Action(torque=tau, d_ref=self.final_d, phase="balance", done=done)
