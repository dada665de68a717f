"""A delay-compensating estimator on the nominal nonlinear model (throw and revolve).

:class:`ModelPredictor` follows the ball through lift-off, flight and impacts (the
nominal plant does), which the supervisor's raw camera estimate cannot.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import replace

from server.control.behaviour import Estimate
from server.control.timing import LOOP_PERIOD
from sim import Params, Plant, State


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
    Between frames the present estimate is stepped one tick (``period`` s) with the
    applied torque. The alpha-beta step's rate gain is per frame period: the camera's
    period as measured (``Estimate.frame_period``) comes with each update.
    """

    #: Ticks of beam angle and torque kept for the replay from the last frame's capture, s
    #: (the default camera's frames are 30 ms apart and 30 ms late; an anchor older than
    #: this, after a long time without the ball, is replayed from the oldest tick kept).
    HISTORY = 0.5

    def __init__(
        self,
        params: Params | None = None,
        period: float = LOOP_PERIOD,
        gain: float = 0.5,
        rate_gain: float = 0.15,
    ) -> None:
        self.period = period
        self._keep = round(self.HISTORY / period)
        self.plant = Plant(params or Params.thesis(), max_step=period)
        self.gain, self.rate_gain = gain, rate_gain
        self.frame_period = math.nan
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

    def update(
        self,
        t: float,
        theta: float,
        theta_dot: float,
        frame,
        tau_prev: float,
        frame_period: float,
    ) -> Estimate:
        """The estimate at tick ``t``; ``tau_prev`` is the torque applied since the last tick,
        ``frame_period`` the camera's period (s).

        A second call at the same tick (a behaviour's ``start`` and its first ``update``)
        does not step the model again: it would run a tick ahead until the replay passes it.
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
            self.seq, self.frame, self.frame_period = frame.seq, frame, frame_period
            if frame.found:
                self._correct(frame)
        self._set_beam(theta, theta_dot)
        st = self.plant.state
        est = perfect_estimate(st, t)
        age = t - self.frame.t_capture if self.frame is not None else math.inf
        found = self.frame is not None and self.frame.found
        return Estimate(**{**est.__dict__, "ball_found": found, "ball_age": age})

    def state(self) -> State | None:
        """The estimate of the whole hybrid state now (on a face, on an end, in flight);
        None before :meth:`start` or with the ball lost."""
        st = self.plant.state
        return None if self.anchor is None or st.contact == "lost" else st

    def use_params(self, params: Params) -> None:
        """Predict with ``params`` from now on (a fitted friction; the same geometry),
        keeping the estimate and the history."""
        old = self.plant
        self.plant = Plant(params, max_step=self.period)
        self.plant.reset(old.state, old.t)

    def applied(self, tau: float) -> None:
        """Record the torque commanded at the newest tick."""
        t, th, thd, _ = self.history[-1]
        self.history[-1] = (t, th, thd, tau)

    def _step_present(self, tau: float) -> None:
        if self.plant.contact != "lost":
            self.plant.step(tau, self.period)

    def _set_beam(self, theta: float, theta_dot: float) -> None:
        st = self.plant.state
        if st.contact == "lost":
            return
        self._reset(replace(st, theta=theta, theta_dot=theta_dot), self.plant.t)

    def _index(self, t: float) -> int:
        """Index of the newest kept tick at or before ``t`` (0 if ``t`` is older)."""
        return max(bisect.bisect_right(self.history, t + 1e-9, key=lambda h: h[0]) - 1, 0)

    def _correct(self, frame) -> None:
        """Replay the model from the last anchor to the frame's capture time (between
        ticks too: a camera's clock is not the loop's), blend the frame in there and
        replay on to the present tick."""
        hist = self.history
        t0 = max(self.anchor_t, hist[0][0])
        t1 = min(max(frame.t_capture, t0), hist[-1][0])
        th0, thd0 = self._beam_at(t0)
        self._reset(replace(self.anchor, theta=th0, theta_dot=thd0), t0)
        self._replay(t0, t1)
        th, thd = self._beam_at(t1)
        pred = replace(self.plant.state, theta=th, theta_dot=thd)
        self.anchor_t = t1
        self.anchor = self._reset(self._blend(pred, frame.x, frame.y), t1)
        self._replay(t1, hist[-1][0])

    def _beam_at(self, t: float) -> tuple[float, float]:
        """The encoder's beam angle and rate at ``t``, linear between the kept ticks."""
        i = self._index(t)
        ti, th, thd, _ = self.history[i]
        if i + 1 == len(self.history) or t <= ti + 1e-9:
            return th, thd
        tn, thn, thdn, _ = self.history[i + 1]
        w = (t - ti) / (tn - ti)
        return th + w * (thn - th), thd + w * (thdn - thd)

    def _replay(self, t0: float, t1: float) -> None:
        """Step the model from ``t0`` to ``t1`` (s) with the torques applied meanwhile
        (each held from its tick to the next)."""
        t = t0
        while t < t1 - 1e-9:
            i = self._index(t)
            t_next = self.history[i + 1][0] if i + 1 < len(self.history) else t1
            dt = min(t_next, t1) - t
            self.plant.step(self.history[i][3], dt)
            t += dt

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
        g, h = self.gain, self.rate_gain / self.frame_period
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
