"""System identification of the beam's motor model (thesis chapter 4).

A rectangular torque waveform within +-0.05 N m (section 4.1) spins the beam without
the ball; the recorded velocity is fitted to the motor model (4.2),
``I1 omega' = tau - b1 omega``, by ``scipy.optimize.least_squares``: for each candidate
(I1, b1) the ODE is solved exactly over every sample interval (the torque is held
between samples, as the motor receives it) and compared with the measured velocity.
A second waveform the fit did not see then checks the fitted model (the thesis's ode45
check, section 4.1): its velocity error is reported and stored beside the fit, and a fit
its own check rejects (R^2 below :data:`VALIDATION_MIN_R2`) is not stored.

Model (4.2) has no Coulomb friction or stiction: torques below the smallest one that
spins the motor (section 4.2: 0.01 N m could not, 0.02 N m could) would only measure
the stiction, so the waveforms leave them out (:data:`MIN_MOVING_TORQUE`).

``run_identification`` talks to the rig through a :class:`MotorIO`: a callable that
applies a torque until its next call and returns the time and velocity measured just
before. :class:`PlantIO` is the simulation, :class:`MoteusIO` the moteus driver (the
emulated controller in lockstep, or the hardware paced by the wall clock).
"""

from __future__ import annotations

import dataclasses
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
#: Section 4.2: the smallest torque that spun the motor, N m (0.01 N m could not).
MIN_MOVING_TORQUE = 0.02
#: Default torque levels of the rectangular waveform, N m (both signs, several sizes).
DEFAULT_LEVELS = (0.03, 0.0, 0.05, -0.02, -0.05, 0.02, 0.04, -0.03, 0.0)
#: The check's waveform: other levels in another order, each held for
#: :data:`VALIDATION_HOLD` of the fit's hold.
VALIDATION_LEVELS = (-0.04, 0.0, 0.025, 0.045, -0.025, -0.045, 0.035, 0.0)
VALIDATION_HOLD = 0.7
#: The check's R^2 below which the fit is not stored: model (4.2) does not explain the
#: beam (cogging, a rubbing cable, a loose coupling); the noise-free emulator gives 0.9999.
VALIDATION_MIN_R2 = 0.98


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
        if 0.0 < abs(level) < MIN_MOVING_TORQUE:
            raise ValueError(
                f"levels: a torque must be 0 or at least {MIN_MOVING_TORQUE} N m in size "
                f"(section 4.2: smaller ones do not move the motor), got {level!r}"
            )
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
    if not (hold >= dt and math.isfinite(hold)):
        raise ValueError(f"hold: must be >= dt = {dt:g} s, got {hold!r}")
    per = round(hold / dt)
    return np.repeat(np.asarray(levels, dtype=float), per)


def simulate_velocity(
    t: np.ndarray,
    torque: np.ndarray,
    omega0: float,
    I1: float,
    b1: float,
    coulomb: float = 0.0,
) -> np.ndarray:
    """Exact solution of ``I1 omega' = tau - b1 omega - coulomb sign(omega)`` with
    ``torque[k]`` on ``[t_k, t_k+1]``; a beam at rest stays at rest while the torque's
    size is at most ``coulomb`` (stiction at the Coulomb level)."""
    h = np.diff(t)
    out = np.empty(len(t))
    out[0] = w = omega0
    if coulomb == 0.0:  # model (4.2): linear, one exponential per interval
        decay = np.exp(-b1 / I1 * h)
        w_inf = torque[: len(h)] / b1
        for k in range(len(h)):
            w = w_inf[k] + (w - w_inf[k]) * decay[k]
            out[k + 1] = w
        return out
    rate = b1 / I1
    for k in range(len(h)):
        tau, left = float(torque[k]), float(h[k])
        while left > 0.0:
            if w == 0.0:
                if abs(tau) <= coulomb:
                    break  # stuck
                sign = math.copysign(1.0, tau)
            else:
                sign = math.copysign(1.0, w)
            w_inf = (tau - sign * coulomb) / b1
            w_new = w_inf + (w - w_inf) * math.exp(-rate * left)
            if w == 0.0 or math.copysign(1.0, w_new) == sign:
                w = w_new
                break
            left -= math.log((w - w_inf) / -w_inf) / rate  # friction stops it in time
            w = 0.0
        out[k + 1] = w
    return out


