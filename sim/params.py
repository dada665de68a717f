"""Physical parameters of the rig (SI units), with validation and TOML input/output.

Field names follow the thesis's symbols (Table 2.1, eq. 4.1, 4.3, 5.2). The default
set, :meth:`Params.thesis`, also carries the fine-tuned frictions that the thesis used
for its linearized matrices (5.14) and (5.22) but did not print; see :data:`TUNED_B1`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

#: Identified motor friction (4.3), N m s/rad, and ball friction (4.1), N m s/rad.
IDENTIFIED_B1 = 15.893e-4
IDENTIFIED_B2 = 2.574e-6

#: The frictions behind the printed matrices (5.14) and (5.22). The thesis says it
#: "fine-tuned" b1 and b2 (section 5.7) without printing the values. Linearizing the
#: thesis's own energies (5.3)-(5.7) and (5.15)-(5.19) with Table 2.1, I1 = 8.860e-4 and
#: I2 = 2/5 m2 r2^2, every entry of A and B that does not involve friction already
#: matches the print within 0.3 %; the four damping entries of each matrix (columns of
#: theta_dot and d_dot / alpha_dot) are linear in (b1, b2), and a least-squares fit of
#: all eight of them gives these two numbers. Fitted on (5.14) alone, (5.22) alone or
#: both, the results agree within 0.2 %, which is the evidence that the thesis used one
#: pair for both modes. ``tests/test_linearize.py`` refits them; ``docs/model.md`` shows
#: the computation.
TUNED_B1 = 3.972e-4
TUNED_B2 = 7.716e-5


@dataclass(frozen=True)
class Params:
    """Rig parameters in SI units (m, kg, s, rad, N m).

    Geometry of the beam: a stadium of two flat faces of length ``d1`` joined by two
    half-round ends of radius ``r1``; the ball of radius ``r2`` rolls around it. The
    ball centre runs on a curve at ``r1 + r2`` from the beam's core segment (the groove
    is ignored by default, as in the thesis's models).
    """

    m1: float = 0.064  # beam mass, kg
    l1: float = 0.204  # beam length, m
    d1: float = 0.1705  # length of a flat face, m
    w1: float = 0.020  # beam width, m
    h1: float = 0.0345  # beam height, m
    r1: float = 0.0173  # radius of the rounded ends, m
    groove: float = 0.003  # groove depth, m
    m2: float = 0.0327  # ball mass, kg
    r2: float = 0.010  # ball radius, m
    h12: float = 0.0243  # height of the ball centre over the beam axis in the groove, m
    g: float = 9.807  # gravitational acceleration, m/s^2
    I1: float = 8.860e-4  # beam + rotor moment of inertia about the pivot, kg m^2
    I2: float = 0.4 * 0.0327 * 0.010**2  # ball moment of inertia, kg m^2
    b1: float = TUNED_B1  # motor viscous friction, N m s/rad
    b2: float = TUNED_B2  # ball rolling friction, N m s/rad
    restitution: float = 0.2  # normal coefficient of restitution at an impact
    bounce_speed: float = 0.05  # below this normal rebound speed (m/s) the ball stays on
    torque_limit: float = 1.0  # largest torque the motor delivers, N m
    rolling_radius: float = 0.0  # effective rolling radius in the groove, m (0: use r2)
    lost_depth: float = 0.12  # a ball in flight this far below the pivot is lost, m
    bilateral: bool = False  # True: the ball cannot lift off (held in the groove)

    @classmethod
    def thesis(cls) -> Params:
        """The default set: Table 2.1, the identified I1 and the tuned frictions."""
        return cls()

    @classmethod
    def identified(cls) -> Params:
        """Table 2.1 with the frictions as identified in chapter 4 (before tuning)."""
        return cls(b1=IDENTIFIED_B1, b2=IDENTIFIED_B2)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise ValueError(f"Params.{f.name}: expected true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"Params.{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"Params.{f.name}: must be finite, got {value!r}")
            low, high, strict = _BOUNDS.get(f.name, (0.0, math.inf, True))
            if (value <= low if strict else value < low) or value > high:
                lo = f"> {low:g}" if strict else f">= {low:g}"
                raise ValueError(f"Params.{f.name}: must be {lo} and <= {high:g}, got {value!r}")
        if self.rolling_radius > self.r2:
            raise ValueError(
                f"Params.rolling_radius: must be <= r2 = {self.r2:g}, got {self.rolling_radius!r}"
            )

    # -- derived quantities -------------------------------------------------------------
    @property
    def R(self) -> float:
        """Distance from the beam's core segment to the ball centre in contact, m."""
        return self.r1 + self.r2

    @property
    def rr(self) -> float:
        """Rolling radius used by the kinematics, m."""
        return self.rolling_radius or self.r2

    # -- input / output -----------------------------------------------------------------
    def replace(self, **changes: Any) -> Params:
        """A copy with some fields changed (validated like the constructor)."""
        _check_keys(changes)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float | bool]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Params:
        """Build from a mapping; unknown keys and bad values raise ``ValueError``."""
        _check_keys(data)
        base = cls.thesis()
        return dataclasses.replace(base, **data)

    @classmethod
    def from_toml(cls, path: str | Path) -> Params:
        """Read a TOML file of ``field = value`` lines (a ``[params]`` table also works)."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from exc
        if set(data) == {"params"} and isinstance(data["params"], dict):
            data = data["params"]
        return cls.from_dict(data)

    def to_toml(self, path: str | Path) -> None:
        lines = ["# Flying Ball and Beam parameters, SI units"]
        for name, value in self.to_dict().items():
            text = ("true" if value else "false") if isinstance(value, bool) else repr(value)
            lines.append(f"{name} = {text}")
        Path(path).write_text("\n".join(lines) + "\n")


#: (low, high, strict-low) per field; fields not listed must be > 0.
_BOUNDS: dict[str, tuple[float, float, bool]] = {
    "groove": (0.0, 0.05, False),
    "h12": (0.0, 1.0, False),
    "b1": (0.0, 10.0, False),
    "b2": (0.0, 10.0, False),
    "restitution": (0.0, 1.0, False),
    "bounce_speed": (0.0, 10.0, False),
    "rolling_radius": (0.0, 1.0, False),
    "g": (0.0, 100.0, False),
}


def _check_keys(data: dict[str, Any]) -> None:
    known = {f.name for f in fields(Params)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(
            f"Params: unknown key(s) {', '.join(unknown)}; "
            f"valid keys are {', '.join(sorted(known))}"
        )
