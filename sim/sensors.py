"""Sensor and actuator models of the simulated rig.

- :class:`CameraSensor`: frames every ``frame_period`` seconds; each measures the ball
  centre at its capture time with Gaussian position noise, projects it through the
  camera homography and quantizes it to ``quantization`` pixels (the centroid's
  resolution), and reaches the loop ``latency`` seconds later; a fraction
  ``drop_rate`` of frames never arrives; a ball off the rig is "not found".
- :class:`Encoder`: the motor's angle quantized to the encoder's counts, and its rate.
- :class:`Actuator`: the motor controller: torque mode or moteus-like position mode
  (``kp (position - theta) + kd (velocity - theta_dot) + torque``) evaluated at every
  physics sub-step, the torque limit, and a command latency.

All randomness comes from one seeded ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from sim.camera import CameraModel


@dataclass(frozen=True)
class SensorSettings:
    """Every knob of the simulated sensors and actuator (SI units)."""

    frame_period: float = 0.03  # s between camera frames (thesis: 30 ms)
    latency: float = 0.03  # s from exposure to the measurement reaching the loop
    noise: float = 0.00025  # standard deviation of the ball position, m (+-0.5 mm seen)
    drop_rate: float = 0.0  # fraction of frames lost
    quantization: float = 0.1  # centroid resolution, px (0: none)
    encoder_counts: int = 16384  # encoder counts per revolution
    command_latency: float = 0.0005  # s from a command to its effect (CAN round trip)
    torque_limit: float = 1.0  # the controller's torque limit, N m

    def __post_init__(self) -> None:
        limits = {
            "frame_period": (1e-3, 1.0),
            "latency": (0.0, 1.0),
            "noise": (0.0, 0.05),
            "drop_rate": (0.0, 0.99),
            "quantization": (0.0, 10.0),
            "encoder_counts": (16, 1 << 24),
            "command_latency": (0.0, 0.1),
            "torque_limit": (0.0, 10.0),
        }
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = limits[f.name]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"sensor.{f.name}: must be a number, got {value!r}")
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"sensor.{f.name}: must be within [{lo:g}, {hi:g}], got {value!r}")

    def replace(self, **changes: Any) -> SensorSettings:
        unknown = sorted(set(changes) - {f.name for f in fields(self)})
        if unknown:
            raise ValueError(f"sensor: unknown setting(s) {', '.join(unknown)}")
        return replace(self, **changes)


@dataclass(frozen=True)
class Frame:
    """A processed camera frame: the ball's position at exposure time, or not found.

    ``seq`` counts frames (also those without the ball); ``t_capture`` is the exposure
    time and ``t_available`` when the measurement reached the loop (s, loop clock);
    ``x, y`` are world coordinates at the pivot (m), ``u, v`` pixels; NaN if not found.
    """

    seq: int
    t_capture: float
    t_available: float
    found: bool
    x: float = math.nan
    y: float = math.nan
    u: float = math.nan
    v: float = math.nan


class CameraSensor:
    """The camera + detector as a measurement model (no images; see sim.render for those)."""

    def __init__(
        self,
        settings: SensorSettings,
        rng: np.random.Generator,
        camera: CameraModel | None = None,
        t0: float = 0.0,
    ) -> None:
        self.settings = settings
        self.rng = rng
        self.camera = camera or CameraModel.default()
        self.next_capture = t0
        self.seq = 0
        self._in_transit: deque[Frame] = deque()
        self.newest: Frame | None = None

    def reconfigure(self, settings: SensorSettings) -> None:
        """Change settings; frames already in transit keep their arrival times."""
        self.settings = settings

    def discard(self) -> None:
        """Forget every frame exposed so far (the simulated world was reset): the next
        frame read is one exposed after now; the sequence numbers go on."""
        self._in_transit.clear()
        self.newest = None

    def due(self, t: float) -> bool:
        """A frame is to be captured at or before ``t``."""
        return self.next_capture <= t + 1e-12

    def capture(self, t: float, ball_xy: tuple[float, float] | None) -> None:
        """Expose a frame at ``t`` with the ball at ``ball_xy`` (world, m) or not in view."""
        s = self.settings
        self.next_capture += s.frame_period
        seq = self.seq
        self.seq += 1
        if s.drop_rate and self.rng.random() < s.drop_rate:
            return
        t_av = t + s.latency
        if ball_xy is None or not all(map(math.isfinite, ball_xy)):
            self._in_transit.append(Frame(seq, t, t_av, False))
            return
        x, y = ball_xy
        if s.noise:
            x += s.noise * self.rng.standard_normal()
            y += s.noise * self.rng.standard_normal()
        u, v = self.camera.world_to_pixel(x, y)
        if s.quantization:
            q = s.quantization
            u, v = round(u / q) * q, round(v / q) * q
        inside = -0.5 <= u <= self.camera.width - 0.5 and -0.5 <= v <= self.camera.height - 0.5
        if not inside:
            self._in_transit.append(Frame(seq, t, t_av, False))
            return
        xm, ym = self.camera.pixel_to_world(u, v)
        self._in_transit.append(Frame(seq, t, t_av, True, xm, ym, u, v))

    def read(self, t: float) -> Frame | None:
        """The newest frame that has arrived by ``t`` (None before the first)."""
        while self._in_transit and self._in_transit[0].t_available <= t + 1e-12:
            self.newest = self._in_transit.popleft()
        return self.newest


class Encoder:
    """Angle quantized to ``counts`` per revolution; the rate as the controller reports."""

    def __init__(self, counts: int) -> None:
        self.step = 2 * math.pi / counts

    def read(self, theta: float, theta_dot: float) -> tuple[float, float]:
        return round(theta / self.step) * self.step, theta_dot


class Actuator:
    """Motor controller model: delayed commands, torque or position mode, torque limit.

    A command is any object with the attributes of ``server.rig_io.MotorCommand``
    (``torque, position, velocity, kp, kd, max_torque, stop``).
    """

    def __init__(self, settings: SensorSettings) -> None:
        self.settings = settings
        self._pending: deque[tuple[float, Any]] = deque()
        self.active: Any = None

    def command(self, t: float, cmd: Any) -> None:
        self._pending.append((t + self.settings.command_latency, cmd))

    def torque(self, t: float, theta: float, theta_dot: float) -> float:
        """Torque on the beam at ``t`` (N m) for the beam's current angle and rate."""
        while self._pending and self._pending[0][0] <= t + 1e-12:
            self.active = self._pending.popleft()[1]
        cmd = self.active
        if cmd is None or cmd.stop:
            return 0.0
        tau = cmd.torque
        if cmd.position is not None:
            tau += cmd.kp * (cmd.position - theta) + cmd.kd * (cmd.velocity - theta_dot)
        lim = min(self.settings.torque_limit, cmd.max_torque)
        return min(max(tau, -lim), lim)

    def next_change(self) -> float:
        """Time the next pending command takes effect (inf if none)."""
        return self._pending[0][0] if self._pending else math.inf
