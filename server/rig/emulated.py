"""The emulated rig: the unchanged :class:`HardwareRig` with no hardware (``--rig emulated``).

The motor is an :class:`EmulatedMoteus` on its own python-can ``virtual`` channel,
answering the real moteus driver; the camera is a :class:`RenderedCameraSource` that
renders the emulator's plant with :mod:`sim.render`, and the real :class:`BallDetector`
and homography turn frames into measurements. Everything runs in lockstep with the
loop's clock (deterministic, no camera thread): :meth:`EmulatedRig.advance` steps the
emulator's physics to each frame's exposure time and renders it there, and hands the
frame to the HardwareRig ``latency`` seconds later, when it "arrives". The emulator's
plant is the truth, exposed like :class:`server.rig.simrig.SimRig` does.
"""

from __future__ import annotations

import math
import uuid
from collections import deque
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from server.rig.base import MotorCommand, RigReading
from server.rig.camera import Frame, RenderedCameraSource
from server.rig.detect import BallDetector
from server.rig.hardware import HardwareRig
from server.rig.moteus_emu import REPLY_TIMEOUT, EmulatedMoteus
from server.rig.motor import MotorConfig, SyncMoteusMotor
from sim.camera import CameraModel
from sim.params import Params
from sim.plant import Plant
from sim.state import Event, State

if TYPE_CHECKING:
    from server.rig.config import RigConfig

_EPS = 1e-12


class EmulatedRig:
    """HardwareRig + EmulatedMoteus + rendered camera, stepped by the loop's clock."""

    kind = "emulated"

    def __init__(
        self,
        emulator: EmulatedMoteus,
        motor: SyncMoteusMotor,
        source: RenderedCameraSource,
        detector: BallDetector,
        frame_period: float,
        latency: float,
    ) -> None:
        self.emulator = emulator
        self.motor = motor
        self.source = source
        self.frame_period = frame_period
        self.latency = latency
        self.hardware = HardwareRig(
            motor, source, detector, source.camera, clock=lambda: emulator.t, threaded=False
        )
        self.camera_stalled = False  # fault injection: True stops new frames
        #: calibration: a marker on the beam's axis this far from the pivot (m) is what the
        #: camera shows in place of the ball; None: the ball as the plant has it
        self.marker: float | None = None
        self.events: list[Event] = []
        self._next_capture = emulator.t
        self._in_flight: deque[tuple[float, Frame]] = deque()  # (arrival time, frame)

    # -- Rig interface ----------------------------------------------------------------------
    def read(self, t: float) -> RigReading:
        return self.hardware.read(t)

    def command(self, cmd: MotorCommand) -> None:
        self.hardware.command(cmd)

    def advance(self, t: float) -> None:
        """Step the emulator to ``t``, exposing and delivering the frames due on the way."""
        emu = self.emulator
        while True:
            t_arrive = self._in_flight[0][0] if self._in_flight else math.inf
            t_next = min(self._next_capture, t_arrive)
            if t_next > t + _EPS:
                break
            self._run_to(t_next)
            if t_arrive <= emu.t + _EPS:
                self.hardware.ingest(self._in_flight.popleft()[1])
            elif self._next_capture <= emu.t + _EPS:
                if not self.camera_stalled:
                    frame = self.source.read()
                    self._in_flight.append((frame.t_capture + self.latency, frame))
                self._next_capture += self.frame_period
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
        """Torque on the beam the emulated controller applies now, N m."""
        return self.emulator.direction * self.emulator.torque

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
    pixel_noise: float = 0.0,
    camera_model: CameraModel | None = None,
    motor_config: MotorConfig | None = None,
    detector: BallDetector | None = None,
    substep: float = 1e-3,
) -> EmulatedRig:
    """An emulated rig on a fresh virtual CAN channel.

    ``x0``: the plant's initial state (default: ball at rest in the middle, beam level);
    ``frame_period`` / ``latency``: camera frame period and exposure-to-arrival delay, s;
    ``pixel_noise``: Gaussian pixel noise of the rendered frames, grey levels, seeded by
    ``seed``; ``motor_config``: the driver's config (default: the torque limit of
    ``params`` and a 0.5 s reply timeout, since the emulator's thread shares a possibly
    busy CPU: a 50 ms scheduling hiccup was seen, and lockstep timing does not need it);
    ``detector``: the ball detector (default: :class:`BallDetector`'s defaults).
    """
    params = params or Params.thesis()
    if not (math.isfinite(frame_period) and 1e-3 <= frame_period <= 1.0):
        raise ValueError(f"frame_period: must be within [0.001, 1] s, got {frame_period!r}")
    if not (math.isfinite(latency) and 0.0 <= latency <= 1.0):
        raise ValueError(f"latency: must be within [0, 1] s, got {latency!r}")
    if not (math.isfinite(pixel_noise) and 0.0 <= pixel_noise <= 100.0):
        raise ValueError(f"pixel_noise: must be within [0, 100] grey levels, got {pixel_noise!r}")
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
    )
    try:
        motor = SyncMoteusMotor(config, emulator.make_transport)
    except Exception:
        emulator.close()
        raise

    def scene() -> tuple[float, float, tuple[float, float] | None]:
        """What the camera sees now: the emulator's time, beam angle and ball (or the
        calibration marker; ``rig`` is bound below, before the first frame is rendered)."""
        st = plant.state
        if rig.marker is not None:
            return emulator.t, st.theta, (rig.marker * math.cos(st.theta),
                                          rig.marker * math.sin(st.theta))  # fmt: skip
        return emulator.t, st.theta, None if st.contact == "lost" else (st.x, st.y)

    source = RenderedCameraSource(
        scene, camera_model or CameraModel.default(), params, noise_std=pixel_noise, seed=seed
    )
    rig = EmulatedRig(emulator, motor, source, detector or BallDetector(), frame_period, latency)
    return rig


def config_options(config: RigConfig) -> dict[str, Any]:
    """:func:`build_emulated_rig`'s settings that try a rig config before its hardware
    exists: the config's [model] (with its identified I1, b1 and torque limit), its motor
    (with the emulator's long reply timeout), its detector, its calibrated homography (the
    rendered camera is then the calibrated one) and its camera's frame rate."""
    options: dict[str, Any] = {
        "params": config.params(),
        "motor_config": config.motor.replace(reply_timeout=REPLY_TIMEOUT),
        "detector": BallDetector(config.detector),
    }
    if config.calibration is not None:
        options["camera_model"] = config.calibration.camera()
    fps = config.camera_source.options.get("fps")
    if fps is not None:
        options["frame_period"] = 1.0 / fps
    return options
