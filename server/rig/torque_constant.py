"""The motor's torque constant, checked without a force gauge (thesis section 4.2 used one).

On the level beam the motor holds the ball's static moment about the pivot: the ball's
weight acts through its centre, so the moment is ``m2 g x`` with ``x`` the horizontal
position of the ball's centre (the camera measures it; on the level beam ``x = d``, and
the ball's radius and the contact point do not enter: the contact force of a ball at
rest on a level face is vertical through its centre). With the beam's own imbalance
``tau0`` (the ball off), the torque the motor reports is

    tau_reported = ratio (m2 g x) + tau0,

and ``ratio`` (reported / expected) is 1 for an exact torque constant. The line is
fitted over the positions (:func:`fit_torque_ratio`); ``1 / ratio`` is what the shaft
really delivers per N m the controllers command. :func:`torque_refusal` turns a ratio
beyond the teacher's tolerance into the reason the torque-commanding modes are refused.

Stored in the rig config's ``[torque]`` table (its own table: ``identify --save``
rewrites ``[identification]`` whole): ``ratio``, ``ratio_uncertainty``, ``offset``,
``tolerance`` (the teacher's, kept when the measurement is repeated), ``source``,
``date``.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server import tomlio


@dataclass(frozen=True)
class Moment:
    """One static position: the mean reported torque and the ball's mean x."""

    position: float | None  # asked, m (None: no ball)
    torque: float  # mean torque the motor reported, N m
    torque_sem: float  # its standard error, N m
    x: float  # the camera's mean horizontal ball position, m (NaN: no ball)
    frames: int  # camera frames with the ball averaged


#: The teacher's default tolerance on the torque constant (a fraction).
DEFAULT_TOLERANCE = 0.10
#: The modes that command torque whatever the pipeline.
TORQUE_MODES = ("throw", "revolve")


@dataclass(frozen=True)
class TorqueRatio:
    """Reported over expected static torque, with its standard uncertainty."""

    ratio: float
    uncertainty: float  # standard error of the slope
    offset: float  # the beam's own imbalance, N m (reported)
    rms_residual: float  # N m
    moments: tuple[Moment, ...] = ()

    @property
    def error(self) -> float:
        """How much more torque the shaft delivers than commanded (a fraction)."""
        return 1.0 / self.ratio - 1.0

    def summary(self) -> str:
        return (
            f"torque ratio (reported / m2 g x) = {self.ratio:.4f} +- {self.uncertainty:.4f}: "
            f"the shaft delivers {1 / self.ratio:.3f} x the torque commanded "
            f"({100 * self.error:+.1f} %); "
            f"beam imbalance {1e3 * self.offset:+.2f} mN m, RMS residual "
            f"{1e3 * self.rms_residual:.3f} mN m over {len(self.moments)} positions"
        )

    def save(self, path: str | Path, source: str, tolerance: float | None = None) -> None:
        """Store the ratio as ``[torque]`` with ``tolerance`` (default: the one already
        there, else :data:`DEFAULT_TOLERANCE`)."""
        old = tomlio.read_table(path, "torque")
        if tolerance is None:
            tolerance = old.get("tolerance", DEFAULT_TOLERANCE)
        values = {
            "ratio": self.ratio,
            "ratio_uncertainty": self.uncertainty,
            "offset": self.offset,
            "tolerance": tolerance,
            "source": source,
            "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        }
        tomlio.update_table(path, "torque", values)


def fit_torque_ratio(moments: Sequence[Moment], m2: float, g: float) -> TorqueRatio:
    """Line fit of the reported torque over the expected static moment ``m2 g x``."""
    with_ball = [m for m in moments if m.position is not None]
    if len(with_ball) < 2 or any(not math.isfinite(m.x) for m in with_ball):
        raise ValueError("moments: need the ball seen at two positions at least")
    expected = np.array([0.0 if m.position is None else m2 * g * m.x for m in moments])
    reported = np.array([m.torque for m in moments])
    if np.ptp(expected) < 1e-3:
        raise ValueError("moments: the positions are too close together (spread them out)")
    A = np.column_stack([expected, np.ones_like(expected)])
    (ratio, offset), *_ = np.linalg.lstsq(A, reported, rcond=None)
    resid = reported - A @ np.array([ratio, offset])
    dof = len(reported) - 2
    sigma2 = float(resid @ resid) / dof if dof > 0 else 0.0
    # the points' own noise, for a line through (nearly) exact points
    sigma2 = max(sigma2, float(np.mean([m.torque_sem**2 for m in moments])))
    var = sigma2 * np.linalg.inv(A.T @ A)[0, 0]
    return TorqueRatio(
        ratio=float(ratio),
        uncertainty=float(math.sqrt(var)),
        offset=float(offset),
        rms_residual=float(np.sqrt(np.mean(resid**2))),
        moments=tuple(moments),
    )


@dataclass(frozen=True)
class TorqueCheck:
    """The stored ratio and the teacher's tolerance, from a rig config's ``[torque]``."""

    ratio: float
    tolerance: float = DEFAULT_TOLERANCE
    path: str = ""  # the rig config it came from (for the message)

    def __post_init__(self) -> None:
        for name, low, high in (("ratio", 0.2, 5.0), ("tolerance", 0.0, 1.0)):
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if not (ok and low < value <= high):
                raise ValueError(f"torque.{name}: must be > {low:g} and <= {high:g}, got {value!r}")

    @classmethod
    def from_table(cls, table: dict[str, Any], path: str = "") -> TorqueCheck:
        if "ratio" not in table:
            raise ValueError("torque.ratio: missing (run flyingball identify-torque --save)")
        return cls(table["ratio"], table.get("tolerance", DEFAULT_TOLERANCE), path)

    @property
    def error(self) -> float:
        return 1.0 / self.ratio - 1.0

    def refusal(self) -> str:
        """Why torque-commanding modes cannot run, "" if the ratio is within tolerance."""
        if abs(self.error) <= self.tolerance + 1e-12:
            return ""
        config = f" --rig {self.path} --save {self.path}" if self.path else " --save"
        return (
            f"torque.ratio: torque constant off by {100 * self.error:+.0f} % (tolerance "
            f"{100 * self.tolerance:.0f} %; the motor reports {self.ratio:.3f} of the static "
            f"torque the ball needs): run flyingball identify-torque{config}, or fix the "
            "motor's torque constant"
        )


def commands_torque(mode: str, pipeline: str, request: dict[str, Any]) -> bool:
    """Whether ``mode``, requested with ``request``'s arguments under ``pipeline``,
    commands the motor's torque through a model: throw and revolve, balance with the
    LQR pipeline, balance_round with its LQR controllers (its PID is the thesis's)."""
    if mode in TORQUE_MODES:
        return True
    if mode == "balance":
        return pipeline == "lqr"
    return mode == "balance_round" and request.get("controller", "lqr") != "pid"


def torque_modes(pipeline: str, modes: Iterable[str]) -> list[str]:
    """The modes among ``modes`` that :func:`commands_torque` (by default arguments)."""
    return [m for m in modes if commands_torque(m, pipeline, {})]
