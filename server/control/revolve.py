"""Revolve: half a turn of the beam carrying the ball over the right rounded end.

The plan is the family of equilibria with the ball on top of the right end: for a beam
angle ``theta*`` in ``[0, pi]`` the ball sits straight above the end's centre,
``alpha* = pi/2 - theta*``, i.e. ``u* = -R theta*`` in the arc coordinate ``u`` from the
top face's right corner (positive onto the top face, negative round the end and on to
the bottom face). :class:`RevolvePlan` sweeps ``theta*`` with a cosine profile (zero
rate at both ends), slow enough that the ball's normal force stays near ``m2 g``, and
gives at each instant the reference state, the torque feed-forward (the model's torque
for the reference beam acceleration with the ball at its reference) and an LQR gain
scheduled on ``theta*`` (from :func:`~server.control.trajectory.linearize_at`).

:class:`RevolveBehaviour` runs it on the supervisor's raw estimate with its own
:class:`~server.control.trajectory.ModelPredictor` (the delay-compensating model
estimator follows the ball across the face/end edges): ``approach`` (face LQR to the
start point), ``to-edge`` (the ball's reference moves to the corner), ``turn`` (the
sweep), ``balance`` (``FaceBalancer`` on the bottom face, now on top, at theta = pi).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.control.behaviour import Action, Estimate
from server.control.trajectory import (
    FaceBalancer,
    ModelPredictor,
    dlqr,
    linearize_at,
)
from sim import Params
from sim.model import Dynamics
from sim.sensors import Frame
from sim.state import State

#: LQR maxima on the path: theta (rad), theta_dot (rad/s), ball arc (m), arc rate (m/s),
#: torque (N m). As on the tip: a slow beam keeps the ball on the 27 mm end.
Q_MAX = (0.1, 0.2, 0.003, 0.003)
R_MAX = 0.003
#: The turn hands over to the bottom face's LQR this far past the corner, m.
HANDOVER = 0.003
#: Where the face LQR parks the ball before the turn: this far from the corner, m.
CORNER_GAP = 0.004
#: Set-point acceleration of the approach, m/s^2: at 0.5 the face LQR's lag let the
#: ball overshoot the start point by 3 mm and over the corner (half the lab's seeds).
APPROACH_ACCEL = 0.1
#: Torque limit during the turn, N m (the holding torque is at most m2 g d1/2 = 0.03).
TURN_TORQUE = 0.5
#: The turn's torque keeps the model's normal force above this, N (m2 g = 0.32 N).
N_MARGIN = 0.1
#: Time step of the gain schedule along the turn, s.
GAIN_STEP = 0.01


@dataclass(frozen=True)
class Reference:
    """The plan at one instant: path state, torque feed-forward and gain."""

    theta: float
    theta_dot: float
    u: float  # arc from the top face's right corner, m
    u_dot: float
    torque: float
    K: np.ndarray


class RevolvePlan:
    """The half turn with the ball riding on top of the right end (times from its start).

    The beam's rate follows a trapezoid: up to ``rate`` in ``ramp_time``, constant, and
    down to rest at theta = pi. The ball's reference is where it rests relative to the
    turning beam (:meth:`on_top`); the torque feed-forward is the model's torque for the
    reference beam acceleration with the ball there, and the LQR gain is computed every
    :data:`GAIN_STEP` s from :func:`~server.control.trajectory.linearize_at` at the
    reference (moving) state. It starts with the ball at rest at the top face's right
    corner and the beam level.
    """

    def __init__(
        self,
        params: Params | None = None,
        rate: float = 6.0,
        ramp_time: float = 0.05,
        brake_at: float = math.pi,
    ) -> None:
        self.params = p = params or Params.thesis()
        if not 0.5 <= rate <= 12:
            raise ValueError(f"rate: must be within [0.5, 12] rad/s, got {rate!r}")
        if not 0.01 <= ramp_time <= 1:
            raise ValueError(f"ramp_time: must be within [0.01, 1] s, got {ramp_time!r}")
        self.dyn = Dynamics(p)
        self.path = self.dyn.path
        if not 0.5 <= brake_at <= math.pi:
            raise ValueError(f"brake_at: must be within [0.5, pi] rad, got {brake_at!r}")
        self.rate, self.ramp_time = rate, ramp_time
        # rate: up to `rate` in ramp_time, cruise to theta = brake_at - the braking angle,
        # then a linear brake to rest at pi over the angle left
        brake_angle = max(math.pi - brake_at, 0.5 * rate * ramp_time)
        self.brake_time = 2 * brake_angle / rate
        cruise = math.pi - 0.5 * rate * ramp_time - brake_angle
        if cruise < 0:
            raise ValueError(f"brake_at: leaves no room to reach rate {rate!r}, got {brake_at!r}")
        self.cruise_end = ramp_time + cruise / rate
        self.duration = self.cruise_end + self.brake_time
        Q = np.diag([1 / m**2 for m in Q_MAX])
        R = np.array([[1 / R_MAX**2]])
        self._gains = []
        for t in np.arange(0.0, self.duration + GAIN_STEP, GAIN_STEP):
            th, thd, u, ud, thdd = self._state(t)
            seg, s = self.to_segment(min(u, -1e-6))  # on the end, also at the corner
            x = (th, thd, s, ud)
            tau = self._ff(seg, th, thd, s, ud, thdd)
            self._gains.append(dlqr(*linearize_at(self.dyn, seg, x, tau), Q, R)[0])

    # -- path coordinate ----------------------------------------------------------------
    def to_segment(self, u: float) -> tuple[int, float]:
        """``(segment, s)`` of the arc coordinate ``u``."""
        if u >= 0:
            return 0, u
        s = self.path.perimeter + u
        return self.path.segment_of(s), s

    def _ff(self, seg: int, theta, theta_dot, s, s_dot, theta_dd=0.0) -> float:
        """Torque giving ``theta_dd`` with the ball at ``(s, s_dot)`` (accel is affine)."""
        a0, _ = self.dyn.accel(seg, theta, theta_dot, s, s_dot, 0.0)
        a1, _ = self.dyn.accel(seg, theta, theta_dot, s, s_dot, 1.0)
        return (theta_dd - a0) / (a1 - a0)

    def torque_bounds(self, seg: int, th: float, thd: float, s: float, sd: float, limit: float):
        """Torque range within ``+-limit`` that keeps the normal force >= ``N_MARGIN``.

        The normal force is affine in the torque (through the beam's acceleration).
        """
        dyn = self.dyn
        n0 = dyn.normal_force(seg, th, thd, s, sd, dyn.accel(seg, th, thd, s, sd, 0.0)[0])
        n1 = dyn.normal_force(seg, th, thd, s, sd, dyn.accel(seg, th, thd, s, sd, 1.0)[0])
        lo, hi = -limit, limit
        slope = n1 - n0
        if abs(slope) > 1e-12:
            edge = (N_MARGIN - n0) / slope
            lo, hi = (max(lo, edge), hi) if slope > 0 else (lo, min(hi, edge))
        return (lo, hi) if lo <= hi else (0.5 * (lo + hi),) * 2

    # -- the plan -----------------------------------------------------------------------
    def beam(self, t: float) -> tuple[float, float, float]:
        """Beam ``(theta, theta_dot, theta_ddot)`` at ``t`` (trapezoidal rate)."""
        w, a, T = self.rate, self.rate / self.ramp_time, self.duration
        t = min(max(t, 0.0), T)
        if t < self.ramp_time:
            return 0.5 * a * t * t, a * t, a
        if t > self.cruise_end:
            b = w / self.brake_time
            r = T - t
            return math.pi - 0.5 * b * r * r, b * r, -b
        return w * (t - 0.5 * self.ramp_time), w, 0.0

    def on_top(self, theta: float, theta_dot: float, theta_dd: float = 0.0) -> float:
        """Arc ``u`` where the ball rests relative to the turning beam.

        In the beam's frame the ball feels gravity, the centrifugal ``theta_dot^2 r`` and
        the Euler force ``-theta_dd z x r``; on the end it rests where their sum is normal
        to the surface (world angle ``psi`` of the ball about the end's centre). Clamped to
        the end's corners: before the field's normal point reaches the end, the ball sits
        at the corner.
        """
        p = self.params
        R, half = p.R, 0.5 * p.d1
        w2 = theta_dot * theta_dot
        psi = 0.5 * math.pi
        for _ in range(50):  # a contraction: the field depends weakly on the ball's place
            x = half * math.cos(theta) + R * math.cos(psi)
            y = half * math.sin(theta) + R * math.sin(psi)
            gx, gy = w2 * x + theta_dd * y, -p.g + w2 * y - theta_dd * x
            psi, last = math.atan2(-gy, -gx), psi
            if abs(psi - last) < 1e-13:
                break
        alpha = math.remainder(psi - theta, 2 * math.pi)
        return min(max((alpha - 0.5 * math.pi) * R, -math.pi * R), 0.0)

    def _state(self, t: float) -> tuple[float, float, float, float, float]:
        th, thd, thdd = self.beam(t)
        u = self.on_top(th, thd, thdd)
        h = 1e-3
        u_dot = (self.on_top(*self.beam(t + h)) - self.on_top(*self.beam(t - h))) / (2 * h)
        return th, thd, u, u_dot, thdd

    def reference(self, t: float) -> Reference:
        """The plan at ``t`` s after the start of the turn (held after its end)."""
        th, thd, u, ud, thdd = self._state(t)
        seg, s = self.to_segment(u)
        k = min(max(round(t / GAIN_STEP), 0), len(self._gains) - 1)
        return Reference(th, thd, u, ud, self._ff(seg, th, thd, s, ud, thdd), self._gains[k])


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

    def __init__(
        self,
        params: Params | None = None,
        final_d: float = 0.05,
        plan: RevolvePlan | None = None,
    ) -> None:
        self.params = p = params or Params.thesis()
        half = 0.5 * p.d1
        if not (math.isfinite(final_d) and abs(final_d) < half):
            raise ValueError(f"final_d: must be within (-{half:g}, {half:g}) m, got {final_d!r}")
        self.plan = plan or RevolvePlan(p)
        self.start_d, self.final_d = 0.5 * p.d1 - CORNER_GAP, final_d
        # the set point's rate ramps: a step in it would kick the ball over the corner
        self.top = FaceBalancer(p, "top", ref_accel=APPROACH_ACCEL)
        self.bottom = FaceBalancer(p, "bottom", ref_accel=0.5)
        self.predictor = ModelPredictor(p)
        self.tau = 0.0
        self.phase = "approach"
        self.since = 0.0
        self.good_since = math.nan

    def start(self, est: Estimate) -> None:
        self.tau = 0.0
        self._frame = (-1, math.nan, math.nan)  # (seq, capture time, d) of the last frame
        self._enter("wait", est.t)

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
            self._enter("approach", est.t)
        elif est.t - self.since > self.APPROACH_TIMEOUT:
            return Action(torque=0.0, phase="approach", failed="no camera frame with the ball")
        tau = -3.0 * est.theta - 0.08 * est.theta_dot
        if est.ball_found and math.isfinite(est.d_measured):  # keep the ball pressed on
            lo, hi = self.plan.torque_bounds(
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
        return self.predictor.update(est.t, est.theta, est.theta_dot, frame, self.tau)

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
            self._enter("turn", e.t)
        elif e.t - self.since > self.APPROACH_TIMEOUT:
            return Action(torque=tau, phase="approach", failed="approach timed out")
        return Action(torque=tau, d_ref=self.start_d, phase="approach")

    def _turn(self, e: Estimate, dt: float) -> Action:
        action = self._track(e)
        arc = self._arc()
        on_face = arc is not None and arc[0] < -math.pi * self.params.R - HANDOVER
        if not action.failed and (on_face or e.t - self.since >= self.plan.duration):
            half = 0.5 * self.params.d1
            d = e.d if math.isfinite(e.d) else half
            self.bottom.set_reference(self.final_d, ramp_from=d)
            self.bottom.reset()
            self._enter("balance", e.t)
        return action

    def _track(self, e: Estimate) -> Action:
        ref = self.plan.reference(e.t - self.since)
        arc = self._arc()
        if arc is None or abs(arc[0] - ref.u) > self.FALL_TOL:
            return Action(torque=0.0, phase=self.phase, failed="ball fell off the end")
        err = np.array(
            [e.theta - ref.theta, e.theta_dot - ref.theta_dot, arc[0] - ref.u, arc[1] - ref.u_dot]
        )
        tau = ref.torque - float(ref.K @ err)
        pl = self.predictor.plant
        lo, hi = self.plan.torque_bounds(pl.seg, pl.th, pl.thd, pl.s, pl.sd, TURN_TORQUE)
        tau = min(max(tau, lo), hi)
        return Action(torque=tau, theta_dot_ref=ref.theta_dot, phase=self.phase)

    def _balance(self, e: Estimate, dt: float) -> Action:
        tau = self.bottom.torque(e, dt)
        pl = self.predictor.plant
        if pl.contact == "contact":  # the beam is still stopping: keep the ball pressed on
            lim = self.params.torque_limit
            lo, hi = self.plan.torque_bounds(pl.seg, pl.th, pl.thd, pl.s, pl.sd, lim)
            tau = min(max(tau, lo), hi)
        d = e.d if math.isfinite(e.d) else math.nan
        if math.isfinite(d) and abs(d - self.final_d) < self.DONE_TOL:
            if math.isnan(self.good_since):
                self.good_since = e.t
        else:
            self.good_since = math.nan
        done = math.isfinite(self.good_since) and e.t - self.good_since >= self.DONE_TIME
        return Action(torque=tau, d_ref=self.final_d, phase="balance", done=done)
