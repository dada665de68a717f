"""The ``Rig`` interface (the values that cross it are in :mod:`server.rig_io`, SI units).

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

from typing import Protocol, runtime_checkable

from server.rig_io import CommandLimits, MotorCommand, RigReading


@runtime_checkable
class Rig(Protocol):
    """The world as the loop sees it: a simulated, emulated or real ball-and-beam."""

    kind: str  # "sim", "emulated" or "hardware"
    limits: CommandLimits  # what one command may ask of this rig's motor (checked by the loop)

    def read(self, t: float) -> RigReading: ...

    def command(self, cmd: MotorCommand) -> None: ...

    def advance(self, t: float) -> None: ...

    def safe_stop(self) -> None:
        """Motor to its safe state (stop); must not raise."""
        ...

    def close(self) -> None: ...


class RigFault(RuntimeError):
    """The rig cannot go on (motor fault, CAN timeout, camera gone); names the cause."""
