"""LQR with integral action on one output, from a linear model ``x' = A x + B u``.

:func:`lqr` solves the continuous or (with ``dt``) the zero-order-hold discretized
Riccati equation. :func:`design_tracking_lqr` adds the integral of the output error as a
state and returns an :class:`LQRController` that tracks a reference for that output with
the matching steady state as feed-forward. :func:`balancing_lqr` and
:func:`revolving_lqr` are the two set-ups of the lab (ball on the top face at
``theta = 0``; ball on the right end at ``theta = pi/2``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are

from server.control import designs
from server.control.discrete import dlqr, zoh
from server.control.pid import check_dt
from server.control.timing import LOOP_PERIOD


@dataclass(frozen=True)
class LQRResult:
    K: np.ndarray  # u = -K x
    poles: np.ndarray  # closed-loop eigenvalues (z-plane if discrete, s-plane otherwise)
    S: np.ndarray  # Riccati solution
    dt: float | None  # None: continuous time


def check_controllable(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> None:
    """Raise ValueError if ``(A, B)`` is not controllable (PBH test on each eigenvalue)."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        M = np.hstack([A - lam * np.eye(n), B])
        s = np.linalg.svd(M, compute_uv=False)
        if s[-1] < tol * max(s[0], 1.0):
            raise ValueError(
                f"(A, B): not controllable, the mode with eigenvalue {lam:.4g} cannot be moved "
                f"by the input (smallest singular value {s[-1]:.2e})"
            )


def lqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, dt: float | None = None
) -> LQRResult:
    """The optimal state feedback ``u = -K x`` for ``integral(x'Qx + u'Ru)``."""
    A, B = np.atleast_2d(np.asarray(A, float)), np.asarray(B, float)
    B = B.reshape(A.shape[0], -1)
    Q, R = np.atleast_2d(np.asarray(Q, float)), np.atleast_2d(np.asarray(R, float))
    n, m = B.shape
    if A.shape != (n, n) or Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(
            f"A, B, Q, R: shapes {A.shape}, {B.shape}, {Q.shape}, {R.shape} do not fit"
        )
    if np.any(np.linalg.eigvalsh(0.5 * (R + R.T)) <= 0):
        raise ValueError("R: must be positive definite")
    check_controllable(A, B)
    if dt is None:
        S = solve_continuous_are(A, B, Q, R)
        K = np.linalg.solve(R, B.T @ S)
        return LQRResult(K, np.linalg.eigvals(A - B @ K), S, None)
    Phi, Gam = zoh(A, B, dt)
    K, S = dlqr(Phi, Gam, Q, R)
    return LQRResult(K, np.linalg.eigvals(Phi - Gam @ K), S, float(dt))


class LQRController:
    """``u = u_ss(r) - K_x (x - x_ss(r)) - k_i z`` with ``z' = y - r``, clamped anti-windup.

    ``x`` is measured relative to the model's equilibrium ``x_eq`` (its input there is
    ``u_eq``); ``output`` is the index of the tracked state.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        K: np.ndarray,
        output: int,
        x_eq: np.ndarray,
        u_eq: float = 0.0,
        u_limit: float = math.inf,
        integral_limit: float = math.inf,
    ) -> None:
        n = A.shape[0]
        self.Kx, self.ki = K[0, :n], float(K[0, n])
        self.output, self.x_eq, self.u_eq = output, np.asarray(x_eq, float), float(u_eq)
        self.u_limit, self.integral_limit = float(u_limit), float(integral_limit)
        self.x_per_ref, self.u_per_ref = designs.cached(
            designs.key_of("steady_state", A, B, output), lambda: _steady_state(A, B, output)
        )
        self.reset()

    def reset(self) -> None:
        self.z = 0.0
        self.u = self.u_eq

    def update(self, x: np.ndarray, reference: float, dt: float) -> float:
        """The input for this tick; ``x`` is the full state (absolute, not deviations)."""
        dt = check_dt(dt)
        dx = np.asarray(x, float) - self.x_eq - self.x_per_ref * reference
        u_ff = self.u_eq + self.u_per_ref * reference
        unclamped = u_ff - self.Kx @ dx - self.ki * self.z
        u = min(max(unclamped, -self.u_limit), self.u_limit)
        err = float(x[self.output] - self.x_eq[self.output] - reference)
        # integrate unless the step would push a saturated output further out
        pushing = (u >= self.u_limit and -self.ki * err > 0) or (
            u <= -self.u_limit and -self.ki * err < 0
        )
        if not pushing:
            lim = self.integral_limit
            self.z = min(max(self.z + err * dt, -lim), lim)
        self.u = u
        return u


def _steady_state(A: np.ndarray, B: np.ndarray, output: int) -> tuple[np.ndarray, float]:
    """The state and input per unit output reference: ``A x + B u = 0``, ``x[output] = 1``."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, np.asarray(B).reshape(-1)
    M[n, output] = 1.0
    rhs = np.zeros(n + 1)
    rhs[n] = 1.0
    sol = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return sol[:n], float(sol[n])


