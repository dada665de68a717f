"""``flyingball check-rig``: a self-test of the rig before a class, one line per check.

Checks, in this order:

1. motor reachable: one stop command with query, answered within the reply timeout;
2. camera frame rate and latency over N frames (latency = detection done minus
   exposure time, on the camera's clock); meanwhile the motor holds the beam level,
   one command per frame, so a ball put on the beam stays in view;
3. detection rate over the same frames;
4. encoder moves: a position step of 0.05 rad from level and back. Position mode
   throughout, gains at half the controller's configured kp/kd, torque within
   min(0.05 N m, the torque limit);
5. homography present, with its date and reprojection error;
6. the loop's whole delay, camera to command (:mod:`server.rig.loop_delay`): the beam
   moves under the ball at rest in the middle, and the ball's image is timed against
   the encoder. Fails when the frames' capture stamps, which the delay-compensating
   estimators use, are off from what the camera's reaction shows by more than
   :data:`MAX_STAMP_ERROR`. ``flyingball check-rig --write`` stores the figures in the
   rig config (:func:`server.rig.loop_delay.save_loop_delay`).

A check that cannot run (no motor, no camera) fails with the reason. The checks drive a
:class:`RigProbe`; :func:`hardware_probe` and :func:`emulated_probe` build one.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from server.loop import run_realtime, run_virtual
from server.rig.base import Rig
from server.rig.calibration import Calibration
from server.rig.config import CameraSourceConfig, RigConfig
from server.rig.detect import BallDetector
from server.rig.emulated import build_emulated_rig, config_options
from server.rig.hardware import HardwareRig
from server.rig.loop_delay import DelayProbe, LoopDelay, stamp_correction
from server.rig.motor import MotorFault, MotorState, SyncMoteusMotor
from server.rig.motor_config import MotorConfig
from server.rig_io import CameraMeasurement, MotorCommand
from sim import Params
from sim.camera import CameraModel

MIN_FRAME_RATE = 25.0  # Hz; the thesis's camera ran at 33 Hz (30 ms)
MAX_LATENCY = 0.06  # s, mean exposure-to-measurement delay
MIN_DETECTION_RATE = 0.9  # fraction of frames with the ball found
MAX_REPROJECTION_MM = 1.0  # RMS reprojection error of the homography, mm
MAX_STAMP_ERROR = 0.01  # s, stamped (the exposure's middle) minus measured camera latency
ENCODER_STEP = 0.05  # rad
ENCODER_HOLD = 0.3  # s at the step and again back at the start
ENCODER_TORQUE = 0.05  # N m, largest torque of the encoder check
TICK = 0.005  # s between motor commands


@dataclass(frozen=True)
class CheckResult:
    """One line of the report."""

    name: str
    passed: bool
    figure: str  # what was measured, or why it failed
    measured: LoopDelay | None = None  # the loop-delay check's figures (check-rig --write)

    def line(self) -> str:
        return f"[{'PASS' if self.passed else 'FAIL'}] {self.name:<18} {self.figure}"


@dataclass
class RigProbe:
    """What the checks drive. ``None`` parts failed to open; ``*_error`` says why.

    ``measure()`` returns the next camera measurement (detected and mapped through the
    homography, ``t_available`` after detection); ``wait(dt)`` lets ``dt`` seconds pass
    (sleep on the hardware, step the emulator in lockstep).
    """

    label: str
    motor: SyncMoteusMotor | None
    measure: Callable[[], CameraMeasurement] | None
    wait: Callable[[float], None]
    calibration: Calibration | None
    homography_note: str = ""  # replaces the calibration line (the emulated camera)
    #: runs a loop core for its ``duration`` on this rig's clock (the loop-delay check):
    #: ``delay(make_core)`` with ``make_core(rig)``; None: cannot run here
    delay: Callable[[Callable[[Rig], DelayProbe]], DelayProbe] | None = None
    params: Params = field(default_factory=Params.thesis)
    #: the camera's ``[camera_source]``, whose stamps the loop-delay check corrects
    camera: CameraSourceConfig = field(default_factory=CameraSourceConfig)
    motor_error: str = ""
    camera_error: str = ""
    close: Callable[[], None] = field(default=lambda: None)


def check_motor(probe: RigProbe) -> tuple[CheckResult, MotorState | None]:
    """One stop command with query."""
    name = "motor reachable"
    if probe.motor is None:
        return CheckResult(name, False, probe.motor_error), None
    try:
        s = probe.motor.stop()
    except MotorFault as exc:
        return CheckResult(name, False, str(exc)), None
    cfg = probe.motor.config
    figure = (
        f"moteus id {cfg.controller_id}: mode {s.mode_name}, fault {s.fault} ({s.fault_name}), "
        f"{s.voltage:.1f} V, {s.temperature:.1f} C, beam at {math.degrees(s.theta):+.1f} deg"
    )
    return CheckResult(name, True, figure), s


def check_camera(
    probe: RigProbe, frames: int, between: Callable[[], None] = lambda: None
) -> list[CheckResult]:
    """Frame rate, latency and detection rate over ``frames`` measurements.

    ``between()`` runs after each frame (the motor's level hold).
    """
    names = ("camera frame rate", "camera latency", "detection rate")
    if probe.measure is None:
        return [CheckResult(n, False, probe.camera_error) for n in names]
    got: list[CameraMeasurement] = []
    try:
        for _ in range(frames):
            got.append(probe.measure())
            between()
    except Exception as exc:  # the camera failed: report it, keep checking the rest
        why = f"camera failed after {len(got)} frames: {type(exc).__name__}: {exc}"
        return [CheckResult(n, False, why) for n in names]
    t = np.array([m.t_capture for m in got])
    span = t[-1] - t[0]
    rate = (len(t) - 1) / span if span > 0 else math.inf
    lat = np.array([m.t_available - m.t_capture for m in got])
    found = sum(m.found for m in got)
    share = found / len(got)
    return [
        CheckResult(
            names[0],
            rate >= MIN_FRAME_RATE,
            f"{rate:.1f} Hz over {len(got)} frames (limit >= {MIN_FRAME_RATE:g} Hz)",
        ),
        CheckResult(
            names[1],
            float(lat.mean()) <= MAX_LATENCY,
            f"mean {1e3 * lat.mean():.1f} ms, max {1e3 * lat.max():.1f} ms "
            f"(limit mean <= {1e3 * MAX_LATENCY:g} ms)",
        ),
        CheckResult(
            names[2],
            share >= MIN_DETECTION_RATE,
            f"ball found in {found} of {len(got)} frames ({100 * share:.0f} %, limit >= "
            f"{100 * MIN_DETECTION_RATE:g} %)",
        ),
    ]


def check_encoder(probe: RigProbe, start: MotorState | None) -> CheckResult:
    """Step the beam by ENCODER_STEP in position mode and back; the encoder must follow."""
    name = "encoder moves"
    if probe.motor is None or start is None:
        return CheckResult(name, False, "not run: the motor is unreachable")
    motor = probe.motor
    cfg = motor.config
    theta0 = start.theta
    step = ENCODER_STEP if theta0 + ENCODER_STEP <= cfg.angle_max else -ENCODER_STEP
    limit = min(ENCODER_TORQUE, cfg.torque_limit)
    ticks = round(ENCODER_HOLD / TICK)
    toward, peak_torque = 0.0, 0.0
    try:
        for target in (theta0 + step, theta0):
            for _ in range(ticks):
                s = motor.cycle(_hold_command(cfg, target))
                probe.wait(TICK)
                peak_torque = max(peak_torque, abs(s.torque))
                if target != theta0:
                    toward = max(toward, (s.theta - theta0) / step)
        back = abs(s.theta - theta0)
    except MotorFault as exc:
        return CheckResult(name, False, f"the step tripped the motor: {exc}")
    finally:
        with contextlib.suppress(MotorFault):
            motor.stop()
    ok = toward >= 0.5 and back <= 0.5 * abs(step)
    figure = (
        f"followed {100 * toward:.0f} % of a {math.degrees(step):+.1f} deg step, back within "
        f"{math.degrees(back):.2f} deg; peak torque {peak_torque:.3f} N m (limit {limit:g})"
    )
    return CheckResult(name, ok, figure)


def check_loop_delay(probe: RigProbe) -> CheckResult:
    """Time the camera against the encoder (see :mod:`server.rig.loop_delay`)."""
    name = "loop delay"
    if probe.delay is None or probe.motor is None or probe.measure is None:
        return CheckResult(name, False, "not run: needs the motor and the camera")
    try:
        probe_core = probe.delay(lambda rig: DelayProbe(rig, probe.params))
        result = probe_core.result()
    except (MotorFault, ValueError) as exc:
        return CheckResult(name, False, f"not measured: {exc}")
    off = result.stamp_error
    figure = result.line()
    if abs(off) > MAX_STAMP_ERROR:
        figure += (
            f"; the frames' capture stamps are {1e3 * off:+.0f} ms off (limit "
            f"{1e3 * MAX_STAMP_ERROR:g} ms): the estimators compensate the wrong delay"
        )
        if correction := stamp_correction(probe.camera, result):
            figure += (
                ". Set "
                + ", ".join(
                    f"[camera_source] {key} = {value:.3f}" for key, value in correction.items()
                )
                + " (check-rig --write does)"
            )
    figure += (
        f". Exercise 7 at this rig's delay: flyingball run --preset "
        f"ex07-delay-and-the-rounded-end --set sensor.latency={result.latency:.3f}"
    )
    return CheckResult(name, abs(off) <= MAX_STAMP_ERROR, figure, result)


def check_homography(probe: RigProbe, now: datetime | None = None) -> CheckResult:
    """The [camera] calibration: present, its date, its reprojection error."""
    name = "homography"
    if probe.homography_note:
        return CheckResult(name, True, probe.homography_note)
    cal = probe.calibration
    if cal is None:
        return CheckResult(
            name, False, f"missing: no [camera] table in {probe.label}; run flyingball calibrate"
        )
    date = datetime.fromisoformat(cal.date)
    date = date if date.tzinfo else date.replace(tzinfo=UTC)
    age = ((now or datetime.now(UTC)) - date).days
    figure = (
        f"calibrated {cal.date} ({age} days ago), RMS {cal.rms_mm:.3f} mm, max "
        f"{cal.max_mm:.3f} mm (limit RMS <= {MAX_REPROJECTION_MM:g} mm)"
    )
    return CheckResult(name, cal.rms_mm <= MAX_REPROJECTION_MM, figure)


def run_checks(probe: RigProbe, frames: int = 60) -> list[CheckResult]:
    """All checks in order (see the module docstring)."""
    if not 2 <= frames <= 10_000:
        raise ValueError(f"frames: must be an integer in 2..10000, got {frames!r}")
    motor, state = check_motor(probe)
    hold = (lambda: None) if state is None else _level_hold(probe.motor)
    camera = check_camera(probe, frames, hold)
    if state is not None:
        try:
            state = probe.motor.cycle(_hold_command(probe.motor.config))
        except MotorFault as exc:
            state = None
            motor = CheckResult(motor.name, False, f"the level hold tripped the motor: {exc}")
    encoder = check_encoder(probe, state)
    delay = check_loop_delay(probe) if state is not None else CheckResult(
        "loop delay", False, "not run: the motor is unreachable"
    )  # fmt: skip
    return [motor, *camera, encoder, check_homography(probe), delay]


#: The checks' gentle position gains, N m/rad and N m s/rad (a beam step settles within
#: ENCODER_HOLD); at most half of what the controller's configuration allows.
HOLD_KP = 0.8
HOLD_KD = 0.08


def _hold_command(cfg: MotorConfig, target: float | None = None) -> MotorCommand:
    """Position mode at ``target`` (default: level) with the checks' gentle gains."""
    if target is None:
        target = 0.0 if cfg.angle_min <= 0.0 <= cfg.angle_max else cfg.angle_min
    return MotorCommand(
        position=target, kp=min(HOLD_KP, 0.5 * cfg.kp_max), kd=min(HOLD_KD, 0.5 * cfg.kd_max),
        max_torque=min(ENCODER_TORQUE, cfg.torque_limit),
    )  # fmt: skip


def _level_hold(motor: SyncMoteusMotor) -> Callable[[], None]:
    """One level-hold command per camera frame (keeps the ball on a level beam); a trip
    is latched by the driver and shows in the next motor check."""
    command = _hold_command(motor.config)

    def hold() -> None:
        with contextlib.suppress(MotorFault):
            motor.cycle(command)

    return hold


def report(label: str, results: list[CheckResult]) -> str:
    """The readable report: a header, one line per check, a summary line."""
    failed = [r.name for r in results if not r.passed]
    summary = f"FAILED: {', '.join(failed)}" if failed else "all checks passed"
    lines = [f"check-rig {label}", *(r.line() for r in results), summary]
    return "\n".join(lines)


# -- probes ------------------------------------------------------------------------------
def hardware_probe(config: RigConfig) -> RigProbe:
    """Open the configured motor and camera; a part that fails to open is reported."""
    motor = camera = None
    motor_error = camera_error = ""
    try:
        motor = SyncMoteusMotor(config.motor, config.transport.factory())
    except Exception as exc:
        motor_error = f"cannot open the {config.transport.kind} transport: {_why(exc)}"
    try:
        camera = config.camera_source.open()
    except Exception as exc:
        camera_error = f"cannot open the camera ({config.camera_source.describe()}): {_why(exc)}"
    measure = None
    if camera is not None:
        # The HardwareRig's detection path (detector + homography) without its thread.
        cal = config.calibration
        model = cal.camera() if cal else CameraModel.default()
        rig = HardwareRig(motor, camera, BallDetector(config.detector), model, threaded=False)

        def measure() -> CameraMeasurement:
            frame = camera.read()
            if frame is None:
                raise RuntimeError("the stream ended")
            return rig.ingest(frame)

    delay = None
    if camera is not None and motor is not None:

        def delay(make: Callable[[Rig], DelayProbe]) -> DelayProbe:
            """The real-time loop with the camera in its own thread, as the lab runs."""
            model = config.calibration.camera() if config.calibration else CameraModel.default()
            live = HardwareRig(motor, camera, BallDetector(config.detector), model)
            core = make(live)
            stop = threading.Event()
            timer = threading.Timer(core.duration, stop.set)
            timer.start()
            try:
                stats = run_realtime(core, stop)
            finally:
                timer.cancel()
                live.close()
            if stats.tripped:
                raise ValueError(stats.tripped)
            return core

    def close() -> None:
        if camera is not None:
            camera.close()
        if motor is not None:
            motor.close()

    return RigProbe(
        str(config.path), motor, measure, time.sleep, config.calibration,
        motor_error=motor_error, camera_error=camera_error, close=close, delay=delay,
        params=config.params(), camera=config.camera_source,
    )  # fmt: skip


def emulated_probe(config: RigConfig | None = None, seed: int = 0) -> RigProbe:
    """The emulated rig (ball at rest in the middle); with ``config``: its model, motor,
    detector, homography and frame rate (:func:`server.rig.emulated.config_options`)."""
    rig = build_emulated_rig(seed=seed, **(config_options(config) if config else {}))
    emu = rig.emulator

    def wait(dt: float) -> None:
        emu.advance(dt)

    def measure() -> CameraMeasurement:
        """Step the emulated rig tick by tick until its next frame arrives."""
        seen, end = rig.delivered, emu.t + 1.0
        while rig.delivered == seen:
            if emu.t > end:
                raise RuntimeError("no frame within 1 s")
            rig.advance(emu.t + TICK)
        return rig.measurement

    def delay(make: Callable[[Rig], DelayProbe]) -> DelayProbe:
        core = make(rig)
        run_virtual(core, core.duration)
        return core

    params = rig.plant.params
    if config is None:
        return RigProbe(
            "emulated", rig.motor, measure, wait, None, close=rig.close,
            homography_note="emulated camera: its exact model, no calibration needed",
            delay=delay, params=params,
        )  # fmt: skip
    return RigProbe(
        f"emulated with {config.path}", rig.motor, measure, wait, config.calibration,
        close=rig.close, delay=delay, params=params, camera=config.camera_source,
    )  # fmt: skip


def _why(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
