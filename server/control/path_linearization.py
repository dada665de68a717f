"""The contact dynamics linearized about any point of any segment of the ball's path.

:func:`linearize_at` gives ``(A, B)`` in the path coordinates ``(theta, theta_dot, s,
s_dot)`` of :mod:`sim.geometry` (``sim.linearize`` covers only its two named equilibria);
:func:`equilibrium_torque` the torque that holds a ball at rest there.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sim.model import Dynamics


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
