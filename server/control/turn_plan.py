"""The revolve's half turn planned on the nonlinear model with the ball friction.

The turn is one optimal-control problem solved by direct collocation (trapezoidal) with
IPOPT through CasADi, which ships the solver and its sparse linear algebra (MUMPS) in its
wheel for x86_64 and aarch64. The decision variables are the three phase durations and,
at each node, the beam angle and rate, the ball's arc coordinate ``u`` and its rate
(``u`` from the top face's right corner, positive onto the top face, negative round the
right end and on along the bottom face) and the motor torque.

Why phases: the ball crosses two edges (top face -> right end -> bottom face) where the
surface's curvature, and so the dynamics, jump. Choosing the segment by ``u`` at each node
makes the problem non-smooth: SLSQP converged or not by floating-point luck (a different
BLAS thread count was enough), IPOPT cycled. With the segment order fixed, each phase has
smooth dynamics of its own (:mod:`sim.model`'s, with the tuned ``b2``), its own free
duration, and the edges are where the phases meet (``u = 0`` and ``u = -pi R``).

Constraints: the ball starts at rest ``start_gap`` from the corner on a level, still
beam; the beam ends at rest at pi with the ball past the bottom face's corner, at rest
or rolling inwards; the normal force stays above the floor at every node; the torque
within ``torque_max``. Cost: the torque's energy and smoothness plus the ball's relative
rolling speed (the friction).

The solve is a homotopy on the normal force's floor (:data:`FLOORS`): from no floor,
where the cosine guess converges, up to the problem's ``n_min``, each step starting from
the last one's plan; the plan is the highest floor reached, at least
:data:`FALLBACK_N_MIN`. It is deterministic: the same plan to 1e-9 with one or two BLAS
threads and another OpenBLAS kernel (tests/test_turn_plan.py).

This module is pure: the problem, the solver and the constraint check. Keeping plans on
disk and shipping the default ones is :mod:`server.plans`'s job.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
from typing import Any

import numpy as np

from sim import Params
from sim.model import Dynamics, SegmentConstants, end_accel, end_normal, flat_accel, flat_normal

#: The version of the problem's formulation: part of every plan's key, so a plan of an
#: older formulation is never taken for this one. Bump it when the problem changes.
FORMULATION = 2
#: The phases in order: (segment of :class:`sim.geometry.Stadium`, collocation intervals).
PHASES = ((0, 12), (3, 20), (2, 14))
#: The guess's share of the turn per phase (the nominal optimum's, rounded).
GUESS_SHARE = (0.19, 0.49, 0.32)
#: Scales of the dynamics defects (theta, theta_dot, u, u_dot) so the rows are O(1).
DEFECT_SCALE = np.array([1.0, 10.0, 0.01, 0.1])
#: Cost weights: torque energy, the ball's relative rolling (the friction), smoothness.
W_TORQUE, W_ROLL, W_SMOOTH = 10.0, 100.0, 10.0
#: The ball's arc rate at the end of the turn, m/s (negative: rolling inwards).
END_RATE = (-0.05, 0.02)
#: The lowest normal-force floor a plan may settle for, N (m2 g = 0.32 N).
FALLBACK_N_MIN = 0.06
#: The homotopy's floors, N, up to the problem's ``n_min`` (those above it are skipped).
FLOORS = (0.0, 0.06, 0.09, 0.12)
#: Where the turn starts the ball: on the top face this far from its right corner, m.
START_GAP = 0.006
#: IPOPT's options: a tight tolerance, so the plan does not depend on rounding.
IPOPT_OPTIONS = {"ipopt.tol": 1e-10, "ipopt.max_iter": 1000, "ipopt.print_level": 0,
                 "ipopt.sb": "yes", "print_time": 0}  # fmt: skip
#: A plan meets its constraints when no residual exceeds this (scaled units).
TOLERANCE = 1e-6

_N_NODES = sum(n for _, n in PHASES) + 1
_SEGMENT_FIELDS = SegmentConstants._fields


class PlanNotFound(ValueError):
    """No turn meets the constraints for these parameters; the message says which and why."""


def _check(name: str, value: float, low: float, high: float) -> None:
    if not (math.isfinite(value) and low <= value <= high):
        raise ValueError(f"{name}: must be within [{low:g}, {high:g}], got {value!r}")


@dataclasses.dataclass(frozen=True)
class TurnProblem:
    """What a turn must do: the model's parameters and the turn's limits (SI units).

    ``start_gap``: the ball's start on the top face, m from the corner; ``end_gap``: the
    range of its end on the bottom face, m past the corner; ``n_min``: the normal force's
    floor, N; ``torque_max``: N m; ``max_duration``: the longest turn, s (the optimum
    takes all of it: a slower turn needs less torque).
    """

    params: Params
    start_gap: float = START_GAP
    end_gap: tuple[float, float] = (0.010, 0.030)
    n_min: float = 0.12
    torque_max: float = 0.5
    max_duration: float = 0.7

    def __post_init__(self) -> None:
        _check("start_gap", self.start_gap, 0.0, 0.02)
        _check("end_gap[0]", self.end_gap[0], 0.0, 0.05)
        _check("end_gap[1]", self.end_gap[1], self.end_gap[0], 0.05)
        _check("n_min", self.n_min, FALLBACK_N_MIN, 0.3)
        _check("torque_max", self.torque_max, 0.05, self.params.torque_limit)
        _check("max_duration", self.max_duration, 0.4, 2.0)

    @property
    def key(self) -> str:
        """A digest of everything the plan depends on (the formulation included)."""
        fields = dataclasses.asdict(self)
        fields["params"] = dataclasses.asdict(self.params)
        text = json.dumps([FORMULATION, PHASES, W_TORQUE, W_ROLL, W_SMOOTH, fields], default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def _vector(self, floor: float) -> np.ndarray:
        """The NLP's parameter vector: each phase's segment constants, then the limits."""
        dyn = Dynamics(self.params)
        consts = [getattr(dyn.constants(seg), f) for seg, _ in PHASES for f in _SEGMENT_FIELDS]
        lo, hi = self.end_gap
        half = math.pi * self.params.R
        return np.array([*consts, dyn.path.perimeter, half, floor, self.start_gap, lo, hi])

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the decision vector: each node's ``u`` on its phase's segment."""
        half, tm = math.pi * self.params.R, self.torque_max
        lo = np.tile([-1.0, -20.0, -0.12, -1.0, -tm], (_N_NODES, 1))
        hi = np.tile([4.0, 20.0, 0.03, 1.0, tm], (_N_NODES, 1))
        n1 = PHASES[0][1]
        n2 = n1 + PHASES[1][1]
        lo[: n1 + 1, 2] = 0.0
        hi[n1 : n2 + 1, 2], lo[n1 : n2 + 1, 2] = 0.0, -half
        hi[n2:, 2] = -half
        d = self.max_duration
        return np.r_[[0.02, 0.05, 0.05], lo.ravel()], np.r_[[0.5 * d, 0.8 * d, 0.8 * d], hi.ravel()]

    def guess(self) -> np.ndarray:
        """A cosine half turn, the ball moving evenly through each phase's share of it."""
        T = self.max_duration
        shares = np.array(GUESS_SHARE) * T
        t = np.concatenate([[0.0], np.cumsum(np.repeat(shares / [n for _, n in PHASES],
                                                       [n for _, n in PHASES]))])  # fmt: skip
        half = math.pi * self.params.R
        u_end = -(half + sum(self.end_gap) / 2)
        u = np.interp(t, np.r_[0.0, np.cumsum(shares)], [self.start_gap, 0.0, -half, u_end])
        c, sn = np.cos(math.pi * t / T), np.sin(math.pi * t / T)
        X = np.stack([0.5 * math.pi * (1 - c), 0.5 * math.pi**2 / T * sn, u,
                      np.gradient(u, t), np.zeros_like(t)], 1)  # fmt: skip
        return np.r_[shares, X.ravel()]


