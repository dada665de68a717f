"""Tracking the planned half turn: time-varying LQR along a plan, one per ball friction.

:class:`TurnTracker` linearizes the model along a :class:`~server.control.turn_plan.TurnPlan`
at the 5 ms loop and runs the discrete Riccati recursion backwards from the bottom face's
stationary LQR at the end (:data:`~server.control.timing.LOOP_PERIOD` is the one rate the
shipped plans are tracked at: :func:`server.control.manoeuvres.check_rate` refuses a
revolve at another). :class:`TrackerFamily` holds one tracker per ball
friction in :data:`FRICTION_SCALES` (multiples of the model's b2), for the friction the
revolve's approach fits, and blends the two nearest. Both are pure numpy; where the
plans come from (shipped, cached, solved) is :mod:`server.plans`'s business.
"""

from __future__ import annotations

import math

import numpy as np

from server.control.discrete import dlqr, zoh
from server.control.timing import LOOP_PERIOD
from server.control.turn_plan import TurnPlan
from sim import Params

#: The ball frictions the revolve has a plan for, as multiples of the model's b2: the
#: turn tolerates about 12 % of error in b2/m2, and the approach fits it within 1-3 %
#: (:mod:`server.control.friction_fit`). With the default set, 1.2 has no plan.
FRICTION_SCALES = (0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15)


class TurnTracker:
    """Time-varying LQR along a :class:`TurnPlan` at the 5 ms loop (gains per tick)."""

    def __init__(
        self,
        plan: TurnPlan,
        q_max: tuple[float, float, float, float] = (0.1, 0.2, 0.003, 0.003),
        r_max: float = 0.3,
    ) -> None:
        self.plan: TurnPlan | None = plan
        self.duration = plan.duration
        n = math.ceil(plan.duration / LOOP_PERIOD)
        self.times = np.arange(n + 1) * LOOP_PERIOD
        cols = np.column_stack([plan.states, plan.torques])
        self.ref = np.column_stack([np.interp(self.times, plan.times, c) for c in cols.T])
        Q = np.diag([1 / m**2 for m in q_max])
        R = np.array([[1 / r_max**2]])
        Ad, Bd = self._models(plan)
        P = dlqr(Ad[-1], Bd[-1], Q, R)[1]
        self.gains = np.zeros((n + 1, 4))
        for k in range(n, -1, -1):
            a, b = Ad[k], Bd[k]
            K = np.linalg.solve(R + b.T @ P @ b, b.T @ P @ a)
            self.gains[k] = K[0]
            P = Q + a.T @ P @ (a - b @ K)
            P = 0.5 * (P + P.T)

    def _models(self, plan: TurnPlan, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """Zero-order-hold ``(Ad, Bd)`` at every tick of the reference, all at once: central
        differences of the plan's vectorized model, discretized as one stack."""

        def rates(X: np.ndarray) -> np.ndarray:
            th, thd, u, ud, tau = X.T
            a, b, _ = plan._f(th, thd, u, ud, tau)
            return np.stack([thd, a, ud, b], 1)

        cols = []
        for c in range(5):
            step = np.zeros(5)
            step[c] = eps
            cols.append((rates(self.ref + step) - rates(self.ref - step)) / (2 * eps))
        jac = np.stack(cols, 2)  # (ticks, 4, 5): d rates / d (state, torque)
        return zoh(jac[:, :, :4], jac[:, :, 4:], LOOP_PERIOD)

    def blended(self, other: TurnTracker, w: float) -> TurnTracker:
        """``(1 - w)`` of this tracker plus ``w`` of ``other`` (same length): references,
        feed-forward and gains; the plan is the nearer one's."""
        out = object.__new__(TurnTracker)
        out.plan = self.plan if w <= 0.5 else other.plan
        out.duration = self.duration if w <= 0.5 else other.duration
        out.times = self.times
        out.ref = (1 - w) * self.ref + w * other.ref
        out.gains = (1 - w) * self.gains + w * other.gains
        return out

    def __getstate__(self) -> dict:
        """Pickled without the plan (its model's functions do not pickle): the web side
        sends the trackers to the loop process, which needs only the arrays."""
        return {**self.__dict__, "plan": None}

    def at(self, t: float) -> tuple[np.ndarray, float, np.ndarray]:
        """``(reference state, torque feed-forward, gain)`` at ``t`` s into the turn."""
        k = min(max(round(t / LOOP_PERIOD), 0), len(self.times) - 1)
        return self.ref[k, :4], float(self.ref[k, 4]), self.gains[k]


class TrackerFamily:
    """Trackers of one parameter set's turn over the frictions it has plans for.

    ``plans`` maps a friction scale (of ``params.b2``) to its plan and must hold 1.0;
    :mod:`server.plans` finds them (a side of the family ends at the first friction with
    no plan). Building the trackers takes about 0.1 s, far longer than a 5 ms tick, so
    the family is built when a preset with the revolve is loaded; :meth:`at` then blends
    two neighbours in about 0.1 ms. It pickles (without the plans), so the web side
    builds it and the loop process adopts it.
    """

    def __init__(self, params: Params, plans: dict[float, TurnPlan]) -> None:
        if 1.0 not in plans:
            raise ValueError("plans: must hold the nominal friction's plan (scale 1.0)")
        self.params = params
        self.trackers = {f: TurnTracker(plan) for f, plan in sorted(plans.items())}
        self.scales = sorted(self.trackers)
        #: how far the planned ball path moves per unit of friction scale, m (the largest
        #: change of ``u`` between the end members): how much a fit beyond them matters
        lo, hi = self.trackers[self.scales[0]], self.trackers[self.scales[-1]]
        n = min(len(lo.ref), len(hi.ref))
        span = self.scales[-1] - self.scales[0]
        self.sensitivity = (
            float(np.abs(lo.ref[:n, 2] - hi.ref[:n, 2]).max() / span) if span else 0.0
        )

    def at(self, scale: float) -> TurnTracker:
        """The tracker for ``scale`` times the model's b2: the two nearest plans blended
        linearly (states, torques and gains), clamped to the family's range (a scale
        that is not a number: the nominal plan)."""
        if not math.isfinite(scale):
            scale = 1.0
        f = min(max(scale, self.scales[0]), self.scales[-1])
        hi = next(x for x in self.scales if x >= f)
        lo = max(x for x in self.scales if x <= f)
        a, b = self.trackers[lo], self.trackers[hi]
        if hi == lo or len(a.times) != len(b.times):
            return a if f - lo <= hi - f else b
        w = (f - lo) / (hi - lo)
        return a.blended(b, w)
