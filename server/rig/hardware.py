"""HardwareRig: the moteus motor and the camera behind the ``Rig`` interface.

Motor: ``read(t)`` runs a query-only motor cycle, so the encoder it returns is the one
*at* ``t`` (the timing contract of :mod:`server.rig.base`) and nothing is re-sent;
``command(cmd)`` runs the tick's one commanding cycle (command + query) and keeps its
state. So the controller is commanded once per tick. A :class:`MotorFault` (controller
fault, watchdog timeout, CAN timeout, limit trip) is reported as
``RigReading(motor_ok=False, fault=<name>)``; the driver stays latched and only stop
commands go through. If the loop keeps commanding torque into the latched fault for
``fault_ticks`` ticks, ``read`` raises :class:`RigFault` so the loop's watchdog stops
the rig.

Camera: frames are grabbed and detected off the loop's critical path, in a thread that
keeps only the newest measurement (``threaded=False``: the caller feeds frames with
:meth:`HardwareRig.ingest` instead, as the lockstep emulated rig does). ``read`` never
waits for the camera: it returns the newest measurement with its times mapped onto the
loop's clock, so a stalled camera shows as a measurement whose ``t_capture`` falls ever
further behind ``t`` (the supervisor's ball timeout then levels the beam). A camera
stream that ends or raises makes ``read`` raise :class:`RigFault`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable

from server.rig.base import RigFault
from server.rig.camera import CameraSource, Frame
from server.rig.detect import BallDetector
from server.rig.motor import MotorFault, MotorState, SyncMoteusMotor
from server.rig_io import CameraMeasurement, MotorCommand, RigReading
from sim.camera import CameraModel

NAN = math.nan


class HardwareRig:
    """A real (or emulated) rig: moteus motor + camera + ball detector + homography.

    ``clock`` is the clock the camera source stamps ``t_capture`` on (``time.monotonic``
    for the hardware sources); ``read(t)`` maps those stamps onto the loop's time ``t``.
    """

    kind = "hardware"

    def __init__(
        self,
        motor: SyncMoteusMotor,
        camera: CameraSource,
        detector: BallDetector,
        camera_model: CameraModel,
        clock: Callable[[], float] = time.monotonic,
        *,
        threaded: bool = True,
        fault_ticks: int = 3,
    ) -> None:
        if isinstance(fault_ticks, bool) or not isinstance(fault_ticks, int) or fault_ticks < 1:
            raise ValueError(f"fault_ticks: must be an integer >= 1, got {fault_ticks!r}")
        self.motor = motor
        self.limits = motor.config.command_limits()
        self.camera = camera
        self.detector = detector
        self.camera_model = camera_model
        self.clock = clock
        self.fault_ticks = fault_ticks
        self._state: MotorState | None = None
        self._refused = 0  # consecutive non-stop commands refused by a latched fault
        self._lock = threading.Lock()
        self._newest: CameraMeasurement | None = None  # times on ``clock``
        self.newest_frame: Frame | None = None  # the image behind ``_newest`` (calibration view)
        self._camera_error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._grab_frames, name="camera", daemon=True)
            self._thread.start()

    # -- Rig interface ----------------------------------------------------------------------
    def read(self, t: float) -> RigReading:
        """Fresh encoder at ``t`` and the newest camera measurement (never waits for it)."""
        if self._refused >= self.fault_ticks:
            raise RigFault(f"motor fault persists: {self.motor.fault}")
        if self._camera_error:
            raise RigFault(self._camera_error)
        try:
            state = self.motor.stop() if self.motor.fault else self.motor.query()
            self._state = state
        except MotorFault as exc:
            self._state = exc.state or self._state
        offset = self.clock() - t  # loop time = clock time - offset
        with self._lock:
            cam = self._newest
        if cam is not None:
            cam = dataclasses.replace(
                cam, t_capture=cam.t_capture - offset, t_available=cam.t_available - offset
            )
        return self._reading(t, cam)

    def command(self, cmd: MotorCommand) -> None:
        """One motor cycle with ``cmd``; a refused command is counted, not raised."""
        try:
            self._state = self.motor.cycle(cmd)
        except MotorFault as exc:
            self._state = exc.state or self._state
            self._refused = 0 if cmd.stop else self._refused + 1
            return
        self._refused = 0

    def advance(self, t: float) -> None:
        """The real world runs by itself: returns at once."""

    def safe_stop(self) -> None:
        """Send a stop (best effort: the motor may be unreachable); never raises."""
        with contextlib.suppress(Exception):
            self._state = self.motor.stop()

    def close(self) -> None:
        """Stop the camera thread and release the camera (the motor is the caller's)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.camera.close()

    # -- fault handling -----------------------------------------------------------------------
    @property
    def fault(self) -> str:
        """The latched motor fault ("" when clear)."""
        return self.motor.fault

    def clear_fault(self) -> None:
        """Operator action after a trip: accept motor commands again."""
        self.motor.clear_fault()
        self._refused = 0

    # -- camera -----------------------------------------------------------------------------
    def ingest(self, frame: Frame) -> CameraMeasurement:
        """Detect the ball in ``frame`` and publish it as the newest measurement.

        ``t_available`` is ``clock()`` after detection; ``t_capture`` is the middle of the
        frame's exposure, where a moving ball's blurred image puts it (2.5 ms after the
        start of the original rig's 5 ms: at the carry's 2 rad/s that is 0.45 mm of arc at
        the beam's end, as much as the camera's noise). The camera thread calls this for
        every frame; a lockstep rig calls it at the frame's arrival time.
        """
        det = self.detector.detect(frame.image)
        x, y = self.camera_model.pixel_to_world(det.u, det.v) if det.found else (NAN, NAN)
        m = CameraMeasurement(
            seq=frame.seq, t_capture=frame.t_capture + 0.5 * frame.exposure,
            t_available=self.clock(),
            found=det.found, x=x, y=y, u=det.u, v=det.v,
        )  # fmt: skip
        with self._lock:
            self._newest = m
            self.newest_frame = frame
        return m

    def _grab_frames(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.camera.read()
                if frame is None:
                    self._camera_error = "camera: the stream ended"
                    return
                self.ingest(frame)
            except Exception as exc:  # the camera failed: the next read reports it
                self._camera_error = f"camera: {type(exc).__name__}: {exc}"
                return

    # -- helpers ----------------------------------------------------------------------------
    def _reading(self, t: float, cam: CameraMeasurement | None) -> RigReading:
        s = self._state
        fault = self.motor.fault
        if s is None:
            return RigReading(t, NAN, NAN, NAN, cam, motor_ok=not fault, fault=fault)
        return RigReading(
            t, s.theta, s.theta_dot, s.torque, cam, motor_ok=not fault, fault=fault,
            temperature=s.temperature,
        )  # fmt: skip
