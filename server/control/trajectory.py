"""Planning helpers shared by the throw, revolve and rounded-end manoeuvres.

- :class:`Ramp`: a piecewise-linear beam-angle reference (the thesis's ``create_FF_wav``).
- :func:`linearize_at`: ``(A, B)`` of the contact dynamics about any point of any
  segment, in the path coordinates ``(theta, theta_dot, s, s_dot)`` of
  :mod:`sim.geometry` (``sim.linearize`` covers only its two named equilibria).
- :func:`dlqr`: a discrete LQR gain for the 200 Hz loop (zero-order hold).
- :class:`TrackingPD`: the manoeuvres' own beam-angle tracking law, in torque; the
  planners simulate exactly this law, so a plan is reproduced on the nominal plant.
- :class:`FaceBalancer`: LQR with integral action that holds the ball at a point of the
  top face (theta = 0) or of the bottom face turned up (theta = pi).

The manoeuvres output torque directly (``Action.torque``) rather than a reference for
the supervisor's cascade: a launch needs the full 1 N m within 20 ms, faster than the
cascade's 30 rad/s angle loop, and a plan is only valid for the tracking law it was
simulated with.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from server.control.behaviour import Action, Behaviour, Estimate
from server.control.cascade import CascadeController
from server.control.transforms import end_angle, signed_distance
from sim import Params, Plant, State
from sim.model import Dynamics
from sim.sensors import CameraSensor, SensorSettings

#: Loop period the gains are computed for, s (the thesis's T_m).
LOOP_DT = 0.005


class Ramp:
    """Piecewise-linear signal through ``(times[i], values[i])``, constant outside."""

    def __init__(self, times: Sequence[float], values: Sequence[float]) -> None:
        t = np.asarray(times, dtype=float)
        v = np.asarray(values, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or len(t) < 2:
            raise ValueError("Ramp: times and values must be 1-D of equal length >= 2")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.diff(t) > 0)):
            raise ValueError("Ramp: times must be finite and strictly increasing, values finite")
        self.times, self.values = t, v

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def __call__(self, t: float) -> tuple[float, float]:
        """``(value, slope)`` at ``t``; the slope is that of the segment ``t`` lies in."""
        t_, v_ = self.times, self.values
        value = float(np.interp(t, t_, v_))
        i = int(np.searchsorted(t_, t, side="right")) - 1
        if i < 0 or i >= len(t_) - 1:
            return value, 0.0
        return value, float((v_[i + 1] - v_[i]) / (t_[i + 1] - t_[i]))


def equilibrium_torque(dyn: Dynamics, seg: int, theta: float, s: float) -> float:
    """Torque that keeps the beam still with the ball at rest at ``s`` (accel is affine)."""
    a0, _ = dyn.accel(seg, theta, 0.0, s, 0.0, 0.0)
    a1, _ = dyn.accel(seg, theta, 0.0, s, 0.0, 1.0)
    return -a0 / (a1 - a0)


def linearize_at(
    dyn: Dynamics, seg: int, x: Sequence[float], tau: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of ``(theta, theta_dot, s, s_dot)' = f(x, tau)`` about ``(x, tau)``."""

    def f(z: np.ndarray, u: float) -> np.ndarray:
        thdd, sdd = dyn.accel(seg, z[0], z[1], z[2], z[3], u)
        return np.array([z[1], thdd, z[3], sdd])

    x0 = np.asarray(x, dtype=float)
    eps = 1e-6
    A = np.column_stack(
        [(f(x0 + eps * e, tau) - f(x0 - eps * e, tau)) / (2 * eps) for e in np.eye(4)]
    )
    B = ((f(x0, tau + eps) - f(x0, tau - eps)) / (2 * eps)).reshape(4, 1)
    return A, B


