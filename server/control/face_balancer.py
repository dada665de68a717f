"""Holding the ball at a point of a face with LQR and integral action, in torque.

:class:`FaceBalancer` balances the top face (theta = 0) or the bottom face turned up
(theta = pi), with gains from :func:`~server.control.path_linearization.linearize_at`
discretized at the loop's period; the throw and the revolve use it before and after
their planned parts (and design its gains at the references they will need when they are
built: :meth:`FaceBalancer.design`).
"""

from __future__ import annotations

import math

import numpy as np

from server.control import designs
from server.control.behaviour import Estimate
from server.control.discrete import dlqr, zoh
from server.control.path_linearization import equilibrium_torque, linearize_at
from server.control.timing import LOOP_PERIOD
from sim import Params
from sim.model import dynamics


def face_coordinate(est: Estimate, face: str) -> tuple[float, float]:
    """The ball's ``(d, d_dot)`` on ``face``, continued over the right end.

    On a face this is the estimate's ``d`` (beam-frame x, eq. 5.27); on the right end
    the arc length past the corner is added to ``d1/2``, so a controller of the face can
    pull a ball back from the end. NaN if the ball is neither on a face nor on that end.
    """
    if math.isfinite(est.d):
        return est.d, est.d_dot
    if math.isfinite(est.alpha):
        p = _NOMINAL
        sign = 1.0 if face == "top" else -1.0
        arc = (0.5 * math.pi - sign * est.alpha) * p.R  # from the face's right corner
        return 0.5 * p.d1 + arc, -sign * est.alpha_dot * p.R
    return math.nan, math.nan


_NOMINAL = Params.thesis()


class FaceBalancer:
    """Hold the ball at ``d_ref`` on a face: LQR with integral action, torque output.

    The top face is balanced about theta = 0, the bottom face (after a half turn) about
    theta = pi. Gains come from :func:`linearize_at` at the reference with the nominal
    parameters, discretized at the loop's ``period`` (s); the equilibrium torque
    ``m2 g x_ball`` is fed forward.
    """

    Q = np.diag([1 / 0.05**2, 1 / 2.0**2, 1 / 0.006**2, 1 / 0.05**2, 1 / 0.005**2])
    R = np.array([[1 / 0.25**2]])

    def __init__(
        self,
        params: Params | None = None,
        face: str = "top",
        ref_accel: float = math.inf,
        period: float = LOOP_PERIOD,
    ) -> None:
        if face not in ("top", "bottom"):
            raise ValueError(f"face: must be 'top' or 'bottom', got {face!r}")
        if not ref_accel > 0:
            raise ValueError(f"ref_accel: must be > 0 m/s^2 (inf: no limit), got {ref_accel!r}")
        self.ref_accel = ref_accel
        self.period = period
        self.params = params or Params.thesis()
        self.dyn = dynamics(self.params)
        self.face = face
        self.seg = 0 if face == "top" else 2
        self.theta0 = 0.0 if face == "top" else math.pi
        self.d_ref = math.nan
        self.integral = 0.0

    #: Fastest motion of the internal set point towards a new reference, m/s.
    REF_SPEED = 0.08

    def set_reference(self, d_ref: float, ramp_from: float | None = None) -> None:
        """Move the set point (m on the face, |d_ref| < d1/2) and recompute the gains.

        With ``ramp_from`` the internal set point starts there and moves towards
        ``d_ref`` at :attr:`REF_SPEED`, so a large step does not saturate the motor (with a
        finite ``ref_accel`` the set point's rate ramps up too: no step in the rate
        reference, which would be a kick of 0.6 N m through the ``d_dot`` gain).
        """
        half = 0.5 * self.params.d1
        if not (math.isfinite(d_ref) and abs(d_ref) < half):
            raise ValueError(f"d_ref: must be within (-{half:g}, {half:g}) m, got {d_ref!r}")
        if d_ref == self.d_ref:
            return
        self.d_ref = d_ref
        self.d_set = d_ref if ramp_from is None else min(max(ramp_from, -half), half)
        self.v_set = 0.0
        self.ds_dd = self.dyn.path.from_thesis(self.seg, d_ref, 1.0)[1]
        self.K = self.design(d_ref)

    def design(self, d_ref: float) -> np.ndarray:
        """The LQR gains at ``d_ref`` (m), designed once per parameters, face, reference,
        weights and period (:mod:`server.control.designs`): a behaviour calls this when it
        is built for the references it will move to, so its phases take them from memory."""
        key = designs.key_of(
            "face_lqr", self.params, self.face, float(d_ref), self.Q, self.R, self.period
        )
        return designs.cached(key, lambda: self._design(d_ref))

    def _design(self, d_ref: float) -> np.ndarray:
        s_ref = self.dyn.path.from_thesis(self.seg, d_ref, 1.0)[0]
        tau_eq = equilibrium_torque(self.dyn, self.seg, self.theta0, s_ref)
        A, B = linearize_at(self.dyn, self.seg, (self.theta0, 0.0, s_ref, 0.0), tau_eq)
        Ai = np.zeros((5, 5))
        Ai[:4, :4], Ai[4, 2] = A, 1.0
        Bi = np.vstack([B, [[0.0]]])
        return dlqr(*zoh(Ai, Bi, self.period), self.Q, self.R)[0][0]

    def reset(self) -> None:
        self.integral = 0.0

    def torque(self, est: Estimate, dt: float) -> float:
        """Torque for this tick from the estimate (NaN-safe: no ball, level the beam)."""
        d, d_dot = face_coordinate(est, self.face)
        theta_err = math.remainder(est.theta - self.theta0, 2 * math.pi)
        if not math.isfinite(d):
            return -3.0 * theta_err - 0.08 * est.theta_dot
        remaining = self.d_ref - self.d_set
        v_goal = math.copysign(self.REF_SPEED, remaining)
        if math.isfinite(self.ref_accel):  # trapezoid: brake in time, ramp the rate
            v_goal = math.copysign(
                min(self.REF_SPEED, math.sqrt(2 * self.ref_accel * abs(remaining))), remaining
            )
            dv = self.ref_accel * dt
            v_goal = min(max(v_goal, self.v_set - dv), self.v_set + dv)
        self.v_set = v_goal
        step = self.v_set * dt
        if abs(step) >= abs(remaining):
            step, self.v_set = remaining, 0.0
        self.d_set += step
        s_set = self.dyn.path.from_thesis(self.seg, self.d_set, 0.0)[0]
        tau_eq = equilibrium_torque(self.dyn, self.seg, self.theta0, s_set)
        s_err = (d - self.d_set) * self.ds_dd
        sd = (d_dot - step / dt) * self.ds_dd
        if step == 0.0:  # integrate at the set point only: no wind-up while ramping
            self.integral = min(max(self.integral + s_err * dt, -0.02), 0.02)
        k = self.K
        u = k[0] * theta_err + k[1] * est.theta_dot + k[2] * s_err + k[3] * sd
        return tau_eq - u - k[4] * self.integral
