"""The emulated rig: the unchanged :class:`HardwareRig` with no hardware (``--rig emulated``).

The motor is an :class:`EmulatedMoteus` on its own python-can ``virtual`` channel,
answering the real moteus driver; the camera is a :class:`RenderedCameraSource` that
renders the emulator's plant with :mod:`sim.render`, and the real :class:`BallDetector`
and homography turn frames into measurements. Everything runs in lockstep with the
loop's clock (deterministic for a seed, no camera thread): :meth:`EmulatedRig.advance`
steps the emulator's physics through each frame's exposure, sampling the ball's path
for the motion blur, renders the frame at the exposure's end and hands it to the
HardwareRig when it "arrives", ``latency`` plus a random jitter after the exposure
started. :class:`CameraEffects` holds what makes the camera a real one (by default:
pixel noise, the shake that gives the thesis's +-0.5 mm of d at rest, a 5 ms exposure,
arrival jitter). The emulator's plant is the truth, exposed like
:class:`server.rig.simrig.SimRig` does.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from collections import deque
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from server.rig.camera import Frame, RenderedCameraSource
from server.rig.detect import BallDetector
from server.rig.hardware import HardwareRig
from server.rig.moteus_emu import REPLY_TIMEOUT, EmulatedMoteus
from server.rig.motor import SyncMoteusMotor
from server.rig.motor_config import MotorConfig
from server.rig_io import CameraMeasurement, MotorCommand, RigReading
from sim.camera import CameraModel
from sim.params import Params
from sim.plant import Plant
from sim.sensors import SensorSettings
from sim.state import Event, State

if TYPE_CHECKING:
    from server.rig.config import RigConfig

_EPS = 1e-12
#: Samples of the ball's path over an exposure (the blur is their images' mean).
BLUR_SAMPLES = 5
#: A path shorter than this (m) is rendered as one still ball (a 50th of a pixel).
_STILL = 1e-5


@dataclasses.dataclass(frozen=True)
class CameraEffects:
    """What makes the emulated camera behave like the rig's; all drawn from the seed.

    ``pixel_noise``: each pixel's sensor noise, grey levels (assumed: 3; on its own it
    moves the ball's centroid by only 0.012 mm RMS); ``shake``: the whole picture's
    displacement per frame, standard deviation in the beam plane, m (the default is the
    simulated rig's ``sensor.noise``, 0.25 mm: with the pixel noise it gives the thesis's
    +-0.5 mm fluctuation of d at rest, section 7.2); ``exposure``: the ball is blurred
    over it, s (the original rig's fixed 5 ms); ``jitter``: mean of the exponentially
    distributed extra delay of a frame's arrival beyond the latency, s (assumed: 2 ms;
    ``flyingball check-rig`` measures the real camera's latency).
    """

    pixel_noise: float = 3.0
    shake: float = SensorSettings.noise
    exposure: float = 0.005
    jitter: float = 0.002

    def __post_init__(self) -> None:
        limits = {"pixel_noise": (100.0, "grey levels"), "shake": (0.01, "m"),
                  "exposure": (0.1, "s"), "jitter": (0.1, "s")}  # fmt: skip
        for name, (high, unit) in limits.items():
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if not (ok and math.isfinite(value) and 0.0 <= value <= high):
                raise ValueError(f"{name}: must be within [0, {high:g}] {unit}, got {value!r}")


#: A camera without noise, shake, blur or jitter (tests of the exact timing and geometry).
EXACT = CameraEffects(pixel_noise=0.0, shake=0.0, exposure=0.0, jitter=0.0)


class EmulatedRig:
    """HardwareRig + EmulatedMoteus + rendered camera, stepped by the loop's clock."""

    kind = "emulated"

    def __init__(
        self,
        emulator: EmulatedMoteus,
        motor: SyncMoteusMotor,
        camera_model: CameraModel,
        detector: BallDetector,
        frame_period: float,
        latency: float,
        effects: CameraEffects = CameraEffects(),
        seed: int = 0,
    ) -> None:
        self.emulator = emulator
        self.motor = motor
        self.frame_period = frame_period
        self.latency = latency
        self.effects = effects
        self.exposure = min(effects.exposure, frame_period)  # one frame exposes at a time
        self.source = RenderedCameraSource(
            self._shot, camera_model, emulator.plant.params, noise_std=effects.pixel_noise,
            seed=seed, shake=effects.shake, exposure=self.exposure,
        )  # fmt: skip
        self.hardware = HardwareRig(
            motor, self.source, detector, camera_model, clock=lambda: emulator.t, threaded=False
        )
        self.limits = self.hardware.limits
        self.camera_stalled = False  # fault injection: True stops new frames
        #: fault injection: the frames are stamped this much before their exposure, s (a
        #: camera whose configured latency is wrong)
        self.stamp_error = 0.0
        #: calibration: a marker on the beam's axis this far from the pivot (m) is what the
        #: camera shows in place of the ball; None: the ball as the plant has it
        self.marker: float | None = None
        self.events: list[Event] = []
        #: the newest frame's measurement and how many frames have arrived
        self.measurement: CameraMeasurement | None = None
        self.delivered = 0
        self._jitter_rng = np.random.default_rng((seed, 1))
        self._next_capture = emulator.t
        self._exposing: deque[float] = deque()  # the current exposure's sample times left
        self._views: list[tuple[float, tuple[float, float] | None]] = []  # its samples
        self._t_exposed = 0.0  # its start
        self._last_arrival = -math.inf
        self._in_flight: deque[tuple[float, Frame]] = deque()  # (arrival time, frame)

    # -- Rig interface ----------------------------------------------------------------------
    def read(self, t: float) -> RigReading:
        return self.hardware.read(t)

    def command(self, cmd: MotorCommand) -> None:
        self.hardware.command(cmd)

    def advance(self, t: float) -> None:
        """Step the emulator to ``t``, exposing and delivering the frames due on the way."""
        emu = self.emulator
        if not self._exposing:  # time that passed outside advance (check-rig's waits)
            self._next_capture = max(self._next_capture, emu.t)
        while True:
            t_arrive = self._in_flight[0][0] if self._in_flight else math.inf
            t_sample = self._exposing[0] if self._exposing else self._next_capture
            t_next = min(t_sample, t_arrive)
            if t_next > t + _EPS:
                break
            self._run_to(t_next)
            if t_arrive <= emu.t + _EPS:
                self.measurement = self.hardware.ingest(self._in_flight.popleft()[1])
                self.delivered += 1
            else:
                self._expose()
        self._run_to(t)
        self._collect_events()

    def safe_stop(self) -> None:
        self.hardware.safe_stop()

    def clear_fault(self) -> None:
        """Operator action after a trip: accept motor commands again."""
        self.hardware.clear_fault()

    def close(self) -> None:
        """Release the camera, the driver (best-effort stop) and the emulator's bus."""
        self.hardware.close()
        self.motor.close()
        self.emulator.close()

    # -- the emulator's plant is the truth ----------------------------------------------------
    @property
    def plant(self) -> Plant:
        return self.emulator.plant

    @property
    def tau(self) -> float:
        """Torque on the beam the emulated controller applies now (its torque constant's
        error included), N m."""
        emu = self.emulator
        return emu.direction * emu.torque_scale * emu.torque

    def truth(self) -> State:
        return self.plant.state

    def normal_force(self) -> float:
        return self.plant.normal_force()

    # -- calibration: the teacher takes the ball off and puts it back -----------------------
    def remove_ball(self) -> None:
        """Take the ball off the rig (the beam turns on as it was)."""
        self._collect_events()
        self.plant.reset(State("lost", self.plant.th, self.plant.thd), t=self.plant.t)

    def place_ball(self, d: float) -> None:
        """Put the ball at rest at ``d`` (m) on the face that is up now."""
        th, thd = self.plant.th, self.plant.thd
        face = "top" if math.cos(th) >= 0 else "bottom"
        x0 = {"contact": "flat", "theta": th, "theta_dot": thd, "d": d, "d_dot": 0.0, "face": face}
        self._collect_events()
        self.plant.reset(x0, t=self.plant.t)

    def place_on_tip(self, alpha: float = 0.0) -> None:
        """Put the ball at rest at ``alpha`` (rad) on the right end's tip."""
        plant = self.plant
        self._collect_events()
        plant.reset(State("rounded", plant.th, plant.thd, alpha=alpha, alpha_dot=0.0), t=plant.t)

    # -- the camera -------------------------------------------------------------------------
    def _expose(self) -> None:
        """One sample of the exposure under way (starting one if none is); after the
        last, the frame is rendered and sent on its way."""
        if not self._exposing:
            self._t_exposed = self._next_capture
            self._next_capture += self.frame_period
            if self.camera_stalled:
                return
            n = BLUR_SAMPLES if self.exposure > 0 else 1
            step = self.exposure / max(n - 1, 1)
            self._exposing.extend(self._t_exposed + i * step for i in range(n))
            self._views = []
        self._exposing.popleft()
        self._views.append(self._view())
        if self._exposing:
            return
        frame = self.source.read()
        jitter = self._jitter_rng.exponential(self.effects.jitter) if self.effects.jitter else 0.0
        arrival = max(self._t_exposed + self.latency + jitter, self.emulator.t, self._last_arrival)
        self._last_arrival = arrival
        self._in_flight.append((arrival, frame))

    def _view(self) -> tuple[float, tuple[float, float] | None]:
        """What the camera sees now: the beam angle and the ball (or the calibration
        marker; None: no ball in sight)."""
        st = self.plant.state
        if self.marker is not None:
            return st.theta, (self.marker * math.cos(st.theta), self.marker * math.sin(st.theta))
        return st.theta, None if st.contact == "lost" else (st.x, st.y)

    def _shot(self) -> tuple[float, float, Any]:
        """The scene of the exposure just ended: its start, the beam at its middle and the
        ball's path over it (one point if it stood still; None if it was not in sight)."""
        theta = self._views[len(self._views) // 2][0]
        path = np.array([ball for _, ball in self._views if ball is not None])
        stamp = self._t_exposed - self.stamp_error
        if not len(path):
            return stamp, theta, None
        if np.ptp(path, axis=0).max() < _STILL:
            return stamp, theta, path.mean(axis=0)
        return stamp, theta, path

    # -- helpers ----------------------------------------------------------------------------
    def _run_to(self, t: float) -> None:
        dt = t - self.emulator.t
        if dt > _EPS:
            self.emulator.advance(dt)

    def _collect_events(self) -> None:
        if self.plant.events:
            self.events.extend(self.plant.events)
            self.plant.events.clear()


def build_emulated_rig(
    params: Params | None = None,
    seed: int = 0,
    x0: State | Mapping[str, Any] | None = None,
    *,
    frame_period: float = 0.03,
    latency: float = 0.03,
    effects: CameraEffects = CameraEffects(),
    camera_model: CameraModel | None = None,
    motor_config: MotorConfig | None = None,
    detector: BallDetector | None = None,
    substep: float = 1e-3,
    torque_scale: float = 1.0,
) -> EmulatedRig:
    """An emulated rig on a fresh virtual CAN channel.

    ``x0``: the plant's initial state (default: ball at rest in the middle, beam level);
    ``frame_period`` / ``latency``: camera frame period and exposure-to-arrival delay, s;
    ``effects``: the camera's noise, shake, blur and jitter, drawn from ``seed`` (default:
    realistic; :data:`EXACT`: none); ``motor_config``: the driver's config (default: the
    torque limit of ``params`` and a 1 s reply timeout, since the emulator's thread
    shares a possibly busy CPU (see REPLY_TIMEOUT), and lockstep timing
    does not need it); ``detector``: the ball detector (default: :class:`BallDetector`'s
    defaults); ``torque_scale``: the shaft's torque over the one the controller reports
    (a torque-constant error, see :class:`EmulatedMoteus`).
    """
    params = params or Params.thesis()
    if not (math.isfinite(frame_period) and 1e-3 <= frame_period <= 1.0):
        raise ValueError(f"frame_period: must be within [0.001, 1] s, got {frame_period!r}")
    if not (math.isfinite(latency) and 0.0 <= latency <= 1.0):
        raise ValueError(f"latency: must be within [0, 1] s, got {latency!r}")
    config = motor_config or MotorConfig(
        torque_limit=params.torque_limit, reply_timeout=REPLY_TIMEOUT
    )
    plant = Plant(params, x0=x0, max_step=substep)
    emulator = EmulatedMoteus(
        f"flyingball-emu-{uuid.uuid4().hex}",
        plant,
        controller_id=config.controller_id,
        kp=config.moteus_kp,
        kd=config.moteus_kd,
        torque_limit=params.torque_limit,
        direction=config.direction,
        zero_offset=config.zero_offset,
        torque_scale=torque_scale,
    )
    try:
        motor = SyncMoteusMotor(config, emulator.make_transport)
    except Exception:
        emulator.close()
        raise
    return EmulatedRig(
        emulator, motor, camera_model or CameraModel.default(), detector or BallDetector(),
        frame_period, latency, effects, seed,
    )  # fmt: skip


def config_options(config: RigConfig, effects: CameraEffects = CameraEffects()) -> dict[str, Any]:
    """:func:`build_emulated_rig`'s settings that try a rig config before its hardware
    exists: the config's [model] (with its identified I1, b1 and torque limit), its motor
    (with the emulator's long reply timeout), its detector, its calibrated homography (the
    rendered camera is then the calibrated one), its camera's frame rate and exposure
    (on top of ``effects``) and the camera latency ``check-rig --write`` measured."""
    options: dict[str, Any] = {
        "params": config.params(),
        "motor_config": config.motor.replace(reply_timeout=REPLY_TIMEOUT),
        "detector": BallDetector(config.detector),
        "effects": effects,
    }
    if config.calibration is not None:
        options["camera_model"] = config.calibration.camera()
    camera = config.camera_source.options
    if "fps" in camera:
        options["frame_period"] = 1.0 / camera["fps"]
    if "exposure_us" in camera:
        options["effects"] = dataclasses.replace(effects, exposure=1e-6 * camera["exposure_us"])
    if config.loop_delay is not None:
        options["latency"] = config.loop_delay["latency"]
    return options