def discretize(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ``x' = A x + B u``."""
    n, m = B.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = A * dt, B * dt
    e = expm(big)
    return e[:n, :n], e[:n, n:]


def dlqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, dt: float = LOOP_DT
) -> np.ndarray:
    """Gain ``K`` of ``u = -K x`` minimizing ``sum x'Qx + u'Ru`` for the sampled system."""
    Ad, Bd = discretize(A, B, dt)
    P = solve_discrete_are(Ad, Bd, Q, R)
    return np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


class TrackingPD:
    """``tau = kp (theta_ref - theta) + kd (theta_dot_ref - theta_dot) + ff``, N m."""

    def __init__(self, kp: float = 3.0, kd: float = 0.08) -> None:
        self.kp, self.kd = kp, kd

    def torque(
        self,
        theta_ref: float,
        theta_dot_ref: float,
        theta: float,
        theta_dot: float,
        ff: float = 0.0,
    ) -> float:
        return self.kp * (theta_ref - theta) + self.kd * (theta_dot_ref - theta_dot) + ff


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
    parameters; the equilibrium torque ``m2 g x_ball`` is fed forward.
    """

    Q = np.diag([1 / 0.05**2, 1 / 2.0**2, 1 / 0.006**2, 1 / 0.05**2, 1 / 0.005**2])
    R = np.array([[1 / 0.25**2]])

    def __init__(
        self, params: Params | None = None, face: str = "top", ref_accel: float = math.inf
    ) -> None:
        if face not in ("top", "bottom"):
            raise ValueError(f"face: must be 'top' or 'bottom', got {face!r}")
        if not ref_accel > 0:
            raise ValueError(f"ref_accel: must be > 0 m/s^2 (inf: no limit), got {ref_accel!r}")
        self.ref_accel = ref_accel
        self.params = params or Params.thesis()
        self.dyn = Dynamics(self.params)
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
        s_ref, self.ds_dd = self.dyn.path.from_thesis(self.seg, d_ref, 1.0)
        tau_eq = equilibrium_torque(self.dyn, self.seg, self.theta0, s_ref)
        A, B = linearize_at(self.dyn, self.seg, (self.theta0, 0.0, s_ref, 0.0), tau_eq)
        Ai = np.zeros((5, 5))
        Ai[:4, :4], Ai[4, 2] = A, 1.0
        Bi = np.vstack([B, [[0.0]]])
        self.K = dlqr(Ai, Bi, self.Q, self.R)[0]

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


# -- closed-loop rollouts on sim.Plant ------------------------------------------------------
# The planners check their plans with these, and the manoeuvre tests and benchmarks run
# the behaviours with them (the supervisor's loop runs the same behaviours on SimRig).


def perfect_estimate(st: State, t: float) -> Estimate:
    """The plant's true state as an :class:`Estimate` (no sensor)."""
    flat, end = st.contact == "flat", st.contact == "rounded" and st.end == "right"
    return Estimate(
        t=t, theta=st.theta, theta_dot=st.theta_dot,
        d=st.d if flat else math.nan, d_dot=st.d_dot if flat else math.nan,
        alpha=st.alpha if end else math.nan, alpha_dot=st.alpha_dot if end else math.nan,
        x=st.x, y=st.y, x_dot=st.x_dot, y_dot=st.y_dot,
        ball_found=st.contact != "lost", ball_age=0.0,
    )  # fmt: skip


