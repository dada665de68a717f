"""The revolve's half turn planned on the nonlinear model with the ball friction.

:class:`TurnPlan` solves the whole turn as one optimal-control problem by direct
collocation (trapezoidal, ``scipy.optimize.minimize`` with SLSQP): the decision
variables are the duration and, at each node, the beam angle and rate, the ball's arc
coordinate ``u`` and its rate (``u`` from the top face's right corner, positive onto the
top face, negative round the right end and on along the bottom face) and the motor
torque. The dynamics are the exact model's (:mod:`sim.model`, the segment chosen by
``u``), so the tuned ball friction ``b2``, which drags the ball along with the turning
beam, is in the plan rather than a disturbance. Constraints: the ball starts at rest
``start_gap`` from the corner on a level, still beam; the beam ends at rest at pi with
the ball past the bottom face's corner, at rest or rolling inwards; the normal force
stays above ``n_min`` at every node; the torque within ``torque_max``. The cost is the
torque's energy and smoothness plus the ball's relative rolling speed (the friction).

The plan is tracked with a time-varying LQR: the model linearized along the plan at the
loop rate, the discrete Riccati recursion run backwards from the bottom face's
stationary LQR at the end. :class:`TrackerFamily` keeps one tracker per ball friction
in :data:`FRICTION_SCALES`, for the friction the revolve's approach fits.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import math
import os
import threading

import numpy as np
from scipy import __version__ as scipy_version
from scipy.linalg import expm, solve_discrete_are
from scipy.optimize import minimize

from server.control.trajectory import LOOP_DT
from sim import Params
from sim.cache import cache_dir
from sim.model import Dynamics, end_accel, end_normal, flat_accel, flat_normal

#: Collocation nodes over the turn.
NODES = 40
#: Scales of the dynamics defects (theta, theta_dot, u, u_dot) so SLSQP sees O(1) rows.
DEFECT_SCALE = np.array([1.0, 10.0, 0.01, 0.1])
#: Cost weights: torque energy, the ball's relative rolling (the friction), smoothness.
W_TORQUE, W_ROLL, W_SMOOTH = 10.0, 100.0, 10.0
#: The ball's arc rate at the end of the turn, m/s (negative: rolling inwards).
END_RATE = (-0.05, 0.02)
#: The normal force's floor of the last attempt of :func:`tracker_for`, N.
FALLBACK_N_MIN = 0.06
#: Where the turn starts the ball: on the top face this far from its right corner, m.
START_GAP = 0.006
#: SLSQP's options; with the weights and scales, part of the key of a failed solve's
#: marker, so a change to the solver does not trust an old failure.
SOLVER_OPTIONS = {"maxiter": 500, "ftol": 1e-9}
SOLVER = repr((SOLVER_OPTIONS, W_TORQUE, W_ROLL, W_SMOOTH, DEFECT_SCALE.tolist(), scipy_version))


def _check(name: str, value: float, low: float, high: float) -> None:
    if not (math.isfinite(value) and low <= value <= high):
        raise ValueError(f"{name}: must be within [{low:g}, {high:g}], got {value!r}")


class TurnPlan:
    """The planned half turn: node times, states ``(theta, theta_dot, u, u_dot)``, torques.

    ``start_gap``: the ball's start on the top face, m from the corner; ``end_gap``: the
    range of its end on the bottom face, m past the corner; ``n_min``: the normal force's
    floor, N; ``torque_max``: N m; ``max_duration``: the longest turn, s (the optimum
    takes all of it: a slower turn needs less torque); ``initial``: a plan to start the
    solver from (by default a cosine half turn). Solving takes 2-60 s, so a solution is
    kept in :func:`sim.cache.cache_dir` and reused (after checking its constraints) by
    the next start, and so is a failure from a given start (a ``.infeasible`` file:
    delete the folder after changing the problem's code); :func:`tracker_for` also
    keeps one plan per parameter set in memory. Raises ``RuntimeError`` if the solver
    finds no plan within the constraints.
    """

    def __init__(
        self,
        params: Params | None = None,
        start_gap: float = START_GAP,
        end_gap: tuple[float, float] = (0.010, 0.030),
        n_min: float = 0.12,
        torque_max: float = 0.5,
        max_duration: float = 0.7,
        initial: TurnPlan | None = None,
    ) -> None:
        self.params = p = params or Params.thesis()
        _check("start_gap", start_gap, 0.0, 0.02)
        _check("end_gap[0]", end_gap[0], 0.0, 0.05)
        _check("end_gap[1]", end_gap[1], end_gap[0], 0.05)
        _check("n_min", n_min, 0.0, 0.3)
        _check("torque_max", torque_max, 0.05, p.torque_limit)
        _check("max_duration", max_duration, 0.4, 2.0)
        self.dyn = dyn = Dynamics(p)
        self.path = dyn.path
        self.half = math.pi * p.R  # arc length of an end
        self.start_gap, self.end_gap = start_gap, end_gap
        self.n_min, self.torque_max = n_min, torque_max
        self._fns = {}
        for seg in (0, 3, 2):
            k = dyn.constants(seg)
            acc = (flat_accel if seg != 3 else end_accel)(k, np.cos, np.sin)
            nrm = (flat_normal if seg != 3 else end_normal)(acc, k, np.cos, np.sin)
            self._fns[seg] = (acc, nrm)
        z = self._solve(max_duration, initial)
        self.duration = float(z[0])
        X = z[1:].reshape(NODES + 1, 5)
        self.times = np.linspace(0.0, self.duration, NODES + 1)
        self.states, self.torques = X[:, :4], X[:, 4]
        self.normal = self._f(*X.T)[2]

    # -- model on the arc coordinate ------------------------------------------------------
    def _f(self, th, thd, u, ud, tau):
        """``(theta_ddot, u_ddot, N)`` arrays, each node on the segment its ``u`` is on."""
        s = np.where(u >= 0, u, self.path.perimeter + u)
        masks = ((0, u >= 0), (3, (u < 0) & (u >= -self.half)), (2, u < -self.half))
        out = [np.zeros(np.shape(u)) for _ in range(3)]
        for seg, m in masks:
            acc, nrm = self._fns[seg]
            a, b = acc(th, thd, s, ud, tau)
            n = nrm(th, thd, s, ud, tau)
            out = [np.where(m, v, o) for v, o in zip((a, b, n), out, strict=True)]
        return out

    # -- the optimal-control problem ------------------------------------------------------
    def _unpack(self, z):
        return z[0], z[1:].reshape(NODES + 1, 5)

    def _node_terms(self, X):
        """``F = (theta_dot, theta_ddot, u_dot, u_ddot)`` and ``N`` at every node."""
        th, thd, u, ud, tau = X.T
        a, b, n = self._f(th, thd, u, ud, tau)
        return np.stack([thd, a, ud, b], 1), n

    def _node_jac(self, X, eps=1e-7):
        """``dF/dX`` (nodes, 4, 5) and ``dN/dX`` (nodes, 5) node by node: each node's terms
        depend on its own variables only, so one perturbation serves all nodes."""
        F0, n0 = self._node_terms(X)
        dF, dn = np.zeros((NODES + 1, 4, 5)), np.zeros((NODES + 1, 5))
        for c in range(5):
            Xp = X.copy()
            Xp[:, c] += eps
            F1, n1 = self._node_terms(Xp)
            dF[:, :, c], dn[:, c] = (F1 - F0) / eps, (n1 - n0) / eps
        return F0, n0, dF, dn

    def _eq(self, z):
        T, X = self._unpack(z)
        F, _ = self._node_terms(X)
        h = T / NODES
        d = (X[1:, :4] - X[:-1, :4] - 0.5 * h * (F[1:] + F[:-1])) / DEFECT_SCALE
        start = (X[0, :4] - (0.0, 0.0, self.start_gap, 0.0)) / (1.0, 1.0, 0.01, 0.1)
        return np.concatenate([d.ravel(), start, [X[-1, 0] - math.pi, X[-1, 1]]])

    def _eq_jac(self, z):
        T, X = self._unpack(z)
        F, _, dF, _ = self._node_jac(X)
        h, n = T / NODES, NODES
        J = np.zeros((4 * n + 6, len(z)))
        eye = np.zeros((4, 5))
        eye[:, :4] = np.eye(4)
        scale = DEFECT_SCALE[None, :, None]
        left = (-eye[None] - 0.5 * h * dF[:-1]) / scale  # d defect_j / d X_j
        right = (eye[None] - 0.5 * h * dF[1:]) / scale  # d defect_j / d X_{j+1}
        for j in range(n):
            rows = slice(4 * j, 4 * j + 4)
            J[rows, 1 + 5 * j : 6 + 5 * j] = left[j]
            J[rows, 6 + 5 * j : 11 + 5 * j] = right[j]
        J[: 4 * n, 0] = (-0.5 / n * (F[1:] + F[:-1]) / DEFECT_SCALE).ravel()
        for k, sc in enumerate((1.0, 1.0, 0.01, 0.1)):
            J[4 * n + k, 1 + k] = 1.0 / sc
        J[4 * n + 4, 1 + 5 * n] = J[4 * n + 5, 2 + 5 * n] = 1.0
        return J

    def _end_terms(self, X):
        lo, hi = self.end_gap
        u, ud = X[-1, 2], X[-1, 3]
        return np.array(
            [-(self.half + lo) - u, u + self.half + hi, END_RATE[1] - ud, ud - END_RATE[0]]
        ) / (0.01, 0.01, 0.1, 0.1)

    def _ineq(self, z):
        _, X = self._unpack(z)
        _, n = self._node_terms(X)
        return np.concatenate([(n - self.n_min) / 0.1, self._end_terms(X)])

    def _ineq_jac(self, z):
        _, X = self._unpack(z)
        _, _, _, dn = self._node_jac(X)
        J = np.zeros((NODES + 5, len(z)))
        for j in range(NODES + 1):
            J[j, 1 + 5 * j : 6 + 5 * j] = dn[j] / 0.1
        iu, iud = 1 + 5 * NODES + 2, 1 + 5 * NODES + 3
        J[NODES + 1, iu], J[NODES + 2, iu] = -100.0, 100.0
        J[NODES + 3, iud], J[NODES + 4, iud] = -10.0, 10.0
        return J

    def _cost(self, z):
        T, X = self._unpack(z)
        tau, ud = X[:, 4], X[:, 3]
        h = T / NODES
        return (
            W_TORQUE * h * tau @ tau + W_ROLL * h * ud @ ud + W_SMOOTH * np.sum(np.diff(tau) ** 2)
        )

    def _cost_grad(self, z):
        T, X = self._unpack(z)
        tau, ud = X[:, 4], X[:, 3]
        h = T / NODES
        g = np.zeros_like(X)
        g[:, 4] = 2 * W_TORQUE * h * tau
        dt = np.diff(tau)
        g[1:, 4] += 2 * W_SMOOTH * dt
        g[:-1, 4] -= 2 * W_SMOOTH * dt
        g[:, 3] = 2 * W_ROLL * h * ud
        return np.concatenate([[(W_TORQUE * tau @ tau + W_ROLL * ud @ ud) / NODES], g.ravel()])

    def _initial(self, T):
        """A cosine half turn with the ball moving evenly from the start to the end point."""
        t = np.linspace(0.0, T, NODES + 1)
        c, sn = np.cos(math.pi * t / T), np.sin(math.pi * t / T)
        u_end = -(self.half + sum(self.end_gap) / 2)
        span = u_end - self.start_gap
        th, thd = 0.5 * math.pi * (1 - c), 0.5 * math.pi**2 / T * sn
        u, ud = self.start_gap + 0.5 * span * (1 - c), 0.5 * span * math.pi / T * sn
        X = np.stack([th, thd, u, ud, np.zeros_like(t)], 1)
        return np.concatenate([[T], X.ravel()])

    def _solve(self, max_duration: float, initial: TurnPlan | None) -> np.ndarray:
        tm = self.torque_max
        node = [(-1.0, 4.0), (-20.0, 20.0), (-0.12, 0.03), (-1.0, 1.0), (-tm, tm)]
        bounds = [(0.35, max_duration)] + node * (NODES + 1)
        key = repr((dataclasses.astuple(self.params), self.start_gap, self.end_gap,
                    self.n_min, tm, max_duration, NODES))  # fmt: skip
        path = cache_dir() / f"revolve_plan_{hashlib.sha256(key.encode()).hexdigest()[:16]}.npy"
        cached = self._load(path, bounds)
        if cached is not None:
            return cached
        if initial is None:
            z0 = self._initial(max_duration)
        else:  # continuation from another parameter set's plan
            nodes = np.column_stack([initial.states, initial.torques]).ravel()
            z0 = np.concatenate([[min(initial.duration, max_duration)], nodes])
        # a failure depends on the start and the solver's settings as well as the problem
        start = hashlib.sha256(z0.tobytes() + SOLVER.encode()).hexdigest()[:8]
        failed = path.with_name(f"{path.stem}_{start}.infeasible")
        if failed.exists():  # an earlier solve of this very problem from here found no plan
            raise RuntimeError(f"revolve plan: no plan from this start ({failed})")
        res = minimize(
            self._cost,
            z0,
            jac=self._cost_grad,
            method="SLSQP",
            bounds=bounds,
            constraints=[
                {"type": "eq", "fun": self._eq, "jac": self._eq_jac},
                {"type": "ineq", "fun": self._ineq, "jac": self._ineq_jac},
            ],
            options=SOLVER_OPTIONS,
        )
        if np.abs(self._eq(res.x)).max() > 1e-6 or self._ineq(res.x).min() < -1e-6:
            with contextlib.suppress(OSError):  # the next start skips this attempt
                failed.write_text(f"{res.message}\n")
            raise RuntimeError(f"revolve plan: the collocation did not converge ({res.message})")
        try:  # a cache that cannot be written only costs the next start its solve
            tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp.npy")
            np.save(tmp, res.x)
            os.replace(tmp, path)
        except OSError:
            pass
        return res.x

    def _load(self, path, bounds) -> np.ndarray | None:
        """A solution cached by an earlier solve, if it still meets every constraint.

        Checked rather than trusted: a file from older code, or a damaged one, that
        breaks a constraint of the problem as it is now is solved again.
        """
        try:
            z = np.load(path)
        except (OSError, ValueError):
            return None
        low, high = np.array(bounds).T
        if z.shape != low.shape or not np.all(np.isfinite(z)):
            return None
        if np.any(z < low - 1e-9) or np.any(z > high + 1e-9):
            return None
        if np.abs(self._eq(z)).max() > 1e-6 or self._ineq(z).min() < -1e-6:
            return None
        return z


class TurnTracker:
    """Time-varying LQR along a :class:`TurnPlan` at the loop rate (gains per tick)."""

    def __init__(
        self,
        plan: TurnPlan,
        q_max: tuple[float, float, float, float] = (0.1, 0.2, 0.003, 0.003),
        r_max: float = 0.3,
    ) -> None:
        self.plan: TurnPlan | None = plan
        self.duration = plan.duration
        n = math.ceil(plan.duration / LOOP_DT)
        self.times = np.arange(n + 1) * LOOP_DT
        cols = np.column_stack([plan.states, plan.torques])
        self.ref = np.column_stack([np.interp(self.times, plan.times, c) for c in cols.T])
        Q = np.diag([1 / m**2 for m in q_max])
        R = np.array([[1 / r_max**2]])
        Ad, Bd = self._models(plan)
        P = solve_discrete_are(Ad[-1], Bd[-1], Q, R)
        self.gains = np.zeros((n + 1, 4))
        for k in range(n, -1, -1):
            a, b = Ad[k], Bd[k]
            K = np.linalg.solve(R + b.T @ P @ b, b.T @ P @ a)
            self.gains[k] = K[0]
            P = Q + a.T @ P @ (a - b @ K)
            P = 0.5 * (P + P.T)

    def _models(self, plan: TurnPlan, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """Zero-order-hold ``(Ad, Bd)`` at every tick of the reference, all at once: central
        differences of the plan's vectorized model, one stacked matrix exponential."""

        def rates(X: np.ndarray) -> np.ndarray:
            th, thd, u, ud, tau = X.T
            a, b, _ = plan._f(th, thd, u, ud, tau)
            return np.stack([thd, a, ud, b], 1)

        cols = []
        for c in range(5):
            step = np.zeros(5)
            step[c] = eps
            cols.append((rates(self.ref + step) - rates(self.ref - step)) / (2 * eps))
        big = np.zeros((len(self.ref), 5, 5))
        big[:, :4, :] = np.stack(cols, 2) * LOOP_DT
        e = expm(big)
        return e[:, :4, :4], e[:, :4, 4:]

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
        k = min(max(round(t / LOOP_DT), 0), len(self.times) - 1)
        return self.ref[k, :4], float(self.ref[k, 4]), self.gains[k]


#: The ball frictions the revolve has a plan for, as multiples of the model's b2: the
#: turn tolerates about 12 % of error in b2/m2, and the approach fits it within 1-3 %
#: (:mod:`server.control.friction_fit`). With the default set, 1.2 has no plan.
FRICTION_SCALES = (0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15)


def _solve_tracker(params: Params, initial: TurnPlan | None) -> TurnTracker:
    """A plan from ``initial`` (or the cosine guess), then with the lower normal-force floor.

    A set with more ball friction than the default has no 0.7 s turn with 0.12 N; when
    ``initial`` already needed the lower floor, the solve starts there.
    """
    if initial is None or initial.n_min > FALLBACK_N_MIN:
        try:
            return TurnTracker(TurnPlan(params, initial=initial))
        except RuntimeError:
            pass
    return TurnTracker(TurnPlan(params, n_min=FALLBACK_N_MIN, initial=initial))


@functools.lru_cache(maxsize=16)
def tracker_for(params: Params) -> TurnTracker:
    """The plan and its tracker for one parameter set, computed once and kept.

    If the solver fails from the cosine guess, it starts again from the default
    parameters' plan, then with the normal force's floor lowered to
    :data:`FALLBACK_N_MIN`.
    """
    try:
        return TurnTracker(TurnPlan(params))
    except RuntimeError:
        default = Params.thesis()
        if params == default:
            raise
    return _solve_tracker(params, tracker_for(Params.thesis()).plan)


class TrackerFamily:
    """Trackers of one parameter set's turn over :data:`FRICTION_SCALES` of its b2.

    Planning takes 2-60 s per set and building the trackers 0.1 s, far longer than a
    5 ms tick: build the family when a preset with the revolve is loaded
    (``server.lab.warm_revolve`` does, through :func:`family_for`); :meth:`at` then
    blends two neighbours in about 0.1 ms. It pickles (without the plans), so the web
    side builds it and the loop process :func:`adopt` s it.
    """

    def __init__(self, params: Params) -> None:
        self.params = params
        nominal = tracker_for(params)
        self.trackers = {1.0: nominal}
        for side in (sorted(f for f in FRICTION_SCALES if f > 1), sorted(
            (f for f in FRICTION_SCALES if f < 1), reverse=True)):  # fmt: skip
            previous = nominal.plan  # each solve starts from its neighbour
            for f in side:
                tracker = self._solve_member(params.replace(b2=params.b2 * f), previous, nominal)
                if tracker is None:  # more friction (or less) than this has no plan either
                    break
                self.trackers[f] = tracker
                previous = tracker.plan
        self.scales = sorted(self.trackers)
        #: how far the planned ball path moves per unit of friction scale, m (the largest
        #: change of ``u`` between the end members): how much a fit beyond them matters
        lo, hi = self.trackers[self.scales[0]], self.trackers[self.scales[-1]]
        n = min(len(lo.ref), len(hi.ref))
        span = self.scales[-1] - self.scales[0]
        self.sensitivity = (
            float(np.abs(lo.ref[:n, 2] - hi.ref[:n, 2]).max() / span) if span else 0.0
        )

    @staticmethod
    def _solve_member(
        params: Params, neighbour: TurnPlan, nominal: TurnTracker
    ) -> TurnTracker | None:
        """A member's tracker from its neighbour's plan, else from the nominal plan (SLSQP
        can stall from one start and converge from the other); None if neither."""
        for start in dict.fromkeys((neighbour, nominal.plan)):
            try:
                return _solve_tracker(params, start)
            except RuntimeError:
                continue
        return None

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


#: The families of this process, newest last (a few parameter sets at most).
_families: dict[Params, TrackerFamily] = {}
KEEP_FAMILIES = 4


_planning = threading.Lock()


def family_for(params: Params) -> TrackerFamily:
    """The :class:`TrackerFamily` of one parameter set, computed once and kept (one
    build at a time: two preset activations at once do not plan twice)."""
    with _planning:
        family = _families.get(params)
        if family is None:
            family = TrackerFamily(params)
            adopt(family)
        return family


def adopt(family: TrackerFamily) -> None:
    """Keep ``family`` (built here or in another process) for :func:`family_for`."""
    _families.pop(family.params, None)
    _families[family.params] = family
    while len(_families) > KEEP_FAMILIES:
        del _families[next(iter(_families))]