@functools.cache
def _nlp() -> dict[str, Any]:
    """The collocation NLP with every number of the model as a parameter, built once per
    process and shared by all parameter sets: its expressions, and the constraints as a
    CasADi function of ``(z, p)`` (checking a stored plan needs no solver)."""
    import casadi as ca

    n_seg = len(_SEGMENT_FIELDS)
    p = ca.SX.sym("p", n_seg * len(PHASES) + 6)
    perimeter, half, floor, start_gap, end_lo, end_hi = (p[n_seg * len(PHASES) + i]
                                                         for i in range(6))  # fmt: skip
    x = ca.SX.sym("x", 5)
    th, thd, u, ud, tau = (x[i] for i in range(5))
    z = ca.SX.sym("z", 3 + 5 * _N_NODES)
    X = ca.reshape(z[3:], 5, _N_NODES)  # column j: node j
    eqs, ins, cost, first = [], [], 0, 0
    total = ca.sum1(z[:3])
    h_mean = total / (_N_NODES - 1)
    for i, (seg, n) in enumerate(PHASES):
        k = SegmentConstants(*(p[n_seg * i + j] for j in range(n_seg)))
        make_acc, make_n = (end_accel, end_normal) if seg == 3 else (flat_accel, flat_normal)
        acc = make_acc(k, ca.cos, ca.sin)
        s = u if seg == 0 else perimeter + u
        a, b = acc(th, thd, s, ud, tau)
        normal = make_n(acc, k, ca.cos, ca.sin)(th, thd, s, ud, tau)
        f = ca.Function(f"f{seg}", [x, p], [ca.vertcat(thd, a, ud, b), normal]).map(n + 1)
        Xp = X[:, first : first + n + 1]
        F, N = f(Xp, p)
        h = z[i] / n
        D = (Xp[:4, 1:] - Xp[:4, :-1] - 0.5 * h * (F[:, 1:] + F[:, :-1])) / ca.DM(DEFECT_SCALE)
        eqs.append(ca.vec(D))
        ins.append(ca.vec(N.T - floor) / 0.1)
        w = ca.DM(np.r_[0.5, np.ones(n - 1), 0.5])  # the trapezoid's weights
        cost += W_TORQUE * h * ca.dot(w, (Xp[4, :] ** 2).T)
        cost += W_ROLL * h * ca.dot(w, (Xp[3, :] ** 2).T)
        cost += W_SMOOTH * h_mean / h * ca.sumsqr(ca.diff(Xp[4, :].T))
        first += n
    eqs += [(X[:4, 0] - ca.vertcat(0, 0, start_gap, 0)) / ca.DM([1.0, 1.0, 0.01, 0.1]),
            X[0, -1] - math.pi, X[1, -1]]  # fmt: skip
    uN, udN = X[2, -1], X[3, -1]
    ins += [(-(half + end_lo) - uN) / 0.01, (uN + half + end_hi) / 0.01,
            (END_RATE[1] - udN) / 0.1, (udN - END_RATE[0]) / 0.1]  # fmt: skip
    eq, ineq = ca.vertcat(*eqs), ca.vertcat(*ins)
    n_eq, n_in = eq.shape[0], ineq.shape[0]
    g = ca.vertcat(eq, ineq, total)  # the last row: the turn's length, bounded per problem
    return {"problem": {"x": z, "p": p, "f": cost, "g": g}, "g": ca.Function("g", [z, p], [g]),
            "n_eq": n_eq, "n_in": n_in}  # fmt: skip


