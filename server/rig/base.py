"""The ``Rig`` interface and the values that cross it, in SI units.

Timing contract (every rig keeps it; the loop relies on it): at tick ``k`` the loop
calls ``read(t_k)``, which returns the encoder at ``t_k`` and the newest camera
measurement that has *arrived* by ``t_k`` (its ``t_capture`` is the exposure time,
earlier by the camera latency); the loop then calls ``command(cmd_k)``, which acts on the
beam from ``t_k`` plus the actuator's command latency, and ``advance(t_{k+1})``, which
lets the world run to the next tick (a simulated rig steps its physics there; hardware
returns at once). So the command computed at tick ``k`` first shows in the encoder read
at tick ``k + 1`` and in a camera frame captured after ``t_k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from sim.sensors import Frame

NAN = math.nan


#: One processed camera frame: where the ball was at exposure time (``seq``,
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


@runtime_checkable
class Rig(Protocol):
    """The world as the loop sees it: a simulated, emulated or real ball-and-beam."""

    kind: str  # "sim", "emulated" or "hardware"

    def read(self, t: float) -> RigReading: ...

    def command(self, cmd: MotorCommand) -> None: ...

    def advance(self, t: float) -> None: ...

    def safe_stop(self) -> None:
        """Motor to its safe state (stop); must not raise."""
        ...

    def close(self) -> None: ...


class RigFault(RuntimeError):
    """The rig cannot go on (motor fault, CAN timeout, camera gone); names the cause."""
