"""How the beam maps onto its moteus controller and the limits the driver enforces: the
``[motor]`` table of a rig config. Plain data (no moteus import), so the simulated rig
takes its command limits from the same defaults as the real motor.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from server import tomlio
from server.rig_io import CommandLimits

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class MotorConfig:
    """How our beam maps onto the moteus controller, and the limits the driver enforces.

    ``theta = direction * (motor_angle - zero_offset)`` where ``motor_angle`` is the
    controller's position in rad. ``moteus_kp`` / ``moteus_kd`` must equal the
    controller's ``servo.pid_position.kp`` / ``kd`` (moteus units): the driver turns SI
    position-mode gains into ``kp_scale`` / ``kd_scale`` with them.
    """

    controller_id: int = 1  # CAN id of the moteus controller
    direction: int = 1  # +1: motor positive = beam counter-clockwise; -1: reversed
    zero_offset: float = 0.0  # motor angle with the beam level, rad
    watchdog_timeout: float = 0.05  # s; the controller enters TIMEOUT after this silence
    reply_timeout: float = 0.05  # s; no reply within this is a CAN timeout
    torque_limit: float = 1.0  # largest torque the driver commands, N m
    angle_min: float = -3.5  # beam angle limits, rad (outside: stop and fault)
    angle_max: float = 3.5
    velocity_limit: float = 50.0  # |theta_dot| limit, rad/s (above: stop and fault)
    # servo.pid_position.kp/kd as docs/motor.md sets them: kp_max = 6.4 N m/rad holds the
    # default cascade's position-mode kp (4.1 N m/rad); kd/kp = 0.5 s keeps kd_scale <=
    # kp_scale (moteus's rule) for every angle_kp >= 2 1/s
    moteus_kp: float = 40.0  # servo.pid_position.kp, N m per revolution
    moteus_kd: float = 20.0  # servo.pid_position.kd, N m s per revolution

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("controller_id", "direction"):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"MotorConfig.{f.name}: expected an integer, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"MotorConfig.{f.name}: expected a number, got {value!r}")
            if f.name == "direction":
                if value not in (-1, 1):
                    raise ValueError(f"MotorConfig.direction: must be +1 or -1, got {value!r}")
                continue
            low, high, unit = _BOUNDS[f.name]
            if not (math.isfinite(value) and low <= value <= high) or (
                f.name in _POSITIVE and value <= 0
            ):
                lo = "> 0" if f.name in _POSITIVE else f">= {low:g}"
                raise ValueError(
                    f"MotorConfig.{f.name}: must be {lo} and <= {high:g} {unit}, got {value!r}"
                )
        if self.angle_min >= self.angle_max:
            raise ValueError(
                f"MotorConfig.angle_min: must be below angle_max = {self.angle_max:g} rad, "
                f"got {self.angle_min!r}"
            )

    def command_limits(self) -> CommandLimits:
        """What one command may ask of this motor (the Rig contract's limits)."""
        return CommandLimits(
            position_min=self.angle_min, position_max=self.angle_max,
            kp_max=self.kp_max, kd_max=self.kd_max,
            kp_source=f"servo.pid_position.kp = {self.moteus_kp:g} N m/rev",
            kd_source=f"servo.pid_position.kd = {self.moteus_kd:g} N m s/rev",
        )  # fmt: skip

    @property
    def kp_max(self) -> float:
        """Largest SI position gain the controller's configured kp allows, N m/rad."""
        return self.moteus_kp / TWO_PI

    @property
    def kd_max(self) -> float:
        """Largest SI damping gain the controller's configured kd allows, N m s/rad."""
        return self.moteus_kd / TWO_PI

    def limit_error(self, theta: float, theta_dot: float) -> str:
        """Why a reading breaks the angle or velocity limit ("" when it does not)."""
        if not self.angle_min <= theta <= self.angle_max:
            return (
                f"beam angle {theta:.3f} rad outside the limits "
                f"[{self.angle_min:g}, {self.angle_max:g}] rad"
            )
        if abs(theta_dot) > self.velocity_limit:
            return (
                f"beam velocity {theta_dot:.2f} rad/s beyond the limit "
                f"{self.velocity_limit:g} rad/s"
            )
        return ""

    def replace(self, **changes: Any) -> MotorConfig:
        """A copy with some fields changed (validated like the constructor)."""
        _check_keys(changes)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, int | float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MotorConfig:
        """Build from a mapping; unknown keys and bad values raise ``ValueError``."""
        _check_keys(data)
        return cls(**data)

    @classmethod
    def load(cls, path: str | Path) -> MotorConfig:
        """Read the ``[motor]`` table of a rig config TOML (defaults if it has none)."""
        return cls.from_dict(tomlio.read_table(path, "motor"))

    def save(self, path: str | Path) -> None:
        """Write the ``[motor]`` table into the rig config, keeping its other tables."""
        tomlio.update_table(path, "motor", self.to_dict())


#: field -> (low, high, unit); fields in _POSITIVE must also be > 0.
_BOUNDS: dict[str, tuple[float, float, str]] = {
    "controller_id": (1, 126, ""),
    "zero_offset": (-1e4, 1e4, "rad"),
    "watchdog_timeout": (0.0, 10.0, "s"),
    "reply_timeout": (0.0, 1.0, "s"),
    "torque_limit": (0.0, 5.0, "N m"),
    "angle_min": (-1e4, 1e4, "rad"),
    "angle_max": (-1e4, 1e4, "rad"),
    "velocity_limit": (0.0, 500.0, "rad/s"),
    "moteus_kp": (0.0, 1000.0, "N m/rev"),
    "moteus_kd": (0.0, 100.0, "N m s/rev"),
}
_POSITIVE = {
    "watchdog_timeout", "reply_timeout", "torque_limit", "velocity_limit", "moteus_kp",
    "moteus_kd",
}  # fmt: skip


def _check_keys(data: Mapping[str, Any]) -> None:
    known = {f.name for f in fields(MotorConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"MotorConfig: unknown field(s) {unknown}; known: {sorted(known)}")