@functools.cache
def _solver() -> Any:
    """IPOPT on the NLP of :func:`_nlp` (built once per process, 0.2 s)."""
    import casadi as ca

    return ca.nlpsol("turn", "ipopt", _nlp()["problem"], IPOPT_OPTIONS)


def _g_bounds(problem: TurnProblem) -> tuple[np.ndarray, np.ndarray]:
    nlp = _nlp()
    n_eq, n_in = nlp["n_eq"], nlp["n_in"]
    lbg = np.r_[np.zeros(n_eq + n_in), 0.35]
    ubg = np.r_[np.zeros(n_eq), np.full(n_in, np.inf), problem.max_duration]
    return lbg, ubg


def violation(problem: TurnProblem, z: np.ndarray, floor: float) -> float:
    """The largest breach of any constraint or bound by the decision vector ``z`` (scaled
    units; at most :data:`TOLERANCE` for a plan), with the normal force's ``floor``."""
    low, high = problem._bounds()
    if z.shape != low.shape or not np.all(np.isfinite(z)):
        return math.inf
    g = np.asarray(_nlp()["g"](z, problem._vector(floor))).ravel()
    lbg, ubg = _g_bounds(problem)
    return float(max(np.max(low - z), np.max(z - high), np.max(lbg - g), np.max(g - ubg), 0.0))


