"""The loop's whole delay, camera to command, measured on a rig (thesis section 7.3).

The thesis deflected the beam by hand and timed the first angle change on the encoder
against the controller's first reaction: 90 ms. Here the motor makes the moves: with
the ball resting near the middle of the level beam, position-mode steps of
:data:`STEP` rad up, back, down and back (a doublet: the ball gains no net speed and
stays on the beam). For each move:

- the encoder says when the move became visible: the ball's predicted extra
  displacement in the camera's view (the beam turning the ball with it, ``-R sin``,
  plus the rolling the tilt starts) reaches :data:`MIN_SHIFT` (or 4 sigma of the
  camera's noise); the encoder sees the beam at every tick, at once;
- the camera says when it saw it: the first frame whose ball position leaves the
  extrapolation of the frames before the move by as much, in the move's direction;
- the loop reacts at its first tick after that frame arrives.

``whole`` is the mean from the encoder's moment to that tick: exposure, readout,
detection, the wait for the next exposure (half a frame period on average) and the wait
for the next tick, everything a controller waits for. ``latency`` is the part before
the frame's arrival less half a frame period: the exposure-to-arrival delay the camera's
reaction implies. It should match the frames' own stamps (``t_available - t_capture``),
which the delay-compensating estimators rely on; ``stamp_error`` is the difference.
:class:`DelayProbe` is a loop core (``period``, ``t_next``, ``tick``, ``safe_stop``), so
it runs on the virtual clock for the emulated rig and in real time for the hardware.

``flyingball check-rig --write`` stores the figures as the rig config's ``[loop_delay]``
(:func:`save_loop_delay`): ``flyingball run --config`` then simulates the camera at the
rig's latency and frame period (:func:`measured_delay`, exercise 7), the emulated rig of
that config delays its frames by it, and the camera gets the ``[camera_source]`` setting
that makes its capture stamps agree with the measurement (:func:`stamp_correction`),
the stamps the estimators compensate with: an OpenCV camera, which has no stamps of its
own, its ``latency``; picamera2, whose sensor stamps can be off by the driver's
pipeline, its ``stamp_offset``.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from server import tomlio
from server.rig.base import Rig
from server.rig_io import CameraMeasurement, MotorCommand
from sim import Params
from sim.model import Dynamics

if TYPE_CHECKING:
    from server.rig.config import CameraSourceConfig, RigConfig

#: Size of each move, rad.
STEP = 0.06
#: Time at each target, s: long enough for the beam to settle and for three frames
#: before the next move (the extrapolation's base).
SEGMENT = 0.25
#: Level hold before the first move, s.
SETTLE = 0.6
#: The largest camera latency looked for, s.
MAX_LATENCY = 0.25
#: Each this long part of the record fits its own ball start (position, speed and a
#: level error's pull), so the model's small errors do not add up over the record, s.
WINDOW = 1.0
#: The check's gentle position gains (N m/rad, N m s/rad) and torque bound (N m).
KP, KD, MAX_TORQUE = 0.8, 0.08, 0.05
#: A slow centring of the ball under the moves (rad/m, rad s/m from the camera's d):
#: on a low-friction ball the moves alone roll it off the end. The measurement reads
#: the beam's angle from the encoder, whatever moved it.
CENTRE_KP, CENTRE_KD = 1.0, 0.6
#: Largest beam angle the check asks for, rad.
MAX_ANGLE = 0.15
#: The rig config's table of the measurement, and how it was made (stored with it).
TABLE = "loop_delay"
METHOD = (
    "flyingball check-rig: position-mode beam doublets under the ball at rest, the ball's "
    "image timed against the encoder with the flat face's equations of motion"
)


@dataclass(frozen=True)
class LoopDelay:
    """What the moves showed: the camera's delay and the whole loop's."""

    latency: float  # exposure to arrival, from the ball's image against the encoder, s
    frame_period: float  # measured, s
    wait: float  # mean arrival to the tick that uses the frame, s
    stamped_latency: float  # mean t_available - t_capture of the frames, s
    rms: float  # RMS of the ball's x against the encoder's prediction at ``latency``, m
    frames: int

    @property
    def whole(self) -> float:
        """Mean delay from a change on the rig to the command that answers it, s: the
        camera's latency, half a frame period (a change waits that long on average
        for the next exposure) and the wait for the next tick."""
        return self.latency + self.frame_period / 2 + self.wait

    @property
    def stamp_error(self) -> float:
        """Stamped minus measured latency, s: how far the frames' capture times are off
        (the measurements are stamped at their exposure's middle, where the blur is)."""
        return self.stamped_latency - self.latency

    def line(self) -> str:
        return (
            f"camera to command {1e3 * self.whole:.0f} ms on average (camera latency "
            f"{1e3 * self.latency:.0f} ms, stamped {1e3 * self.stamped_latency:.0f} ms; frames "
            f"every {1e3 * self.frame_period:.0f} ms; {1e3 * self.wait:.1f} ms to the next tick; "
            f"fit RMS {1e3 * self.rms:.2f} mm over {self.frames} frames)"
        )


class DelayProbe:
    """A loop core that moves the beam, logs the encoder and the frames, and measures."""

    def __init__(self, rig: Rig, params: Params, period: float = 0.005, doublets: int = 6):
        if not 1 <= doublets <= 20:
            raise ValueError(f"doublets: must be within [1, 20], got {doublets!r}")
        self.rig, self.period = rig, period
        self.t_next = 0.0
        # the ball's x in the view after a move from rest, small angles, top face: the
        # beam turns its centre by -R dsin(theta), the ball rolls back by m12/m22 dtheta
        # (its inertia: the two nearly cancel) and the tilt rolls it by -m2 g/m22 times
        # dsin(theta) integrated twice (sim.model's flat-face equations)
        k = Dynamics(params).constants(0)
        self._height, self._couple, self._roll = k.R, k.m12c / k.m22, k.m2 * k.g / k.m22
        self._damping = k.b2 * k.e * k.e / k.m22  # the ball's rolling friction, 1/s
        targets: list[float] = []
        for k in range(doublets):  # alternate doublets: the ball's drift cancels too
            s = STEP if k % 2 == 0 else -STEP
            targets += [s, 0.0, -s, 0.0]
        self._moves = [(SETTLE + i * SEGMENT, target) for i, target in enumerate(targets)]
        self.duration = SETTLE + len(targets) * SEGMENT + SEGMENT
        self._t0: float | None = None
        self._ticks: list[tuple[float, float, float]] = []  # (t, theta, theta_dot)
        self._frames: list[CameraMeasurement] = []
        self._seq = -1
        self._d = self._v = 0.0  # the ball's d and speed from the newest frames, m, m/s
        self._last: tuple[float, float] | None = None  # (t_capture, d) of the last frame

    @property
    def done(self) -> bool:
        return self._t0 is not None and self.t_next - self._t0 >= self.duration

    def target(self, t: float) -> float:
        """The beam angle asked for at ``t`` s after the start, rad."""
        aim = 0.0
        for start, value in self._moves:
            if t >= start:
                aim = value
        return aim

    def tick(self, t: float) -> dict[str, float]:
        if self._t0 is None:
            self._t0 = t
        r = self.rig.read(t)
        self._ticks.append((t, r.theta, r.theta_dot))
        cam = r.camera
        if cam is not None and cam.seq != self._seq:
            self._seq = cam.seq
            self._frames.append(cam)
            if cam.found:
                self._centre(cam, r.theta)
        aim = self.target(t - self._t0) + CENTRE_KP * self._d + CENTRE_KD * self._v
        aim = min(max(aim, -MAX_ANGLE), MAX_ANGLE)
        self.rig.command(MotorCommand(position=aim, kp=KP, kd=KD, max_torque=MAX_TORQUE))
        self.rig.advance(t + self.period)
        self.t_next = t + self.period
        return {"t": t, "theta": r.theta, "theta_ref": aim}

    def _centre(self, cam: CameraMeasurement, theta: float) -> None:
        """The ball's d on the beam from a frame (the encoder's angle now: close enough
        for centring) and its speed from the previous frame."""
        d = cam.x * math.cos(theta) + cam.y * math.sin(theta)
        if self._last is not None and cam.t_capture > self._last[0]:
            self._v = (d - self._last[1]) / (cam.t_capture - self._last[0])
        self._last = (cam.t_capture, d)
        self._d = d

    def safe_stop(self, reason: str = "") -> None:
        self.rig.safe_stop()

    def result(self) -> LoopDelay:
        """The measurement from what was logged (see the module docstring)."""
        t_enc, theta, omega = (np.array(a) for a in zip(*self._ticks, strict=True))
        frames = [f for f in self._frames if f.found]
        if len(frames) < 10:
            raise ValueError(
                f"camera: {len(frames)} frames with the ball (at least 10 needed); put the "
                "ball on the middle of the beam"
            )
        arrive = np.array([f.t_available for f in frames])
        x = np.array([f.x for f in frames])
        stamped = float(np.mean([f.t_available - f.t_capture for f in frames]))
        period = float(np.median(np.diff([f.t_capture for f in self._frames])))
        grid = np.arange(0.0, MAX_LATENCY + 1e-9, 0.001)
        pushed = self._pushed(theta, omega)
        cost = np.array([self._misfit(t_enc, theta, pushed, arrive, x, lat) for lat in grid])
        best = int(np.argmin(cost))
        latency = float(grid[best])
        if 0 < best < len(grid) - 1:  # the parabola through the three lowest points
            c0, c1, c2 = cost[best - 1 : best + 2]
            curve = c0 - 2 * c1 + c2
            if curve > 0:
                latency += 0.001 * 0.5 * (c0 - c2) / curve
        k = np.searchsorted(t_enc, arrive - 1e-9)
        inside = k < len(t_enc)
        wait = float(np.mean(t_enc[k[inside]] - arrive[inside]))  # arrival to reacting tick
        rms = float(np.sqrt(cost[best] / len(x)))
        return LoopDelay(latency, period, wait, stamped, rms, len(frames))

    def _pushed(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """The ball's d at each tick from rest at 0 as the beam's moves push it, m: the
        flat face's equation (sim.model) for small angles, ``d'' = (m12 theta'' - m2 g
        dsin(theta)) / m22 - damping d'``, stepped exactly over each tick."""
        dt, beta = self.period, self._damping
        decay = math.exp(-beta * dt)
        gain = (1.0 - decay) / beta if beta > 0 else dt
        s = np.sin(theta) - math.sin(theta[0])
        out = np.empty(len(theta))
        d = v = 0.0
        for k in range(len(theta)):
            out[k] = d
            v_next = v * decay - gain * self._roll * s[k]
            if k + 1 < len(theta):
                v_next += self._couple * (omega[k + 1] - omega[k])
            d += 0.5 * dt * (v + v_next)
            v = v_next
        return out

    def _misfit(
        self,
        t_enc: np.ndarray,
        theta: np.ndarray,
        pushed: np.ndarray,
        arrive: np.ndarray,
        x: np.ndarray,
        lat: float,
    ) -> float:
        """Sum of squares of the frames' ball x against the encoder's prediction, were
        the frames exposed ``lat`` s before they arrived. Per :data:`WINDOW` of the
        record the ball's own start (position, speed, a level error's pull) is fitted."""
        t_exp = arrive - lat
        keep = (t_exp >= t_enc[0]) & (t_exp <= t_enc[-1])
        te, xs = t_exp[keep], x[keep]
        th = np.interp(te, t_enc, theta)
        cos = np.cos(th)
        rhs = xs + self._height * np.sin(th) - np.interp(te, t_enc, pushed) * cos
        beta = max(self._damping, 1e-6)
        window = np.floor((te - t_enc[0]) / WINDOW).astype(int)
        cols = []
        for w in np.unique(window):
            on = window == w
            tau = np.where(on, te - t_enc[0] - w * WINDOW, 0.0)
            coast = (1.0 - np.exp(-beta * tau)) / beta  # from a start speed
            cols += [on * cos, coast * cos, (tau - coast) / beta * cos]  # and a pull
        A = np.column_stack(cols)
        coef, *_ = np.linalg.lstsq(A, rhs, rcond=None)
        return float(np.sum((A @ coef - rhs) ** 2)) * len(x) / max(len(xs), 1)


#: per camera kind: the ``[camera_source]`` key that moves its capture stamps, and the
#: sign of its effect on them (an OpenCV frame is stamped ``latency`` before its grab;
#: picamera2's at the sensor's exposure start plus ``stamp_offset``)
STAMP_KEYS = {"opencv": ("latency", -1.0), "picamera2": ("stamp_offset", 1.0)}


def stamp_correction(camera: CameraSourceConfig, result: LoopDelay) -> dict[str, float]:
    """The ``[camera_source]`` setting that makes ``camera``'s capture stamps agree with
    ``result``: the one it ran with moved by the stamps' error, within the key's range
    (the detection's time is in the stamps, not in it); empty for a video file, whose
    stamps are the recording's."""
    if camera.kind not in STAMP_KEYS:
        return {}
    key, sign = STAMP_KEYS[camera.kind]
    low, high = camera.key_range(key)
    value = camera.options.get(key, 0.0) + sign * result.stamp_error  # stamps early: later
    return {key: round(min(max(value, low), high), 4)}


def save_loop_delay(
    path: str | Path, result: LoopDelay, source: str, camera: CameraSourceConfig
) -> None:
    """Store ``result`` as the rig config's ``[loop_delay]`` with its date, ``source``
    (hardware or emulated) and method, and ``camera``'s :func:`stamp_correction` in
    ``[camera_source]`` (the other keys and tables stay as written)."""
    if correction := stamp_correction(camera, result):
        tomlio.update_table(
            path, "camera_source", tomlio.read_table(path, "camera_source") | correction
        )
    values: dict[str, Any] = {
        "latency": round(result.latency, 4),
        "frame_period": round(result.frame_period, 5),
        "whole": round(result.whole, 4),
        "wait": round(result.wait, 4),
        "stamped_latency": round(result.stamped_latency, 4),
        "rms": round(result.rms, 6),
        "frames": result.frames,
        "source": source,
        "method": METHOD,
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    tomlio.update_table(path, TABLE, values)


def measured_delay(config: RigConfig) -> dict[str, float]:
    """The simulated camera's settings (``--set`` keys) at a rig config's measured delay;
    empty when check-rig has not written one."""
    record = config.loop_delay
    if record is None:
        return {}
    return {"sensor.latency": record["latency"], "sensor.frame_period": record["frame_period"]}