def design_tracking_lqr(
    A: np.ndarray,
    B: np.ndarray,
    output: int,
    q: np.ndarray,
    q_integral: float,
    r: float,
    dt: float | None,
    x_eq: np.ndarray | None = None,
    u_eq: float = 0.0,
    u_limit: float = math.inf,
) -> tuple[LQRController, LQRResult]:
    """LQR on ``(x, z)`` with ``z' = x[output]``: weights ``diag(q, q_integral)`` and ``r``.

    ``q_integral = 0`` designs plain state feedback (no integral action): the integrator
    would be an unweighted, marginally stable mode the Riccati equation cannot place.
    """
    A, B = np.asarray(A, float), np.asarray(B, float).reshape(-1, 1)
    n = A.shape[0]
    q = np.asarray(q, float)

    def design() -> LQRResult:
        if q_integral == 0:
            res = lqr(A, B, np.diag(q), np.array([[r]]), dt)
            return LQRResult(np.hstack([res.K, [[0.0]]]), res.poles, res.S, res.dt)
        Aa = np.zeros((n + 1, n + 1))
        Aa[:n, :n], Aa[n, output] = A, 1.0
        Ba = np.vstack([B, [[0.0]]])
        return lqr(Aa, Ba, np.diag([*q, q_integral]), np.array([[r]]), dt)

    # made once per set of inputs (designs.py): a mode request takes it from memory
    res = designs.cached(designs.key_of("tracking_lqr", A, B, output, q, q_integral, r, dt), design)
    ctrl = LQRController(A, B, res.K, output, np.zeros(n) if x_eq is None else x_eq, u_eq, u_limit)
    return ctrl, res


def _bryson(maxima: tuple[float, ...]) -> np.ndarray:
    return np.array([1.0 / m**2 for m in maxima])


#: Bryson's-rule maxima for the balancing LQR: theta (rad), theta_dot (rad/s), d (m),
#: d_dot (m/s), integral of the d error (m s), torque (N m).
BALANCING_MAXIMA = (0.1, 2.0, 0.01, 0.1, 0.005, 0.1)
#: The same for the rounded end: theta - pi/2, theta_dot, alpha (rad), alpha_dot, the
#: integral of alpha (rad s), torque.
REVOLVING_MAXIMA = (0.1, 2.0, 0.05, 1.0, 0.05, 0.1)


def balancing_lqr(
    A: np.ndarray,
    B: np.ndarray,
    dt: float = LOOP_PERIOD,
    maxima: tuple[float, ...] = BALANCING_MAXIMA,
    u_limit: float = 1.0,
) -> tuple[LQRController, LQRResult]:
    """Ball on the top face about ``theta = 0``: track ``d`` (state index 2) with torque."""
    w = _bryson(maxima)
    return design_tracking_lqr(A, B, 2, w[:4], w[4], w[5], dt, u_limit=u_limit)


def revolving_lqr(
    A: np.ndarray,
    B: np.ndarray,
    dt: float = LOOP_PERIOD,
    maxima: tuple[float, ...] = REVOLVING_MAXIMA,
    u_limit: float = 1.0,
) -> tuple[LQRController, LQRResult]:
    """Ball on the right end about ``theta = pi/2``: track ``alpha`` (index 2) with torque.

    ``A``, ``B`` are ``sim.linearize("revolving")``; the controller takes the absolute state
    ``(theta, theta_dot, alpha, alpha_dot)`` and subtracts the equilibrium itself.
    """
    w = _bryson(maxima)
    x_eq = np.array([0.5 * math.pi, 0.0, 0.0, 0.0])
    return design_tracking_lqr(A, B, 2, w[:4], w[4], w[5], dt, x_eq=x_eq, u_limit=u_limit)