class ModelPredictor:
    """Delay-compensating estimator on the nominal nonlinear model (for delayed frames).

    It keeps the ball's estimate at the capture time of the newest frame. A new frame
    propagates that estimate to the new capture time with the nominal plant and the
    torques actually applied, corrects the ball coordinate with an alpha-beta step
    (path arc length in contact, x and y in flight; a measured ball off the surface
    starts flight), then predicts to the present, where the encoder replaces the beam.
    Between frames the present estimate is stepped one tick with the applied torque.
    """

    #: Ticks of beam angle and torque kept for the replay from the last frame's capture, s
    #: (frames are 30 ms apart and 30 ms late; an anchor older than this, after a long
    #: time without the ball, is replayed from the oldest tick kept).
    HISTORY = 0.5

    def __init__(self, params: Params | None = None, gain: float = 0.5, rate_gain: float = 0.15):
        self._keep = round(self.HISTORY / LOOP_DT)
        self.plant = Plant(params or Params.thesis(), max_step=LOOP_DT)
        self.gain, self.rate_gain = gain, rate_gain
        #: the newest ticks, oldest first: t, theta, theta_dot, tau (at most HISTORY s)
        self.history: list[tuple[float, float, float, float]] = []
        self.anchor: State | None = None
        self.anchor_t = math.nan
        self.seq = -1
        self.frame = None

    def start(self, st: State, t: float) -> None:
        """Initialize from a known state (the behaviour tests start from rest)."""
        self.anchor, self.anchor_t = st, t
        self.plant.reset(st, t)

    def update(self, t: float, theta: float, theta_dot: float, frame, tau_prev: float) -> Estimate:
        """The estimate at tick ``t``; ``tau_prev`` is the torque applied since the last tick.

        A second call at the same tick (a behaviour's ``start`` and its first ``update``)
        does not step the model again: it would run 5 ms ahead until the replay passes it.
        """
        if self.history and t <= self.history[-1][0] + 1e-9:
            self.history[-1] = (t, theta, theta_dot, self.history[-1][3])
        else:
            if self.history:
                self._step_present(tau_prev)
            self.history.append((t, theta, theta_dot, 0.0))
            if len(self.history) > self._keep:
                del self.history[0]
        if frame is not None and frame.seq != self.seq:
            self.seq, self.frame = frame.seq, frame
            if frame.found:
                self._correct(frame)
        self._set_beam(theta, theta_dot)
        st = self.plant.state
        est = perfect_estimate(st, t)
        age = t - self.frame.t_capture if self.frame is not None else math.inf
        found = self.frame is not None and self.frame.found
        return Estimate(**{**est.__dict__, "ball_found": found, "ball_age": age})

    def use_params(self, params: Params) -> None:
        """Predict with ``params`` from now on (a fitted friction; the same geometry),
        keeping the estimate and the history."""
        old = self.plant
        self.plant = Plant(params, max_step=LOOP_DT)
        self.plant.reset(old.state, old.t)

    def applied(self, tau: float) -> None:
        """Record the torque commanded at the newest tick."""
        t, th, thd, _ = self.history[-1]
        self.history[-1] = (t, th, thd, tau)

    def _step_present(self, tau: float) -> None:
        if self.plant.contact != "lost":
            self.plant.step(tau, LOOP_DT)

    def _set_beam(self, theta: float, theta_dot: float) -> None:
        st = self.plant.state
        if st.contact == "lost":
            return
        self._reset(replace(st, theta=theta, theta_dot=theta_dot), self.plant.t)

    def _index(self, t: float) -> int:
        """Index of the newest kept tick at or before ``t`` (0 if ``t`` is older)."""
        return max(bisect.bisect_right(self.history, t + 1e-9, key=lambda h: h[0]) - 1, 0)

    def _correct(self, frame) -> None:
        plant = self.plant
        i0, i1 = self._index(self.anchor_t), self._index(frame.t_capture)
        _, th0, thd0, _ = self.history[i0]
        self._reset(replace(self.anchor, theta=th0, theta_dot=thd0), self.history[i0][0])
        for k in range(i0, i1):
            plant.step(self.history[k][3], LOOP_DT)
        _, th, thd, _ = self.history[i1]
        pred = replace(plant.state, theta=th, theta_dot=thd)
        self.anchor_t = self.history[i1][0]
        self.anchor = self._reset(self._blend(pred, frame.x, frame.y), self.anchor_t)
        for k in range(i1, len(self.history) - 1):
            plant.step(self.history[k][3], LOOP_DT)

    def _reset(self, st: State, t: float) -> State:
        """Reset the model to ``st``; a ball in flight inside the beam is put on its surface."""
        if st.contact == "flight":
            path = self.plant.path
            c, sn = math.cos(st.theta), math.sin(st.theta)
            bx, by = c * st.x + sn * st.y, -sn * st.x + c * st.y
            if path.core_distance(bx, by) < 1e-7:
                seg, s, _ = path.closest(bx, by)
                px, py, tx, ty, _ = path.frame(seg, s)
                bx, by = px + 1e-6 * ty, py - 1e-6 * tx
                st = replace(st, x=c * bx - sn * by, y=sn * bx + c * by)
        self.plant.reset(st, t)
        return st

    def _blend(self, pred: State, xm: float, ym: float) -> State:
        path = self.plant.path
        c, s = math.cos(pred.theta), math.sin(pred.theta)
        bx, by = c * xm + s * ym, -s * xm + c * ym
        g, h = self.gain, self.rate_gain / 0.03
        if pred.contact in ("flat", "rounded"):
            _seg_m, s_m, gap = path.closest(bx, by)
            if gap < 0.004:
                seg = {"top": 0, "bottom": 2}[pred.face] if pred.contact == "flat" else 3
                if pred.contact == "rounded" and pred.end == "left":
                    seg = 1
                q, qd = pred.d, pred.d_dot
                if pred.contact == "rounded":
                    q, qd = pred.alpha, pred.alpha_dot
                s0, sd0 = path.from_thesis(seg, q, qd)
                e = math.remainder(s_m - s0, path.perimeter)
                s1, sd1 = (s0 + g * e) % path.perimeter, sd0 + h * e
                seg1 = path.segment_of(s1)
                q1, qd1 = path.to_thesis(seg1, s1, sd1)
                base = {"theta": pred.theta, "theta_dot": pred.theta_dot}
                if seg1 in (0, 2):
                    return State.from_mapping(
                        {**base, "contact": "flat", "d": q1, "d_dot": qd1, "face": _FACE[seg1]}
                    )
                return State.from_mapping(
                    {**base, "contact": "rounded", "alpha": q1, "alpha_dot": qd1, "end": _END[seg1]}
                )
        if pred.contact == "lost" or math.isnan(pred.x):
            return pred
        ex, ey = xm - pred.x, ym - pred.y
        return State.from_mapping(
            {
                "contact": "flight", "theta": pred.theta, "theta_dot": pred.theta_dot,
                "x": pred.x + g * ex, "y": pred.y + g * ey,
                "x_dot": pred.x_dot + h * ex, "y_dot": pred.y_dot + h * ey,
            }
        )  # fmt: skip


