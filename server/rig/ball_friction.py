"""The ball's rolling friction b2 from its camera track on the held, tilted beam.

The thesis took b2 from another rig (eq. 4.1) and then tuned it (section 5.7); this
measures it. Each :class:`BallRun` is one release: the ball let go at rest near the high
end of the beam held at a small tilt, its camera track ``d`` (with the frames' capture
times) and the encoder's beam angle on the same clock. :func:`fit_ball_friction` fits
them all at once with the exact model: the simulation's Lagrangian on the top face
(:func:`sim.model.flat_accel`) with the beam angle prescribed by the encoder, i.e. the
ball's row of ``M q'' = f`` with the torque that makes the beam follow its measured
acceleration. Fitted by ``scipy.optimize.least_squares`` (soft-L1 loss: a wrong
detection does not pull the fit): b2 and the encoder's level offset (shared), and per
run the release time and position (the camera's latency is absorbed by the release
time: the beam is held still). Frames without the ball are left out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from server import tomlio
from sim.model import Dynamics, flat_accel
from sim.params import Params

#: Model integration step, s (RK4; the ball's friction time constant is > 50 ms).
STEP = 0.005
#: Scale of the soft-L1 loss, m: residuals beyond it count less (the camera's noise is
#: about 0.5 mm).
LOSS_SCALE = 0.002
#: Frames closer than this to a face's end are left out (the ball nears the rounded
#: end, where the flat model stops), m.
END_MARGIN = 0.012
#: Two-sided 95 % normal quantile for the confidence interval.
Z95 = 1.96


@dataclass(frozen=True)
class BallRun:
    """One release on the held beam: encoder samples and camera frames on one clock."""

    t_beam: np.ndarray  # encoder sample times, s
    theta: np.ndarray  # beam angle from the encoder, rad
    t_camera: np.ndarray  # capture times of the frames, s
    d: np.ndarray  # the ball's measured d, m (NaN: not found)

    def usable(self, d1: float) -> tuple[np.ndarray, np.ndarray]:
        """The frames the fit uses: the ball found, on the flat face, within the encoder's
        record."""
        t, d = np.asarray(self.t_camera, float), np.asarray(self.d, float)
        keep = np.isfinite(d) & (np.abs(d) < 0.5 * d1 - END_MARGIN)
        keep &= (t >= self.t_beam[0]) & (t <= self.t_beam[-1])
        return t[keep], d[keep]


@dataclass(frozen=True)
class BallFrictionResult:
    """Fitted b2 with its 95 % confidence interval and the fit quality."""

    b2: float  # N m s/rad
    b2_ci: float  # half-width of the 95 % confidence interval, N m s/rad
    level_offset: float  # fitted encoder angle of the true level, rad
    rms_residual: float  # RMS of measured - modelled d over the fitted frames, m
    frames: int  # frames fitted
    releases: tuple[tuple[float, float], ...]  # per run: fitted release time (s), d (m)
    #: share of the tracks' variation (about each release's mean d) the model explains
    r_squared: float = math.nan
    #: per fitted run: its index in the runs given, frames fitted, RMS residual (m)
    release_fits: tuple[tuple[int, int, float], ...] = ()

    def summary(self) -> str:
        return (
            f"b2 = {self.b2:.4e} +- {self.b2_ci:.1e} N m s/rad (95 %), RMS residual "
            f"{1e3 * self.rms_residual:.2f} mm over {self.frames} frames of "
            f"{len(self.releases)} releases; level offset {1e3 * self.level_offset:+.2f} mrad; "
            f"R2 {self.r_squared:.5f}"
        )

    def save(self, path: str | Path) -> None:
        """Store b2 in the rig config's [model] (its other values and comments kept)."""
        save_b2(path, self.b2)


def save_b2(path: str | Path, b2: float) -> None:
    """Store ``b2`` (N m s/rad) in the rig config's [model], its other values and comments
    kept (a new file if there is none)."""
    model = tomlio.read_table(path, "model")
    model["b2"] = b2
    tomlio.update_table(path, "model", model)


class BallModel:
    """The ball on the top face with the beam angle prescribed (see the module docstring)."""

    def __init__(self, params: Params) -> None:
        self.params = params
        self.k = Dynamics(params).constants(0)  # the top face
        self.half = 0.5 * params.d1

    def simulate(
        self, run: BallRun, t: np.ndarray, b2: float, t0: float, d0: float, offset: float
    ) -> np.ndarray:
        """Modelled d at times ``t``: at rest at ``d0`` until ``t0``, then rolling on the
        beam at the encoder's angle minus ``offset``."""
        accel = flat_accel(self.k._replace(b2=b2), math.cos, math.sin)
        (a0, c0), (a1, c1) = accel(0.0, 0.0, 0.0, 0.0, 0.0), accel(0.0, 0.0, 0.0, 0.0, 1.0)
        ratio = (c1 - c0) / (a1 - a0)  # s'' per th'' of a torque: -m12 / m22 on a face
        n = max(math.ceil((t[-1] - t0) / STEP), 0) + 1
        grid = t0 + STEP * np.arange(n + 1)
        half = np.concatenate([grid, grid[:-1] + 0.5 * STEP])
        th, thd, thdd = _beam_motion(run, half)
        th = th - offset
        s, sd = self.half - d0, 0.0  # top face: s = d1/2 - d
        out_s = np.empty(n + 1)
        out_s[0] = s
        h, h2 = STEP, 0.5 * STEP

        def sdd(i: int, s_: float, sd_: float) -> float:
            a, c = accel(th[i], thd[i], s_, sd_, 0.0)
            return c + (thdd[i] - a) * ratio

        for k in range(n):
            m = n + 1 + k  # the half step's index in ``half``
            a1 = sdd(k, s, sd)
            a2 = sdd(m, s + h2 * sd, sd + h2 * a1)
            a3 = sdd(m, s + h2 * (sd + h2 * a1), sd + h2 * a2)
            a4 = sdd(k + 1, s + h * (sd + h2 * a2), sd + h * a3)
            s, sd = (
                s + h * (sd + h * (a1 + a2 + a3) / 6.0),
                sd + h * (a1 + 2.0 * (a2 + a3) + a4) / 6.0,
            )
            out_s[k + 1] = s
        d = self.half - np.interp(t, grid, out_s)
        return np.where(t <= t0, d0, d)


