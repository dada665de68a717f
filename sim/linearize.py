"""Linearization of the contact dynamics about the thesis's equilibria."""

from __future__ import annotations

import math

import numpy as np

from sim.model import Dynamics
from sim.params import Params

MODES = {
    # mode: (segment, equilibrium (theta, q), state labels)
    "balancing": (0, (0.0, 0.0), ("theta", "theta_dot", "d", "d_dot")),
    "revolving": (3, (0.5 * math.pi, 0.0), ("theta", "theta_dot", "alpha", "alpha_dot")),
}


def linearize(
    mode: str, params: Params | None = None, model: str = "exact"
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of ``x' = A x + B tau`` about the mode's equilibrium.

    ``"balancing"``: x = (theta, theta_dot, d, d_dot) about 0 on the top face;
    ``"revolving"``: x = (theta, theta_dot, alpha, alpha_dot) about (pi/2, 0, 0, 0) on
    the right end. Central differences of the nonlinear model (step 1e-6).
    """
    if mode not in MODES:
        raise ValueError(f"mode: must be one of {', '.join(MODES)}, got {mode!r}")
    dyn = Dynamics(params or Params.thesis(), model)
    seg, (th0, q0), _ = MODES[mode]

    def f(x: np.ndarray, tau: float) -> np.ndarray:
        s, sd = dyn.path.from_thesis(seg, x[2], x[3])
        thdd, sdd = dyn.accel(seg, x[0], x[1], s, sd, tau)
        # q'' from s'': both maps are linear with slope ds/dq
        slope = dyn.path.from_thesis(seg, 1.0, 1.0)[1]
        return np.array([x[1], thdd, x[3], sdd / slope])

    x0 = np.array([th0, 0.0, q0, 0.0])
    eps = 1e-6
    A = np.column_stack(
        [(f(x0 + eps * e, 0.0) - f(x0 - eps * e, 0.0)) / (2 * eps) for e in np.eye(4)]
    )
    B = (f(x0, eps) - f(x0, -eps)) / (2 * eps)
    return A, B.reshape(4, 1)


def state_labels(mode: str) -> tuple[str, ...]:
    return MODES[mode][2]
