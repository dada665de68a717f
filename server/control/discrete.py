"""Sampled-data building blocks, written once: zero-order hold, Van Loan noise, discrete LQR.

Every controller and estimator that runs on the loop's clock discretizes its linear
model here, so each uses the same exact formulas (matrix exponentials of the augmented
systems) and the same Riccati solver (``scipy.linalg``).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from server.control.pid import check_dt


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold ``(Phi, Gamma)`` of ``x' = A x + B u`` over ``dt`` s.

    ``A`` (``(..., n, n)``) and ``B`` (``(..., n, m)``) may be stacks of models (one
    matrix exponential for all: a trajectory's models at every tick).
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    n, m = A.shape[-1], B.shape[-1]
    M = np.zeros((*A.shape[:-2], n + m, n + m))
    M[..., :n, :n], M[..., :n, n:] = A, B
    E = expm(M * check_dt(dt))
    return E[..., :n, :n], E[..., :n, n:]


def process_noise(A: np.ndarray, Q: np.ndarray, dt: float) -> np.ndarray:
    """Covariance gathered over ``dt`` s by white noise of density ``Q`` through
    ``x' = A x + w`` (Van Loan), symmetrized."""
    n = A.shape[0]
    V = np.zeros((2 * n, 2 * n))
    V[:n, :n], V[:n, n:], V[n:, n:] = -A, Q, A.T
    F = expm(V * check_dt(dt))
    Qd = F[n:, n:].T @ F[:n, n:]
    return 0.5 * (Qd + Qd.T)


def dlqr(
    Phi: np.ndarray, Gam: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(K, S)`` of the sampled system: ``u_k = -K x_k`` minimizes ``sum x'Qx + u'Ru``;
    ``S`` solves its discrete Riccati equation (the cost-to-go ``x'Sx``)."""
    S = solve_discrete_are(Phi, Gam, Q, R)
    K = np.linalg.solve(R + Gam.T @ S @ Gam, Gam.T @ S @ Phi)
    return K, S
