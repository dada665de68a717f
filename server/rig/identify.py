"""System identification of the beam's motor model (thesis chapter 4).

A rectangular torque waveform within +-0.05 N m (section 4.1) spins the beam without
the ball; the recorded velocity is fitted to the motor model (4.2),
``I1 omega' = tau - b1 omega``, by ``scipy.optimize.least_squares``: for each candidate
(I1, b1) the ODE is solved exactly over every sample interval (the torque is held
between samples, as the motor receives it) and compared with the measured velocity.

``run_identification`` talks to the rig through a :class:`MotorIO`: a callable that
applies a torque until its next call and returns the time and velocity measured just
before. :class:`PlantIO` is the simulation, :class:`MoteusIO` the moteus driver (the
emulated controller in lockstep, or the hardware paced by the wall clock).
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from scipy.optimize import least_squares

from server import tomlio
from server.rig.motor import SyncMoteusMotor
from server.rig_io import MotorCommand
from sim import Plant

#: Section 4.1's limit on the identification torques, N m.
TORQUE_BOUND = 0.05
#: Default torque levels of the rectangular waveform, N m (both signs, several sizes).
DEFAULT_LEVELS = (0.03, 0.0, 0.05, -0.02, -0.05, 0.01, 0.04, -0.03, 0.0)


class MotorIO(Protocol):
    """Apply ``torque`` (N m) until the next call; return ``(t, omega)`` read before it."""

    def __call__(self, torque: float) -> tuple[float, float]: ...


def rectangular_waveform(
    levels: Sequence[float] = DEFAULT_LEVELS, hold: float = 1.0, dt: float = 0.005
) -> np.ndarray:
    """Torque per sample: each level held for ``hold`` seconds at sample period ``dt``."""
    if not levels:
        raise ValueError("levels: need at least one torque level")
    for level in levels:
        if not (math.isfinite(level) and abs(level) <= TORQUE_BOUND):
            raise ValueError(
                f"levels: torques must be within [-{TORQUE_BOUND}, {TORQUE_BOUND}] N m "
                f"(section 4.1), got {level!r}"
            )
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
    if not (hold >= dt and math.isfinite(hold)):
        raise ValueError(f"hold: must be >= dt = {dt:g} s, got {hold!r}")
    per = round(hold / dt)
    return np.repeat(np.asarray(levels, dtype=float), per)


def simulate_velocity(
    t: np.ndarray, torque: np.ndarray, omega0: float, I1: float, b1: float
) -> np.ndarray:
    """Exact solution of ``I1 omega' = tau - b1 omega`` with ``torque[k]`` on ``[t_k, t_k+1]``."""
    h = np.diff(t)
    decay = np.exp(-b1 / I1 * h)
    w_inf = torque[: len(h)] / b1
    out = np.empty(len(t))
    out[0] = w = omega0
    for k in range(len(h)):
        w = w_inf[k] + (w - w_inf[k]) * decay[k]
        out[k + 1] = w
    return out


