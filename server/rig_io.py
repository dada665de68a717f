"""The values that cross the rig seam: what the loop reads from a rig (:class:`RigReading`),
what it commands (:class:`MotorCommand`) and what a rig's motor accepts
(:class:`CommandLimits`).

A neutral module: control (:mod:`server.control`) and the rigs (:mod:`server.rig`) both
import it, neither imports the other for these types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.sensors import Frame

NAN = math.nan

#: One processed camera frame: where the ball was at exposure time (the exposure's
#: middle on the rig's camera: :meth:`server.rig.hardware.HardwareRig.ingest`; ``seq``,
#: ``t_capture``, ``t_available``, ``found``, world ``x, y`` in m, pixel ``u, v``). The
#: simulated sensor model produces the same record, so it is defined once, in sim.
CameraMeasurement = Frame


@dataclass(frozen=True)
class RigReading:
    """What the loop learns from the rig at one tick."""

    t: float
    theta: float  # beam angle from the encoder, rad (0 = level, counter-clockwise +)
    theta_dot: float  # rad/s
    torque: float  # torque the motor reports (or the model applies), N m
    camera: CameraMeasurement | None  # newest measurement, None before the first frame
    motor_ok: bool = True
    fault: str = ""  # name of the motor fault or timeout when not motor_ok
    temperature: float = NAN  # motor controller temperature, deg C


@dataclass(frozen=True)
class MotorCommand:
    """A torque command, or moteus-style position mode when ``position`` is set.

    Position mode applies ``kp (position - theta) + kd (velocity - theta_dot) + torque``
    inside the motor controller, limited to ``max_torque``.
    """

    torque: float = 0.0  # feed-forward torque, N m
    position: float | None = None  # beam angle target, rad (None: pure torque mode)
    velocity: float = 0.0  # velocity target for position mode, rad/s
    kp: float = 0.0  # N m/rad
    kd: float = 0.0  # N m s/rad
    max_torque: float = math.inf  # N m
    stop: bool = False  # True: motor off (moteus stop mode); everything else ignored


class CommandRefused(ValueError):
    """A command the rig's motor would not take; ``field`` names the command's field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"MotorCommand.{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class CommandLimits:
    """What one motor command may ask of a rig: part of the Rig contract.

    The loop checks every command against its rig's limits before the rig sees it, the
    same way on every rig, so the simulation refuses what the hardware would refuse.
    Torque beyond the motor's limit is not refused: every rig clips it. ``kp_source``
    and ``kd_source`` say where the gain limits come from (the motor controller's
    configuration), for the messages.
    """

    position_min: float  # rad
    position_max: float  # rad
    kp_max: float  # N m/rad
    kd_max: float  # N m s/rad
    kd_within_kp: bool = True  # moteus clips kd_scale to kp_scale: kd/kd_max <= kp/kp_max
    kp_source: str = ""
    kd_source: str = ""

    def check(self, cmd: MotorCommand) -> None:
        """Raise :class:`CommandRefused` naming the field if the motor would not take ``cmd``."""
        if cmd.stop:
            return
        for name in ("torque", "velocity", "kp", "kd"):
            if not math.isfinite(getattr(cmd, name)):
                raise CommandRefused(name, f"must be finite, got {getattr(cmd, name)!r}")
        if not cmd.max_torque > 0:
            raise CommandRefused("max_torque", f"must be > 0 N m, got {cmd.max_torque!r}")
        if cmd.position is None:
            return
        if not (
            math.isfinite(cmd.position) and self.position_min <= cmd.position <= self.position_max
        ):
            raise CommandRefused(
                "position",
                f"must be within [{self.position_min:g}, {self.position_max:g}] rad, "
                f"got {cmd.position!r}",
            )
        for name, high, source, unit in (
            ("kp", self.kp_max, self.kp_source, "N m/rad"),
            ("kd", self.kd_max, self.kd_source, "N m s/rad"),
        ):
            value = getattr(cmd, name)
            if not 0.0 <= value <= high:
                why = f" ({source})" if source else ""
                raise CommandRefused(
                    name, f"must be within [0, {high:.4g}] {unit}{why}, got {value!r}"
                )
        if self.kd_within_kp and cmd.kd / self.kd_max > cmd.kp / self.kp_max:
            kd_high = cmd.kp / self.kp_max * self.kd_max
            raise CommandRefused(
                "kd",
                f"moteus limits kd_scale to kp_scale, so kd must be <= {kd_high:.4g} N m s/rad "
                f"for kp = {cmd.kp:g} (raise servo.pid_position.kd), got {cmd.kd!r}",
            )