class TurnPlan:
    """A planned half turn: node times, states ``(theta, theta_dot, u, u_dot)``, torques.

    Built by :func:`solve_turn` or from stored arrays by :meth:`from_stored` (which checks
    every constraint first). ``n_min`` is the floor the plan holds (at least
    :data:`FALLBACK_N_MIN`); ``iterations`` and ``seconds`` say what its solve cost.
    """

    def __init__(self, problem: TurnProblem, z: np.ndarray, n_min: float, iterations: int = 0,
                 seconds: float = 0.0) -> None:  # fmt: skip
        self.problem, self.z, self.n_min = problem, z, n_min
        self.iterations, self.seconds = iterations, seconds
        self.params = p = problem.params
        self.dyn = dyn = Dynamics(p)
        self.path = dyn.path
        self.half = math.pi * p.R
        self.start_gap, self.end_gap = problem.start_gap, problem.end_gap
        self.torque_max = problem.torque_max
        X = z[3:].reshape(_N_NODES, 5)
        steps = np.repeat(z[:3] / [n for _, n in PHASES], [n for _, n in PHASES])
        self.times = np.r_[0.0, np.cumsum(steps)]
        self.duration = float(self.times[-1])
        self.states, self.torques = X[:, :4], X[:, 4]
        self.normal = self._f(*X.T)[2]

    @classmethod
    def from_stored(cls, problem: TurnProblem, z: np.ndarray, n_min: float) -> TurnPlan | None:
        """A plan from stored arrays if they meet every constraint of ``problem`` as the
        code states it now (checked, not trusted: a file from older code, or a damaged
        one, is None)."""
        z = np.asarray(z, dtype=float)
        if not (FALLBACK_N_MIN - 1e-12 <= n_min <= problem.n_min + 1e-12):
            return None
        if violation(problem, z, n_min) > TOLERANCE:
            return None
        return cls(problem, z, n_min)

    def _f(self, th, thd, u, ud, tau):
        """``(theta_ddot, u_ddot, N)`` arrays, each point on the segment its ``u`` is on
        (the tracker linearizes along the plan with it)."""
        fns = {}
        for seg in (0, 3, 2):
            k = self.dyn.constants(seg)
            acc = (flat_accel if seg != 3 else end_accel)(k, np.cos, np.sin)
            fns[seg] = (acc, (flat_normal if seg != 3 else end_normal)(acc, k, np.cos, np.sin))
        s = np.where(u >= 0, u, self.path.perimeter + u)
        masks = ((0, u >= 0), (3, (u < 0) & (u >= -self.half)), (2, u < -self.half))
        out = [np.zeros(np.shape(u)) for _ in range(3)]
        for seg, m in masks:
            acc, nrm = fns[seg]
            a, b = acc(th, thd, s, ud, tau)
            n = nrm(th, thd, s, ud, tau)
            out = [np.where(m, v, o) for v, o in zip((a, b, n), out, strict=True)]
        return out


def solve_turn(problem: TurnProblem) -> TurnPlan:
    """Solve ``problem`` from the cosine guess through the floors of :data:`FLOORS`.

    Raises :class:`PlanNotFound` naming the parameters when not even the fallback floor
    can be held.
    """
    solver = _solver()
    lbx, ubx = problem._bounds()
    lbg, ubg = _g_bounds(problem)
    z, best, iterations, started = problem.guess(), None, 0, time.perf_counter()
    for floor in (f for f in FLOORS if f <= problem.n_min + 1e-12):
        result = solver(x0=z, p=problem._vector(floor), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        iterations += stats["iter_count"]
        candidate = np.asarray(result["x"]).ravel()
        if not stats["success"] or violation(problem, candidate, floor) > TOLERANCE:
            break
        z = candidate
        if floor >= FALLBACK_N_MIN - 1e-12:
            best = (z, floor)
    seconds = time.perf_counter() - started
    if best is None:
        p = problem.params
        raise PlanNotFound(
            f"revolve: no half turn for b2={p.b2:.4g}, m2={p.m2:.4g} kg, I1={p.I1:.4g}, "
            f"d1={p.d1:.4g} m, r1={p.r1:.4g} m within {problem.max_duration:g} s and "
            f"{problem.torque_max:g} N m keeps the ball on the beam with "
            f"{FALLBACK_N_MIN:g} N of normal force"
        )
    return TurnPlan(problem, best[0], best[1], iterations, seconds)
