"""Many rollouts at once, for Monte Carlo and planning.

:class:`BatchPlant` holds ``N`` plants, each with its own initial state and parameter
set, and steps them together. Elements in contact are advanced by one RK4 step per
call with the same equations as the scalar plant (:func:`sim.model.flat_accel`,
:func:`sim.model.end_accel`): by default in a loop compiled with numba from those
formulas (:mod:`sim.batch_kernel`, compiled on the first step), with ``kernel="numpy"``
on numpy arrays (no compilation; about half the speed at N = 1000). An element
whose step holds an event (the ball passes an edge, the normal force reaches zero), or
that is off the beam (flight, lost), is stepped by its own scalar :class:`sim.Plant`, so
the hybrid logic exists once. :func:`rollout` records a :class:`BatchTrajectory`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.model import SegmentConstants, end_accel, end_normal, flat_accel, flat_normal, rk4
from sim.params import Params
from sim.plant import Plant
from sim.state import State

if TYPE_CHECKING:  # numba is imported on the first compiled step, not with sim
    from sim.batch_kernel import ContactKernel

_FLAT = (0, 2)
#: how the contact step runs: compiled with numba (sim.batch_kernel) or on numpy arrays
KERNELS = ("numba", "numpy")


class BatchPlant:
    """``N`` ball-and-beam plants stepped together; ``step(tau, dt)`` takes ``N`` torques."""

    def __init__(
        self,
        x0s: Sequence[State | Mapping[str, Any]],
        params: Params | Sequence[Params] | None = None,
        model: str = "exact",
        max_step: float = 1e-3,
        kernel: str = "numba",
    ) -> None:
        if kernel not in KERNELS:
            raise ValueError(f"kernel: must be one of {', '.join(KERNELS)}, got {kernel!r}")
        n = len(x0s)
        if n == 0:
            raise ValueError("x0s: need at least one initial state")
        if params is None or isinstance(params, Params):
            plist = [params or Params.thesis()] * n
        else:
            plist = list(params)
            if len(plist) != n:
                raise ValueError(
                    f"params: expected {n} parameter sets (one per state), got {len(plist)}"
                )
        self.n = n
        self.max_step = max_step
        self.kernel = kernel
        self._compiled: ContactKernel | None = None
        self.plants = [Plant(p, model, x0, max_step) for p, x0 in zip(plist, x0s, strict=True)]
        self.t = 0.0
        # per element and segment: the constants of the equations of motion, (4, 14, N)
        table = np.array([[pl.dyn.constants(seg) for pl in self.plants] for seg in range(4)])
        self._table = table.transpose(0, 2, 1)
        self._limit = np.array([pl.params.torque_limit for pl in self.plants])
        self._unilateral = ~np.array([pl.params.bilateral for pl in self.plants])
        bounds = np.array([pl.path.bounds for pl in self.plants])  # (N, 5)
        self._lo, self._hi = bounds[:, :4].T.copy(), bounds[:, 1:].T.copy()  # (4, N)
        self.th = np.empty(n)
        self.thd = np.empty(n)
        self.s = np.zeros(n)
        self.sd = np.zeros(n)
        self.seg = np.zeros(n, dtype=int)
        self.in_contact = np.zeros(n, dtype=bool)
        self._version = 0  # counts changes of segment or contact (membership of the groups)
        for i in range(n):
            self._pull(i)
        self.tau = np.zeros(n)
        self._groups: dict[bool, tuple[int, tuple[Callable, Callable]]] = {}

    # -- scalar <-> arrays ----------------------------------------------------------------
    def _pull(self, i: int) -> None:
        """Copy element ``i``'s state from its scalar plant into the arrays."""
        pl = self.plants[i]
        self.th[i], self.thd[i] = pl.th, pl.thd
        contact = pl.contact == "contact"
        if contact != self.in_contact[i] or (contact and pl.seg != self.seg[i]):
            self._version += 1
        self.in_contact[i] = contact
        if contact:
            self.seg[i], self.s[i], self.sd[i] = pl.seg, pl.s, pl.sd

    def _push(self, i: int) -> None:
        """Give element ``i``'s scalar plant the state of the arrays."""
        pl = self.plants[i]
        pl.th, pl.thd = float(self.th[i]), float(self.thd[i])
        if self.in_contact[i]:
            pl.s, pl.sd = float(self.s[i]), float(self.sd[i])
        pl.t, pl.tau = self.t, float(self.tau[i])
        pl._state = None

    def plant(self, i: int) -> Plant:
        """Element ``i`` as a scalar :class:`Plant` (state, events, normal force)."""
        self._push(i)
        return self.plants[i]

    def states(self) -> list[State]:
        return [self.plant(i).state for i in range(self.n)]

    @property
    def contact(self) -> list[str]:
        return [self.plant(i).contact_label for i in range(self.n)]

    # -- stepping -------------------------------------------------------------------------
    def _group(self, idx: np.ndarray, flat: bool) -> tuple[Callable, Callable]:
        """accel and normal for the elements ``idx`` (all on faces or all on ends)."""
        segs = self.seg[idx]
        cols = self._table[segs, :, idx].T  # (14, len(idx))
        k = SegmentConstants(*cols)
        acc = (flat_accel if flat else end_accel)(k, np.cos, np.sin)
        normal = (flat_normal if flat else end_normal)(acc, k, np.cos, np.sin)
        return acc, normal

    def _cached_group(self, idx: np.ndarray, flat: bool) -> tuple[Callable, Callable]:
        """The group's functions, rebuilt only after some element changed segment."""
        cached = self._groups.get(flat)
        if cached is None or cached[0] != self._version:
            cached = self._groups[flat] = (self._version, self._group(idx, flat))
        return cached[1]

    def step(self, tau: float | np.ndarray, dt: float) -> None:
        """Advance every element by exactly ``dt`` with its torque (clipped to its limit)."""
        if not 0.0 < dt < np.inf:
            raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (self.n,):
            tau = np.broadcast_to(tau, (self.n,))
        if not np.isfinite(tau).all():
            raise ValueError("tau: torques must be finite numbers in N m")
        if dt <= self.max_step and self.kernel == "numba":
            self.tau, scalar = self._contact_kernel().step(
                self.th, self.thd, self.s, self.sd, tau, dt, self.seg, self.in_contact
            )
        else:
            self.tau = np.clip(tau, -self._limit, self._limit)
            scalar = ~self.in_contact
            if dt > self.max_step:
                scalar[:] = True
            else:
                on_face = self.in_contact & ((self.seg == 0) | (self.seg == 2))
                on_end = self.in_contact & ~on_face
                for mask, flat in ((on_face, True), (on_end, False)):
                    if mask.any():
                        scalar |= self._vector_step(np.flatnonzero(mask), flat, self.tau, dt)
        for i in np.flatnonzero(scalar):
            self._push(i)
            self.plants[i].step(float(self.tau[i]), dt)
            self._pull(i)
        self.t += dt

    def _contact_kernel(self) -> ContactKernel:
        """The compiled contact step, built (and numba imported) on the first call."""
        if self._compiled is None:
            from sim.batch_kernel import ContactKernel

            self._compiled = ContactKernel(
                self._table, self._lo, self._hi, self._unilateral, self._limit
            )
        return self._compiled

    def _vector_step(self, idx: np.ndarray, flat: bool, tau: np.ndarray, h: float) -> np.ndarray:
        """RK4 for ``idx``; returns the mask of elements whose step holds an event."""
        acc, normal = self._cached_group(idx, flat)
        pick = slice(None) if len(idx) == self.n else idx  # everyone: no gathering
        y = (self.th[pick], self.thd[pick], self.s[pick], self.sd[pick])
        u = tau[pick]
        th1, thd1, s1, sd1 = rk4(acc, *y, u, h)
        segs = self.seg[pick]
        event = (s1 < self._lo[segs, idx]) | (s1 > self._hi[segs, idx])
        uni = self._unilateral[pick]
        if uni.any():
            event |= uni & (normal(th1, thd1, s1, sd1, u) < 0.0)
        keep = ~event
        ok = idx[keep]
        for array, new in zip(
            (self.th, self.thd, self.s, self.sd), (th1, thd1, s1, sd1), strict=True
        ):
            array[ok] = new[keep]
        mask = np.zeros(self.n, dtype=bool)
        mask[idx[event]] = True
        return mask


