"""A piecewise-linear reference (the thesis's ``create_FF_wav``): the throw's launch waveform."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class Ramp:
    """Piecewise-linear signal through ``(times[i], values[i])``, constant outside."""

    def __init__(self, times: Sequence[float], values: Sequence[float]) -> None:
        t = np.asarray(times, dtype=float)
        v = np.asarray(values, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or len(t) < 2:
            raise ValueError("Ramp: times and values must be 1-D of equal length >= 2")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.diff(t) > 0)):
            raise ValueError("Ramp: times must be finite and strictly increasing, values finite")
        self.times, self.values = t, v

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def __call__(self, t: float) -> tuple[float, float]:
        """``(value, slope)`` at ``t``; the slope is that of the segment ``t`` lies in."""
        t_, v_ = self.times, self.values
        value = float(np.interp(t, t_, v_))
        i = int(np.searchsorted(t_, t, side="right")) - 1
        if i < 0 or i >= len(t_) - 1:
            return value, 0.0
        return value, float((v_[i + 1] - v_[i]) / (t_[i + 1] - t_[i]))
