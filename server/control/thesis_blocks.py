"""The thesis's flat-part balancing blocks (section 7.2), each switchable for lab comparisons.

Signal path per loop tick (T_m, 5 ms by default), as in Fig. 7.1: camera d (new every
T_c, 30 ms on the default camera)
-> :class:`LinearEstimator` (7.2)-(7.3) -> :class:`MovingMean` (7.4) -> error
``d_ref - d`` -> :class:`DeadZone` (7.5) -> :class:`ThesisPID` (7.1) -> beam-angle
reference for the cascade. A disabled block passes its input through unchanged.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

from server.control.pid import PID, check_dt
from server.control.timing import CAMERA_PERIOD, LOOP_PERIOD

#: The printed gains (7.1), units not stated in the thesis.
THESIS_KP, THESIS_KI, THESIS_KD = 0.0031, 0.0021, 0.0029
#: Dead-zone half width (7.5), m.
DEAD_ZONE = 1.5e-3
#: Time constant of the derivative's low-pass, s: Simulink's PID block default (N = 100/s).
SIMULINK_DERIVATIVE_FILTER = 0.01
#: Angle-loop bandwidth (1/s) of the cascade under which (7.1) balances the exact model;
#: faster angle loops let the derivative term feed on the ball motion that the beam's
#: own acceleration causes (docs/control.md, "Unit reading").
THESIS_CASCADE_OUTER = 8.0


class LinearEstimator:
    """Eq. (7.2)-(7.3): extrapolate the ball linearly between camera frames.

    On a new frame ``v = (d_c - d_{c-1}) / T_c`` and the counter ``i`` restarts at 0;
    every tick in between outputs ``d_c + i v T_m``. ``T_c`` is the camera's frame
    period: the one passed with the frame (the supervisor measures it, so a 60 fps
    camera gets its 16.7 ms whatever the preset says), else ``camera_period``; ``T_m``
    is ``loop_period``. ``i`` is capped at ``max_frames`` frame periods of
    extrapolation (less one tick: 11 ticks at 30 ms and 5 ms) so a run of dropped frames
    does not extrapolate without bound (the thesis's counter wraps at six; we hold the
    last extrapolated value instead).
    """

    def __init__(
        self,
        camera_period: float = CAMERA_PERIOD,
        loop_period: float = LOOP_PERIOD,
        enabled: bool = True,
        max_frames: float = 2.0,
    ) -> None:
        self.camera_period = check_dt(camera_period)
        self.loop_period = check_dt(loop_period)
        if not (math.isfinite(max_frames) and max_frames >= 0):
            raise ValueError(f"max_frames: must be a number of frames >= 0, got {max_frames!r}")
        self.max_frames = max_frames
        self.enabled = enabled
        self.reset()

    def reset(self) -> None:
        self.d_c = math.nan
        self.velocity = 0.0
        self.i = 0

    def update(self, d_camera: float, new_frame: bool, frame_period: float | None = None) -> float:
        """The position estimate for this tick from the newest camera value, m;
        ``frame_period``: the camera's period T_c, s (None: ``camera_period``)."""
        t_c = self.camera_period if frame_period is None else check_dt(frame_period)
        if new_frame:
            if math.isnan(self.d_c):
                self.velocity = 0.0
            else:
                self.velocity = (d_camera - self.d_c) / t_c
            self.d_c = d_camera
            self.i = 0
        elif math.isnan(self.d_c):
            self.d_c = d_camera
        else:
            cap = max(round(self.max_frames * t_c / self.loop_period) - 1, 0)
            self.i = min(self.i + 1, cap)
        if not self.enabled:
            return self.d_c
        return self.d_c + self.i * self.velocity * self.loop_period


class MovingMean:
    """Eq. (7.4): the mean of the last ``n`` inputs (fewer until ``n`` have arrived)."""

    def __init__(self, n: int = 6, enabled: bool = True) -> None:
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n: must be an integer >= 1, got {n!r}")
        self.n = n
        self.enabled = enabled
        self.reset()

    def reset(self) -> None:
        self._window: deque[float] = deque(maxlen=self.n)

    def update(self, u: float) -> float:
        self._window.append(u)
        if not self.enabled:
            return u
        return sum(self._window) / len(self._window)