@dataclass(frozen=True)
class IdentificationResult:
    """Fitted I1 and b1 with the record they came from and the fit quality."""

    I1: float  # kg m^2
    b1: float  # N m s/rad
    rms_error: float  # RMS of measured - simulated velocity, rad/s
    r_squared: float  # 1 - SS_res / SS_tot of the velocity
    t: np.ndarray  # sample times, s
    torque: np.ndarray  # torque applied from t[k] to t[k+1], N m (last entry unused)
    velocity: np.ndarray  # measured, rad/s
    simulated: np.ndarray  # model (4.2) with the fitted I1, b1, rad/s

    def summary(self) -> str:
        return (
            f"I1 = {self.I1:.4e} kg m^2, b1 = {self.b1:.4e} N m s/rad "
            f"(RMS velocity error {self.rms_error:.3g} rad/s, R^2 = {self.r_squared:.5f}, "
            f"{len(self.t)} samples over {self.t[-1] - self.t[0]:.1f} s)"
        )

    def plot(self, path: str | Path) -> Path:
        """PNG of measured and simulated velocity with the torque (as Fig. 4.2)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax_w, ax_t) = plt.subplots(2, 1, sharex=True, figsize=(8, 5), height_ratios=(3, 1))
        ax_w.plot(self.t, self.velocity, label="measured", lw=1.5)
        ax_w.plot(self.t, self.simulated, "--", label="model (4.2), fitted", lw=1.2)
        ax_w.set_ylabel("velocity (rad/s)")
        ax_w.set_title(f"I1 = {self.I1:.4e} kg m², b1 = {self.b1:.4e} N m s/rad")
        ax_w.legend()
        ax_w.grid(alpha=0.3)
        ax_t.step(self.t, self.torque, where="post", color="k", lw=1)
        ax_t.set_ylabel("torque (N m)")
        ax_t.set_xlabel("time (s)")
        ax_t.grid(alpha=0.3)
        fig.tight_layout()
        path = Path(path)
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path

    def save(self, path: str | Path, source: str) -> None:
        """Store I1, b1 and the fit quality as ``[identification]`` in the rig config."""
        values = {
            "I1": self.I1,
            "b1": self.b1,
            "rms_velocity_error": self.rms_error,
            "r_squared": self.r_squared,
            "source": source,
            "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        }
        tomlio.update_table(path, "identification", values)


def fit_motor_model(
    t: np.ndarray, torque: np.ndarray, velocity: np.ndarray
) -> IdentificationResult:
    """Least-squares fit of I1 and b1 to a record (starts from a discrete-time estimate)."""
    t, torque, velocity = (np.asarray(a, dtype=float) for a in (t, torque, velocity))
    if not (len(t) == len(torque) == len(velocity)) or len(t) < 10:
        raise ValueError("record: t, torque and velocity need the same length, >= 10 samples")
    if np.any(np.diff(t) <= 0):
        raise ValueError("record: sample times must increase")
    if np.ptp(velocity) <= 0:
        raise ValueError("record: the beam did not move; check the motor and the torques")
    I1_0, b1_0 = _initial_guess(t, torque, velocity)

    def residual(x: np.ndarray) -> np.ndarray:
        I1, b1 = np.exp(x)
        return simulate_velocity(t, torque, velocity[0], I1, b1) - velocity

    sol = least_squares(residual, np.log([I1_0, b1_0]), method="lm", xtol=1e-14, ftol=1e-14)
    I1, b1 = (float(v) for v in np.exp(sol.x))
    simulated = simulate_velocity(t, torque, velocity[0], I1, b1)
    err = velocity - simulated
    ss_tot = float(np.sum((velocity - velocity.mean()) ** 2))
    return IdentificationResult(
        I1=I1,
        b1=b1,
        rms_error=float(np.sqrt(np.mean(err**2))),
        r_squared=1.0 - float(np.sum(err**2)) / ss_tot,
        t=t,
        torque=torque,
        velocity=velocity,
        simulated=simulated,
    )


def _initial_guess(t: np.ndarray, torque: np.ndarray, velocity: np.ndarray) -> tuple[float, float]:
    """From ``w[k+1] = a w[k] + c tau[k]`` (mean sample period): ``b1 = (1-a)/c``."""
    h = float(np.mean(np.diff(t)))
    A = np.column_stack([velocity[:-1], torque[:-1]])
    (a, c), *_ = np.linalg.lstsq(A, velocity[1:], rcond=None)
    if 0.0 < a < 1.0 and c > 0.0:
        b1 = (1.0 - a) / c
        return -b1 * h / math.log(a), b1
    return 1e-3, 1e-3  # the order of magnitude of this rig's beam


def run_identification(
    motor_io: MotorIO,
    levels: Sequence[float] = DEFAULT_LEVELS,
    hold: float = 1.0,
    dt: float = 0.005,
    progress: Callable[[int, int], None] | None = None,
) -> IdentificationResult:
    """Apply the rectangular waveform through ``motor_io``, record, fit (4.2)."""
    torques = rectangular_waveform(levels, hold, dt)
    n = len(torques)
    t = np.empty(n + 1)
    w = np.empty(n + 1)
    for k, tau in enumerate(torques):
        t[k], w[k] = motor_io(float(tau))
        if progress is not None:
            progress(k + 1, n)
    t[n], w[n] = motor_io(0.0)
    return fit_motor_model(t, np.append(torques, 0.0), w)


class PlantIO:
    """The simulation as a :class:`MotorIO`: the plant advances ``dt`` per call."""

    def __init__(self, plant: Plant, dt: float) -> None:
        if plant.contact_label != "lost":
            raise ValueError("plant: identification runs on the beam without the ball (lost)")
        self.plant, self.dt = plant, dt

    def __call__(self, torque: float) -> tuple[float, float]:
        t, omega = self.plant.t, self.plant.thd
        self.plant.step(torque, self.dt)
        return t, omega


class MoteusIO:
    """The moteus driver as a :class:`MotorIO` (torque mode, one cycle per call).

    With ``advance`` (an emulator's lockstep ``advance(dt)``) time is ``k dt``;
    without it the calls are paced by the wall clock at period ``dt`` (hardware).
    Give the motor a config whose angle and velocity limits allow free spinning.
    """

    def __init__(
        self,
        motor: SyncMoteusMotor,
        dt: float,
        advance: Callable[[float], None] | None = None,
    ) -> None:
        self.motor, self.dt, self.advance = motor, dt, advance
        self._k = 0
        self._t0 = time.perf_counter()

    def __call__(self, torque: float) -> tuple[float, float]:
        if self.advance is None:
            deadline = self._t0 + self._k * self.dt
            while (now := time.perf_counter()) < deadline:
                time.sleep(min(deadline - now, 1e-3))
            t = time.perf_counter() - self._t0
        else:
            t = self._k * self.dt
        state = self.motor.cycle(MotorCommand(torque=torque))
        if self.advance is not None:
            self.advance(self.dt)
        self._k += 1
        return t, state.theta_dot