@dataclass(frozen=True)
class ModelCheck:
    """Model (4.2) with fitted parameters against a record: the measured and simulated
    velocity over one waveform and how well they agree."""

    rms_error: float  # RMS of measured - simulated velocity, rad/s
    r_squared: float  # 1 - SS_res / SS_tot of the velocity
    t: np.ndarray  # sample times, s
    torque: np.ndarray  # torque applied from t[k] to t[k+1], N m (last entry unused)
    velocity: np.ndarray  # measured, rad/s
    simulated: np.ndarray  # model (4.2), rad/s

    @classmethod
    def of(
        cls,
        t: np.ndarray,
        torque: np.ndarray,
        velocity: np.ndarray,
        I1: float,
        b1: float,
        coulomb: float = 0.0,
    ) -> ModelCheck:
        """Simulate the model from the record's first velocity and compare."""
        simulated = simulate_velocity(t, torque, velocity[0], I1, b1, coulomb)
        err = velocity - simulated
        ss_tot = float(np.sum((velocity - velocity.mean()) ** 2))
        return cls(
            rms_error=float(np.sqrt(np.mean(err**2))),
            r_squared=1.0 - float(np.sum(err**2)) / ss_tot if ss_tot > 0 else -math.inf,
            t=t,
            torque=torque,
            velocity=velocity,
            simulated=simulated,
        )

    def line(self) -> str:
        return (
            f"RMS velocity error {self.rms_error:.3g} rad/s, R^2 = {self.r_squared:.5f}, "
            f"{len(self.t)} samples over {self.t[-1] - self.t[0]:.1f} s"
        )


