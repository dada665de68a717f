"""Open-loop hybrid simulation on a fixed time grid."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.params import Params
from sim.plant import Plant
from sim.state import Event, State

TorqueInput = float | Callable[[float, State], float] | Sequence[float] | np.ndarray

#: Array fields of a :class:`Trajectory`, one value per sample.
FIELDS = (
    "t", "theta", "theta_dot", "d", "d_dot", "alpha", "alpha_dot",
    "ball_x", "ball_y", "ball_vx", "ball_vy", "normal_force", "tau", "energy",
)  # fmt: skip


@dataclass
class Trajectory:
    """Samples of a simulation: numpy arrays (NaN where a coordinate does not apply),
    the contact label per sample and the hybrid events with their times."""

    t: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    d: np.ndarray
    d_dot: np.ndarray
    alpha: np.ndarray
    alpha_dot: np.ndarray
    ball_x: np.ndarray
    ball_y: np.ndarray
    ball_vx: np.ndarray
    ball_vy: np.ndarray
    normal_force: np.ndarray
    tau: np.ndarray
    energy: np.ndarray
    contact: list[str] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t)

    def first_event(self, kind: str) -> Event | None:
        return next((e for e in self.events if e.kind == kind), None)


def simulate(
    x0: State | Mapping[str, Any],
    torque: TorqueInput,
    duration: float,
    params: Params | None = None,
    dt: float = 1e-3,
    model: str = "exact",
) -> Trajectory:
    """Simulate from ``x0`` for ``duration`` s; the torque is held over each ``dt``.

    ``torque`` is a number, a callable ``(t, state) -> tau`` or an array with one value
    per step (``round(duration/dt)`` values, or one more).
    """
    if not (duration >= 0 and math.isfinite(duration)):
        raise ValueError(f"duration: must be a non-negative number of seconds, got {duration!r}")
    n = round(duration / dt)
    plant = Plant(params, model=model, x0=x0, max_step=dt)
    if callable(torque):
        law = torque
    elif np.ndim(torque) == 0:
        value = float(torque)

        def law(t: float, st: State) -> float:
            return value
    else:
        values = np.asarray(torque, dtype=float)
        if len(values) not in (n, n + 1):
            raise ValueError(
                f"torque: expected {n} or {n + 1} values on the grid, got {len(values)}"
            )

        def law(t: float, st: State) -> float:
            return float(values[min(round(t / dt), len(values) - 1)])

    out = {name: np.full(n + 1, np.nan) for name in FIELDS}
    contact: list[str] = []
    for k in range(n + 1):
        t = k * dt
        st = plant.state
        tau = float(law(t, st))
        plant.tau = tau
        row = out
        row["t"][k] = t
        row["theta"][k], row["theta_dot"][k] = st.theta, st.theta_dot
        row["d"][k], row["d_dot"][k] = st.d, st.d_dot
        row["alpha"][k], row["alpha_dot"][k] = st.alpha, st.alpha_dot
        row["ball_x"][k], row["ball_y"][k] = st.x, st.y
        row["ball_vx"][k], row["ball_vy"][k] = st.x_dot, st.y_dot
        row["normal_force"][k] = plant.normal_force()
        row["tau"][k] = tau
        row["energy"][k] = plant.energy()
        contact.append(st.contact)
        if k < n:
            plant.step(tau, dt)
    return Trajectory(**out, contact=contact, events=list(plant.events))