_FACE = {0: "top", 2: "bottom"}
_END = {3: "right", 1: "left"}


@dataclass
class Rollout:
    """What a closed-loop run recorded, one entry per tick (SI units)."""

    t: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    contact: list[str] = field(default_factory=list)
    d: list[float] = field(default_factory=list)
    alpha: list[float] = field(default_factory=list)
    normal_force: list[float] = field(default_factory=list)
    tau: list[float] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)
    done: bool = False
    failed: str = ""
    events: list = field(default_factory=list)
    final: State | None = None


def run_behaviour(
    behaviour: Behaviour,
    plant: Plant,
    duration: float,
    sensors: SensorSettings | None = None,
    seed: int = 0,
    model_params: Params | None = None,
    estimator: str = "model",
    stop_when_done: bool = False,
) -> Rollout:
    """Run ``behaviour`` on ``plant`` for ``duration`` s at 200 Hz on a virtual clock.

    ``sensors=None`` feeds the true state; otherwise the camera of ``sim.sensors``
    (frames, latency, noise) feeds ``estimator``: ``"model"`` is the delay-compensating
    :class:`ModelPredictor` on ``model_params`` (the controller's nominal parameters),
    ``"camera"`` passes the newest frame's ball position as it is (the thesis's PID
    pipeline adds its own estimator), ``"raw"`` the supervisor's raw :class:`Estimate`
    (see :func:`raw_estimate`) for behaviours that own their estimator. A ``theta_ref``
    action goes through the section 7.1 cascade, a ``torque`` action to the motor; both
    get ``torque_ff``.
    """
    dt = LOOP_DT
    out = Rollout()
    camera = None if sensors is None else CameraSensor(sensors, np.random.default_rng(seed))
    predictor = ModelPredictor(model_params) if sensors is not None else None
    if predictor is not None:
        predictor.start(plant.state, plant.t)
    cascade = CascadeController()
    tau = 0.0
    started = False
    encoder: list[tuple[float, float]] = []
    for _k in range(round(duration / dt)):
        t = plant.t
        st = plant.state
        if camera is None:
            est = perfect_estimate(st, t)
        else:
            if camera.due(t):
                camera.capture(t, None if st.contact == "lost" else (st.x, st.y))
            frame = camera.read(t)
            est = predictor.update(t, st.theta, st.theta_dot, frame, tau)
            if estimator == "camera":
                est = camera_estimate(est, frame, t)
            elif estimator == "raw":
                encoder.append((t, st.theta))
                if len(encoder) > 100:  # 0.5 s of encoder history for capture-time angles
                    del encoder[0]
                est = raw_estimate(t, st.theta, st.theta_dot, frame, encoder)
        if not started:
            behaviour.start(est)
            started = True
        act: Action = behaviour.update(est, dt)
        if act.torque is not None:
            tau = act.torque + act.torque_ff
        elif act.theta_ref is not None:
            tau = cascade.update(
                act.theta_ref, st.theta, st.theta_dot, dt, act.theta_dot_ref, act.torque_ff
            )
        else:
            tau = act.torque_ff
        lim = plant.params.torque_limit
        tau = min(max(tau, -lim), lim)
        if predictor is not None:
            predictor.applied(tau)
        plant.tau = tau
        out.t.append(t)
        out.theta.append(st.theta)
        out.contact.append(st.contact)
        out.d.append(st.d)
        out.alpha.append(st.alpha)
        out.normal_force.append(plant.normal_force())
        out.tau.append(tau)
        out.phase.append(act.phase)
        if act.failed:
            out.failed = act.failed
            break
        if act.done and not out.done:
            out.done = True
            if stop_when_done:
                break
        plant.step(tau, dt)
    out.events = list(plant.events)
    out.final = plant.state
    return out


