"""Discrete PID and PD controllers with output limits and anti-windup, in SI units.

``u = kp e + ki integral(e) - kd dy/dt`` with ``e = reference - measurement``. The
derivative acts on the measurement by default, so a reference step gives no kick; pass
the measured rate (an encoder's velocity) to ``update`` to skip numerical
differentiation, or set ``derivative_filter`` (s) for a first-order low-pass on the
differenced rate. Anti-windup by clamping: the integral stops growing while the output
is saturated in the direction the error pushes, and is kept within ``integral_limit``.
"""

from __future__ import annotations

import math


def _check_gain(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name}: must be a finite number, got {value!r}")
    if value < 0:
        raise ValueError(f"{name}: must be >= 0, got {value!r}")
    return float(value)


def check_dt(dt: float) -> float:
    """``dt`` as a float, or a ValueError if it is not a positive finite time step (s)."""
    if type(dt) is float and 0.0 < dt < math.inf:  # the loop's period, every tick
        return dt
    if (
        isinstance(dt, bool)
        or not isinstance(dt, int | float)
        or not (math.isfinite(dt) and dt > 0)
    ):
        raise ValueError(f"dt: must be a positive finite time step in s, got {dt!r}")
    return float(dt)


class PID:
    """Parallel-form discrete PID: proportional, clamped integral, filtered derivative."""

    def __init__(
        self,
        kp: float,
        ki: float = 0.0,
        kd: float = 0.0,
        *,
        output_min: float = -math.inf,
        output_max: float = math.inf,
        integral_limit: float = math.inf,
        derivative_filter: float = 0.0,
        derivative_on_error: bool = False,
    ) -> None:
        self.kp = _check_gain("kp", kp)
        self.ki = _check_gain("ki", ki)
        self.kd = _check_gain("kd", kd)
        if not output_min < output_max or math.isnan(output_min) or math.isnan(output_max):
            raise ValueError(
                f"output_min, output_max: need output_min < output_max, got "
                f"{output_min!r}, {output_max!r}"
            )
        self.output_min, self.output_max = float(output_min), float(output_max)
        if not integral_limit > 0:
            raise ValueError(f"integral_limit: must be > 0, got {integral_limit!r}")
        self.integral_limit = float(integral_limit)
        self.derivative_filter = _check_gain("derivative_filter", derivative_filter)
        self.derivative_on_error = bool(derivative_on_error)
        self.reset()

    def reset(
        self, output: float = 0.0, error: float = 0.0, measurement: float | None = None
    ) -> None:
        """Forget the past; the next output continues from ``output`` (bumpless transfer).

        The integral term is set to ``output - kp * error`` so that switching to this
        controller at a state with ``error`` does not step the output; ``measurement``
        seeds the derivative so the first update has no derivative kick.
        """
        lim = self.integral_limit
        #: the integral term ``ki * integral(e)`` in output units (none without ``ki``)
        self.integral = min(max(output - self.kp * error, -lim), lim) if self.ki else 0.0
        self._last: float | None = None
        if measurement is not None:
            self._last = error if self.derivative_on_error else measurement
        self._rate = 0.0
        self.output = output

    def update(
        self,
        reference: float,
        measurement: float,
        dt: float,
        rate: float | None = None,
        error: float | None = None,
    ) -> float:
        """One step: the output (limited) for this tick.

        ``rate`` is the measured derivative of ``measurement`` (of the error if
        ``derivative_on_error``); without it, the derivative is differenced and filtered.
        ``error`` replaces ``reference - measurement`` in the P and I terms (for example
        after a dead zone); the derivative still follows the measurement.
        """
        dt = check_dt(dt)
        if error is None:
            error = reference - measurement
        signal = error if self.derivative_on_error else measurement
        if rate is None:
            if self._last is not None:
                raw = (signal - self._last) / dt
                self._rate += dt / (self.derivative_filter + dt) * (raw - self._rate)
            rate = self._rate
        self._last = signal
        derivative = self.kd * rate if self.derivative_on_error else -self.kd * rate
        unclamped = self.kp * error + self.integral + derivative
        u = min(max(unclamped, self.output_min), self.output_max)
        # clamping anti-windup: integrate unless saturated and the error pushes further out
        step = self.ki * error * dt
        pushing_out = (u >= self.output_max and step > 0) or (u <= self.output_min and step < 0)
        if not pushing_out:
            lim = self.integral_limit
            self.integral = min(max(self.integral + step, -lim), lim)
        self.output = u
        return u


class PD(PID):
    """A PID without the integral: ``u = kp e - kd dy/dt`` (or ``kd de/dt``), limited."""

    def __init__(
        self,
        kp: float,
        kd: float = 0.0,
        *,
        output_min: float = -math.inf,
        output_max: float = math.inf,
        derivative_filter: float = 0.0,
        derivative_on_error: bool = False,
    ) -> None:
        super().__init__(
            kp,
            0.0,
            kd,
            output_min=output_min,
            output_max=output_max,
            derivative_filter=derivative_filter,
            derivative_on_error=derivative_on_error,
        )