@dataclass
class BatchTrajectory:
    """Samples of ``N`` rollouts, arrays of shape ``(steps + 1, N)``; NaN off the beam."""

    t: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    s: np.ndarray
    s_dot: np.ndarray
    segment: np.ndarray  # -1 in flight or lost
    tau: np.ndarray
    final: list[State]
    events: list[list]


TorqueLaw = float | np.ndarray | Callable[[float, BatchPlant], np.ndarray]


def rollout(
    x0s: Sequence[State | Mapping[str, Any]],
    torque: TorqueLaw,
    duration: float,
    params: Params | Sequence[Params] | None = None,
    dt: float = 1e-3,
    model: str = "exact",
    kernel: str = "numba",
) -> BatchTrajectory:
    """Simulate ``N`` initial states for ``duration`` s with the torque held over each ``dt``.

    ``torque`` is a number, an array of ``N`` torques, an array ``(steps, N)`` on the time
    grid, or a callable ``(t, batch) -> N torques`` (read ``batch.th``, ``batch.s``, ...).
    ``s`` is the arc length of the ball centre along the stadium (:mod:`sim.geometry`).
    """
    if not (duration >= 0 and np.isfinite(duration)):
        raise ValueError(f"duration: must be a non-negative number of seconds, got {duration!r}")
    batch = BatchPlant(x0s, params, model, max_step=dt, kernel=kernel)
    steps, n = round(duration / dt), batch.n
    grid = np.ndim(torque) == 2
    if grid and np.shape(torque) != (steps, n):
        raise ValueError(f"torque: expected shape ({steps}, {n}), got {np.shape(torque)}")
    out = {k: np.full((steps + 1, n), np.nan) for k in ("theta", "theta_dot", "s", "s_dot", "tau")}
    segment = np.full((steps + 1, n), -1, dtype=int)

    def record(k: int) -> None:
        c = batch.in_contact
        out["theta"][k], out["theta_dot"][k] = batch.th, batch.thd
        out["s"][k] = np.where(c, batch.s, np.nan)
        out["s_dot"][k] = np.where(c, batch.sd, np.nan)
        segment[k] = np.where(c, batch.seg, -1)

    record(0)
    for k in range(steps):
        if callable(torque):
            u = np.asarray(torque(batch.t, batch), dtype=float)
        else:
            u = np.asarray(torque[k] if grid else torque, dtype=float)
        out["tau"][k] = u
        batch.step(u, dt)
        record(k + 1)
    return BatchTrajectory(
        t=np.arange(steps + 1) * dt,
        **out,
        segment=segment,
        final=batch.states(),
        events=[list(pl.events) for pl in batch.plants],
    )