@dataclass(frozen=True)
class IdentificationResult:
    """Fitted I1 and b1, the fit to the record they came from and, when run, the check
    on a second waveform the fit did not see."""

    I1: float  # kg m^2
    b1: float  # N m s/rad
    fit: ModelCheck
    check: ModelCheck | None = None
    coulomb: float = 0.0  # the motor's Coulomb friction and stiction, N m

    @property
    def rms_error(self) -> float:
        """RMS velocity error of the fit, rad/s."""
        return self.fit.rms_error

    @property
    def r_squared(self) -> float:
        return self.fit.r_squared

    @property
    def accepted(self) -> bool:
        """False when the check ran and model (4.2) did not explain it."""
        return self.check is None or self.check.r_squared >= VALIDATION_MIN_R2

    def summary(self) -> str:
        text = (
            f"I1 = {self.I1:.4e} kg m^2, b1 = {self.b1:.4e} N m s/rad, "
            f"Coulomb friction {self.coulomb:.4f} N m ({self.fit.line()})"
        )
        if self.check is not None:
            verdict = "passed" if self.accepted else "FAILED"
            text += (
                f"\n  check on a second waveform: {self.check.line()}: {verdict} "
                f"(R^2 >= {VALIDATION_MIN_R2:g})"
            )
        return text

    def plot(self, path: str | Path) -> Path:
        """PNG of measured and simulated velocity with the torque (as Fig. 4.2); the check
        on the second waveform beside the fit when it ran."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        records = [("fit", self.fit)] + ([("check", self.check)] if self.check else [])
        fig, axes = plt.subplots(
            2, len(records), sharex="col", squeeze=False, figsize=(8 * len(records), 5),
            height_ratios=(3, 1),
        )  # fmt: skip
        for col, (label, rec) in enumerate(records):
            ax_w, ax_t = axes[0, col], axes[1, col]
            ax_w.plot(rec.t, rec.velocity, label="measured", lw=1.5)
            ax_w.plot(rec.t, rec.simulated, "--", label=f"model (4.2), {label}", lw=1.2)
            ax_w.set_ylabel("velocity (rad/s)")
            ax_w.set_title(
                f"{label}: I1 = {self.I1:.4e} kg m², b1 = {self.b1:.4e} N m s/rad, "
                f"R² = {rec.r_squared:.4f}"
            )
            ax_w.legend()
            ax_w.grid(alpha=0.3)
            ax_t.step(rec.t, rec.torque, where="post", color="k", lw=1)
            ax_t.set_ylabel("torque (N m)")
            ax_t.set_xlabel("time (s)")
            ax_t.grid(alpha=0.3)
        fig.tight_layout()
        path = Path(path)
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path

    def save(self, path: str | Path, source: str) -> None:
        """Store I1, b1 and the fit's (and the check's) quality as ``[identification]``."""
        if not self.accepted:
            raise ValueError(
                f"identification: the check on a second waveform gave R^2 = "
                f"{self.check.r_squared:.4f} < {VALIDATION_MIN_R2:g}; not stored"
            )
        values: dict[str, float | str] = {
            "I1": self.I1,
            "b1": self.b1,
            "coulomb_friction": self.coulomb,
            "rms_velocity_error": self.fit.rms_error,
            "r_squared": self.fit.r_squared,
        }
        if self.check is not None:
            values["check_rms_velocity_error"] = self.check.rms_error
            values["check_r_squared"] = self.check.r_squared
        values["source"] = source
        values["date"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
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

    def linear(x: np.ndarray) -> np.ndarray:
        I1, b1 = np.exp(x)
        return simulate_velocity(t, torque, velocity[0], I1, b1) - velocity

    def with_friction(x: np.ndarray) -> np.ndarray:
        I1, b1 = np.exp(x[:2])
        return simulate_velocity(t, torque, velocity[0], I1, b1, x[2]) - velocity

    # (4.2) first, then from there with the Coulomb friction: the beam's own cogging and
    # bearings, which otherwise bias b1 (a 0.006 N m friction moved b1 by +40 %)
    lin = least_squares(linear, np.log([I1_0, b1_0]), method="lm", xtol=1e-14, ftol=1e-14)
    bounds = ([-np.inf, -np.inf, 0.0], [np.inf, np.inf, TORQUE_BOUND])
    sol = least_squares(
        with_friction, [*lin.x, 1e-3], bounds=bounds, x_scale=[1.0, 1.0, 1e-3], xtol=1e-12,
        ftol=1e-12,
    )  # fmt: skip
    I1, b1 = (float(v) for v in np.exp(sol.x[:2]))
    coulomb = float(sol.x[2])
    fit = ModelCheck.of(t, torque, velocity, I1, b1, coulomb)
    return IdentificationResult(I1=I1, b1=b1, fit=fit, coulomb=coulomb)


def _initial_guess(t: np.ndarray, torque: np.ndarray, velocity: np.ndarray) -> tuple[float, float]:
    """From ``w[k+1] = a w[k] + c tau[k]`` (mean sample period): ``b1 = (1-a)/c``."""
    h = float(np.mean(np.diff(t)))
    A = np.column_stack([velocity[:-1], torque[:-1]])
    (a, c), *_ = np.linalg.lstsq(A, velocity[1:], rcond=None)
    if 0.0 < a < 1.0 and c > 0.0:
        b1 = (1.0 - a) / c
        return -b1 * h / math.log(a), b1
    return 1e-3, 1e-3  # the order of magnitude of this rig's beam


def record_waveform(
    motor_io: MotorIO,
    torques: np.ndarray,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply ``torques`` through ``motor_io``: (t, torque, velocity), one sample more than
    ``torques`` (the velocity after the last one; its torque entry is 0, unused)."""
    n = len(torques)
    t = np.empty(n + 1)
    w = np.empty(n + 1)
    for k, tau in enumerate(torques):
        t[k], w[k] = motor_io(float(tau))
        if progress is not None:
            progress(k + 1, n)
    t[n], w[n] = motor_io(0.0)
    return t, np.append(torques, 0.0), w


def run_identification(
    motor_io: MotorIO,
    levels: Sequence[float] = DEFAULT_LEVELS,
    hold: float = 1.0,
    dt: float = 0.005,
    progress: Callable[[int, int], None] | None = None,
    check_levels: Sequence[float] | None = VALIDATION_LEVELS,
) -> IdentificationResult:
    """Apply the rectangular waveform through ``motor_io``, record, fit (4.2); then, unless
    ``check_levels`` is None, run the second waveform and check the fit against it."""
    torques = rectangular_waveform(levels, hold, dt)
    checks = rectangular_waveform(check_levels, hold * VALIDATION_HOLD, dt) if check_levels else []
    total = len(torques) + len(checks)

    def part(offset: int) -> Callable[[int, int], None] | None:
        return None if progress is None else lambda k, _n: progress(offset + k, total)

    result = fit_motor_model(*record_waveform(motor_io, torques, part(0)))
    if not len(checks):
        return result
    t, tau, w = record_waveform(motor_io, checks, part(len(torques)))
    check = ModelCheck.of(t, tau, w, result.I1, result.b1, result.coulomb)
    return dataclasses.replace(result, check=check)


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