def _beam_motion(run: BallRun, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Encoder angle, rate and acceleration at ``t`` (differences smoothed over 50 ms:
    the encoder's velocity and quantization are noisy)."""
    tb, th = np.asarray(run.t_beam, float), np.asarray(run.theta, float)
    rate = np.gradient(th, tb)
    acc = np.gradient(_smooth(rate, tb), tb)
    return np.interp(t, tb, th), np.interp(t, tb, _smooth(rate, tb)), np.interp(t, tb, acc)


def _smooth(x: np.ndarray, t: np.ndarray, window: float = 0.05) -> np.ndarray:
    """Moving mean over ``window`` seconds (the encoder's sample period from ``t``)."""
    if len(t) < 3:
        return x
    n = max(round(window / float(np.median(np.diff(t)))), 1)
    if n < 2 or len(x) < n:
        return x
    kernel = np.ones(n) / n
    padded = np.pad(x, (n // 2, n - 1 - n // 2), mode="edge")
    return np.convolve(padded, kernel, mode="valid")


def fit_ball_friction(runs: Sequence[BallRun], params: Params) -> BallFrictionResult:
    """Fit b2 (and the level offset, each run's release) to the releases."""
    model = BallModel(params)
    data = [run.usable(params.d1) for run in runs]
    kept = [(i, run, t, d) for i, (run, (t, d)) in enumerate(zip(runs, data, strict=True))
            if len(t) >= 10]  # fmt: skip
    if not kept:
        raise ValueError("runs: no release has 10 frames with the ball on the flat face")
    for _, _, _, d in kept:
        if np.ptp(d) < 0.02:
            raise ValueError("runs: the ball moved < 20 mm in a release; tilt the beam more")
    x0 = [math.log(max(params.b2, 1e-7)), 0.0]
    for _, run, t, d in kept:
        x0 += list(_release_guess(run, t, d, params))
    sizes = [len(t) for _, _, t, _ in kept]

    def residual(x: np.ndarray) -> np.ndarray:
        b2, offset = math.exp(x[0]), x[1]
        out = []
        for i, (_, run, t, d) in enumerate(kept):
            t0, d0 = x[2 + 2 * i], x[3 + 2 * i]
            out.append(model.simulate(run, t, b2, t0, d0, offset) - d)
        return np.concatenate(out)

    sparsity = lil_matrix((sum(sizes), len(x0)), dtype=int)
    row = 0
    for i, n in enumerate(sizes):
        sparsity[row : row + n, :2] = 1
        sparsity[row : row + n, 2 + 2 * i : 4 + 2 * i] = 1
        row += n
    scale = [1.0, 1e-3] + [0.01, 0.01] * len(kept)
    sol = least_squares(
        residual, np.array(x0), jac_sparsity=sparsity, loss="soft_l1", f_scale=LOSS_SCALE,
        x_scale=scale, diff_step=1e-6, bounds=_bounds(len(kept)),
    )  # fmt: skip
    r = residual(sol.x)
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else sol.jac
    dof = max(len(r) - len(sol.x), 1)
    cov = np.linalg.pinv(J.T @ J) * float(r @ r) / dof
    b2 = math.exp(sol.x[0])
    parts = np.split(r, np.cumsum(sizes)[:-1])
    spread = sum(float(np.sum((d - np.mean(d)) ** 2)) for _, _, _, d in kept)
    return BallFrictionResult(
        b2=b2,
        b2_ci=Z95 * b2 * math.sqrt(max(cov[0, 0], 0.0)),  # d b2 = b2 d log(b2)
        level_offset=float(sol.x[1]),
        rms_residual=float(np.sqrt(np.mean(r**2))),
        frames=len(r),
        releases=tuple(
            (float(sol.x[2 + 2 * i]), float(sol.x[3 + 2 * i])) for i in range(len(kept))
        ),
        r_squared=1.0 - float(r @ r) / spread,
        release_fits=tuple(
            (k, len(p), float(np.sqrt(np.mean(p**2))))
            for (k, *_), p in zip(kept, parts, strict=True)
        ),
    )


def _bounds(runs: int) -> tuple[list[float], list[float]]:
    low = [math.log(1e-9), -0.1] + [-math.inf, -1.0] * runs
    high = [math.log(1e-3), 0.1] + [math.inf, 1.0] * runs  # RK4 stays stable below 2.5e-3
    return low, high


def _release_guess(
    run: BallRun, t: np.ndarray, d: np.ndarray, params: Params
) -> tuple[float, float]:
    """Release time and position from the track: the first 3 mm of motion under the
    tilt's frictionless acceleration."""
    d0 = float(np.median(d[: min(3, len(d))]))
    moved = np.nonzero(np.abs(d - d0) > 0.003)[0]
    theta = float(np.median(run.theta))
    a = 5.0 / 7.0 * params.g * max(abs(math.sin(theta)), 1e-3)
    t_moved = float(t[moved[0]]) if len(moved) else float(t[0])
    return t_moved - math.sqrt(2 * 0.003 / a), d0