class DeadZone:
    """Eq. (7.5): an error smaller than ``width`` (m) counts as zero; larger passes as is."""

    def __init__(self, width: float = DEAD_ZONE, enabled: bool = True) -> None:
        if not (math.isfinite(width) and width >= 0):
            raise ValueError(f"width: must be a finite distance >= 0 m, got {width!r}")
        self.width = width
        self.enabled = enabled

    def apply(self, error: float) -> float:
        if self.enabled and abs(error) < self.width:
            return 0.0
        return error


@dataclass(frozen=True)
class GainReading:
    """How the printed numbers of (7.1) map the ball error to the beam-angle reference.

    ``error_unit`` is the length the error is counted in, ``angle_unit`` the unit of the
    controller's output, and ``sign`` +1 if a positive output is a counter-clockwise beam
    angle for an error ``d_ref - d > 0``. :func:`READINGS` lists the candidates; the one
    that balances the model is :data:`THESIS_READING` (see ``docs/control.md``).
    """

    error_unit: str  # "m" or "mm"
    angle_unit: str  # "rad" or "deg"
    sign: int  # +1 or -1

    _LENGTH: ClassVar[dict[str, float]] = {"m": 1.0, "mm": 1e-3}
    _ANGLE: ClassVar[dict[str, float]] = {"rad": 1.0, "deg": math.pi / 180.0}

    def __post_init__(self) -> None:
        if self.error_unit not in self._LENGTH:
            raise ValueError(f"error_unit: must be one of m, mm, got {self.error_unit!r}")
        if self.angle_unit not in self._ANGLE:
            raise ValueError(f"angle_unit: must be one of rad, deg, got {self.angle_unit!r}")
        if self.sign not in (1, -1):
            raise ValueError(f"sign: must be +1 or -1, got {self.sign!r}")

    @property
    def scale(self) -> float:
        """SI gain per printed gain: (rad per m) for each printed (angle unit per error unit)."""
        return self._ANGLE[self.angle_unit] / self._LENGTH[self.error_unit]

    @property
    def name(self) -> str:
        return f"{self.error_unit}->{self.angle_unit},{'+' if self.sign > 0 else '-'}"


def readings() -> list[GainReading]:
    """Every candidate reading of (7.1): error in m or mm, angle in rad or deg, both signs."""
    return [GainReading(e, a, s) for s in (-1, 1) for e in ("mm", "m") for a in ("rad", "deg")]


#: The reading under which (7.1) balances the model: error in mm, angle in rad, and a
#: ball on the +d side tilts the beam counter-clockwise (theta > 0), so gravity pulls it
#: back. Evidence: ``benchmarks/thesis_pid_units.py`` and ``docs/control.md``.
THESIS_READING = GainReading("mm", "rad", -1)


class ThesisPID:
    """The ball PID (7.1) with the printed gains, in SI through a :class:`GainReading`.

    ``update(d_ref, d, dt)`` returns the beam-angle reference (rad). The dead zone (7.5)
    acts on the error before the PID; the derivative acts on the (filtered) position.
    """

    def __init__(
        self,
        kp: float = THESIS_KP,
        ki: float = THESIS_KI,
        kd: float = THESIS_KD,
        reading: GainReading = THESIS_READING,
        angle_limit: float = 0.5,
        dead_zone: DeadZone | None = None,
        derivative_filter: float = SIMULINK_DERIVATIVE_FILTER,
    ) -> None:
        self.reading = reading
        self.printed = (kp, ki, kd)
        kp_si, ki_si, kd_si = self.si_gains(kp, ki, kd, reading)
        if not angle_limit > 0:
            raise ValueError(f"angle_limit: must be > 0 rad, got {angle_limit!r}")
        self.pid = PID(
            kp_si,
            ki_si,
            kd_si,
            output_min=-angle_limit,
            output_max=angle_limit,
            derivative_filter=derivative_filter,
        )
        self.dead_zone = dead_zone or DeadZone()

    @staticmethod
    def si_gains(
        kp: float, ki: float, kd: float, reading: GainReading = THESIS_READING
    ) -> tuple[float, float, float]:
        """Printed gains as SI magnitudes: rad/m, rad/(m s), rad s/m."""
        s = reading.scale
        return kp * s, ki * s, kd * s

    def reset(self) -> None:
        self.pid.reset()

    def update(self, d_ref: float, d: float, dt: float) -> float:
        """The beam-angle reference (rad) for the ball at ``d`` and the reference ``d_ref``."""
        error = self.dead_zone.apply(d_ref - d)
        return self.reading.sign * self.pid.update(d_ref, d, dt, error=error)