def camera_estimate(est: Estimate, frame, t: float) -> Estimate:
    """``est`` with the ball replaced by the newest frame's raw position (no prediction)."""
    if frame is None or not frame.found:
        return replace(est, x=math.nan, y=math.nan, ball_found=False)
    return replace(est, x=frame.x, y=frame.y, ball_found=True, ball_age=t - frame.t_capture)


def raw_estimate(
    t: float, theta: float, theta_dot: float, frame, encoder: list[tuple[float, float]]
) -> Estimate:
    """What the supervisor hands a mode: the newest frame in thesis coordinates.

    ``d_measured`` and ``alpha_measured`` use the beam angle at the frame's capture time,
    interpolated in ``encoder`` (a list of ``(t, theta)``, oldest first).
    """
    if frame is None:
        return Estimate(t, theta, theta_dot)
    if not frame.found:
        return Estimate(t, theta, theta_dot, frame_seq=frame.seq, t_capture=frame.t_capture)
    times = [e[0] for e in encoder]
    theta_c = float(np.interp(frame.t_capture, times, [e[1] for e in encoder]))
    return Estimate(
        t, theta, theta_dot, x=frame.x, y=frame.y, ball_found=True,
        ball_age=t - frame.t_capture, d_measured=signed_distance(frame.x, frame.y, theta_c),
        alpha_measured=end_angle(frame.x, frame.y, theta_c), frame_seq=frame.seq,
        t_capture=frame.t_capture,
    )  # fmt: skip
