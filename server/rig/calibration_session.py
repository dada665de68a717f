"""The web calibration page's loop side: camera view, detector settings, marker steps.

It lives in the loop process, which owns the camera and the motor: :class:`server.lab.
LabCore` hands it the ``calibration`` commands between ticks and every tick's reading.
The web side gets a small JPEG on request (downscaled, white-balanced, the detection
mask tinted green, upright), encoded on demand and at most every ``VIEW_INTERVAL`` s of
loop time (faster requests get the last one), never inside a tick.

The 12 steps of :func:`server.rig.calibration.marker_steps`: a step turns the beam to
its angle in the supervisor's calibrate mode (:mod:`server.control.calibration_move`: a
ramp, to the equivalent angle nearest the beam within the motor's limits) and, on the
emulated rig, shows the marker in place of the ball. A capture waits until the beam has
settled there, then takes the median pixel of ``SAMPLES`` detections (of at most
``MAX_FRAMES`` frames) from the rig's own detector; the marker's world point uses the
beam angle the encoder measured while capturing. Starting in hold enters calibrate (the
beam stays level); the beam only moves on a teacher's step command, from hold or
calibrate. Leaving calibrate (a stop, or hold) cancels the step; the session goes on,
and the next step, after hold has re-armed a stopped lab, enters calibrate again.

White balance is a pair of colour gains (red, blue relative to green) applied to the
detector's channel weights, so detection sees exactly the white-balanced image the view
shows.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from server.control.modes import Mode
from server.rig.calibration import (
    Calibration,
    calibrate,
    marker_steps,
    reprojection_errors_mm,
)
from server.rig.detect import BallDetector, DetectorConfig
from server.rig.hardware import HardwareRig
from server.rig_io import RigReading

#: slider -> (low, high): detector threshold (grey levels), colour gains (ratio to green)
SETTING_LIMITS: dict[str, tuple[float, float]] = {
    "threshold": (1.0, 255.0),
    "red_gain": (0.25, 4.0),
    "blue_gain": (0.25, 4.0),
}
STEPS = len(marker_steps())
VIEW_SIZE = 240  # px, longer side of the view image
VIEW_INTERVAL = 0.1  # s of loop time between two encodes
SETTLE_ANGLE = math.radians(1.0)  # rad: the beam is at the step within this ...
SETTLE_RATE = 0.05  # rad/s: ... and slower than this
SETTLE_TIMEOUT = 10.0  # s a capture waits for the beam to settle
SAMPLES = 15  # detections per captured step (their median is the pixel)
MAX_FRAMES = 60  # frames a capture looks at before it gives up
_LIMIT_MARGIN = 0.1  # rad kept from the motor's angle limits


class CalibrationError(ValueError):
    """A refused calibration command; ``field`` names what is wrong."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def camera_rig(rig: Any) -> HardwareRig | None:
    """The rig's camera side (the rig itself, or the emulated rig's hardware), or None."""
    if isinstance(rig, HardwareRig):
        return rig
    hardware = getattr(rig, "hardware", None)
    return hardware if isinstance(hardware, HardwareRig) else None


@dataclass
class _Capture:
    step: int  # 0-based
    angle: float  # beam target, rad
    started: float  # loop time, s
    settled_at: float = math.nan  # loop time the beam first settled, s
    last_seq: int = -1
    frames: int = 0
    found: list[tuple[float, float]] = field(default_factory=list)
    thetas: list[float] = field(default_factory=list)


class CalibrationSession:
    """One calibration on the page, from start to finish (see the module docstring)."""

    def __init__(self, rig: Any) -> None:
        hardware = self.check(rig)
        self.rig = rig
        self.hw = hardware
        self.base = hardware.detector.config
        self.settings = {"threshold": float(self.base.threshold), "red_gain": 1.0, "blue_gain": 1.0}
        self.pixels: list[tuple[float, float] | None] = [None] * STEPS
        self.world: list[tuple[float, float] | None] = [None] * STEPS
        self.step: int | None = None  # the step the beam is sent to (0-based)
        self.target: float | None = None  # its beam angle, rad
        self.capture: _Capture | None = None
        self.failure = ""  # why the last capture failed
        self.result: Calibration | None = None
        self.finishing = False
        self.reading: RigReading | None = None
        self._view: dict[str, Any] | None = None
        self._view_key: tuple[int, tuple[float, ...]] | None = None
        self._view_t = -math.inf
        if hasattr(rig, "remove_ball"):  # emulated: the teacher takes the ball off
            rig.remove_ball()

    @staticmethod
    def check(rig: Any) -> HardwareRig:
        """The rig's camera side; CalibrationError when it has no camera images."""
        hardware = camera_rig(rig)
        if hardware is None:
            raise CalibrationError(
                "rig",
                f"the {getattr(rig, 'kind', '?')} rig has no camera images (it measures the "
                "ball directly): to rehearse the calibration, start the server with "
                "`flyingball serve --rig emulated`; on the real rig, with its rig config "
                "(--rig CONFIG)",
            )
        return hardware

    # -- the tick ---------------------------------------------------------------------------
    def observe(self, r: RigReading, supervisor: Any) -> bool:
        """Follow one tick: collect capture frames. True when a finishing session is done
        (the beam is level again, or the lab left calibrate and cannot level it)."""
        self.reading = r
        if supervisor.mode != Mode.CALIBRATE:
            if self.step is not None:
                self.failure = (
                    f"step {self.step + 1}: the lab left calibrate mode for "
                    f"{supervisor.mode.value}: the step was cancelled"
                )
            self.step = self.target = self.capture = None
            return self.finishing
        settled = self.settled()
        if self.finishing:
            return settled
        if self.capture is not None:
            self._collect(r, settled)
        return False

    def settled(self) -> bool:
        """The beam is at the step's angle and (nearly) still."""
        r = self.reading
        return (
            self.target is not None
            and r is not None
            and abs(r.theta - self.target) < SETTLE_ANGLE
            and abs(r.theta_dot) < SETTLE_RATE
        )

    def _collect(self, r: RigReading, settled: bool) -> None:
        c = self.capture
        assert c is not None
        if math.isnan(c.settled_at):
            if settled:
                c.settled_at = r.t
            elif r.t - c.started > SETTLE_TIMEOUT:
                self._fail(
                    f"the beam did not settle at {math.degrees(c.angle):.0f} deg within "
                    f"{SETTLE_TIMEOUT:g} s (it is at {math.degrees(r.theta):.1f} deg)"
                )
            return
        cam = r.camera
        if cam is None or cam.seq == c.last_seq or not cam.t_capture >= c.settled_at:
            return
        c.last_seq = cam.seq
        c.frames += 1
        if cam.found:
            c.found.append((cam.u, cam.v))
            c.thetas.append(r.theta)
        if len(c.found) >= SAMPLES:
            u = statistics.median(p[0] for p in c.found)
            v = statistics.median(p[1] for p in c.found)
            theta = math.fsum(c.thetas) / len(c.thetas)
            d = marker_steps()[c.step][1]
            self.pixels[c.step] = (u, v)
            self.world[c.step] = (d * math.cos(theta), d * math.sin(theta))
            self.capture = None
            self.result = None
        elif c.frames >= MAX_FRAMES:
            self._fail(
                f"marker found in {len(c.found)} of {c.frames} frames (need {SAMPLES}): "
                "adjust the threshold or the white balance and capture again"
            )

    def _fail(self, why: str) -> None:
        if self.capture is not None:
            self.failure = f"step {self.capture.step + 1}: {why}"
        self.capture = None

    # -- commands ---------------------------------------------------------------------------
    def apply(self, c: dict[str, Any], supervisor: Any, t: float) -> dict[str, Any]:
        """One ``calibration`` command (``action``: view, settings, move, capture, fit,
        apply, status); ``start`` and ``finish`` are LabCore's."""
        action = c.get("action")
        if action == "view":
            return self.view(t)
        if action == "settings":
            self.set_settings(c)
        elif action == "move":
            self.move(self._step(c), supervisor, t)
        elif action == "capture":
            self.start_capture(self._step(c), t)
        elif action == "fit":
            self.fit()
        elif action == "apply":
            return {"calibration": self.apply_result(), **self.status()}
        elif action != "status":
            actions = "start, status, view, settings, move, capture, fit, apply, finish"
            raise CalibrationError("action", f"unknown action {action!r}; valid: {actions}")
        return self.status()

    def set_settings(self, c: dict[str, Any]) -> None:
        """Threshold and white balance (any subset); every value checked first."""
        changes = {}
        for key, (low, high) in SETTING_LIMITS.items():
            if c.get(key) is None:
                continue
            value = c[key]
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if not (ok and low <= value <= high):
                raise CalibrationError(key, f"must be within [{low:g}, {high:g}], got {value!r}")
            changes[key] = float(value)
        self.settings.update(changes)
        self.hw.detector = BallDetector(self.detector_config())

    def detector_config(self) -> DetectorConfig:
        """The rig's detector config with the sliders' threshold and colour gains."""
        w = self.base.weights
        s = self.settings
        weights = (w[0] * s["red_gain"], w[1], w[2] * s["blue_gain"])
        return dataclasses.replace(self.base, threshold=s["threshold"], weights=weights)

    def move(self, step: int, supervisor: Any, t: float) -> None:
        """Send the beam to ``step``'s angle (from hold or calibrate) and show its marker."""
        if supervisor.mode not in (Mode.HOLD, Mode.CALIBRATE):
            raise CalibrationError(
                "mode",
                f"the beam moves only from hold (the lab is in {supervisor.mode.value}): "
                "put the lab in hold first",
            )
        angle, d = marker_steps()[step]
        target = self._reachable(angle)
        supervisor.turn_beam(target, t, f"calibration step {step + 1}")
        self.step, self.target = step, target
        self.capture = None
        self.finishing = False
        if hasattr(self.rig, "marker"):  # emulated: the marker the teacher would uncover
            self.rig.marker = d

    def _reachable(self, angle: float) -> float:
        """The angle equivalent to ``angle`` nearest the beam, within the motor's limits."""
        cfg = self.hw.motor.config
        low, high = cfg.angle_min + _LIMIT_MARGIN, cfg.angle_max - _LIMIT_MARGIN
        theta = self.reading.theta if self.reading is not None else 0.0
        k0 = round((theta - angle) / (2 * math.pi))
        options = [angle + 2 * math.pi * k for k in range(k0 - 2, k0 + 3)]
        options = [a for a in options if low <= a <= high]
        if not options:
            raise CalibrationError(
                "step",
                f"{math.degrees(angle):.0f} deg lies outside the motor's angle limits "
                f"[{cfg.angle_min:g}, {cfg.angle_max:g}] rad",
            )
        return min(options, key=lambda a: abs(a - theta))

    def start_capture(self, step: int, t: float) -> None:
        """Begin collecting the marker of ``step`` (the beam must have been sent there)."""
        if self.step != step or self.target is None:
            raise CalibrationError("step", f"move the beam to step {step + 1} first")
        self.failure = ""
        self.capture = _Capture(step, self.target, t)

    def fit(self) -> Calibration:
        """The homography from the 12 captured steps (kept as the session's result)."""
        missing = [str(i + 1) for i, p in enumerate(self.pixels) if p is None]
        if missing:
            raise CalibrationError(
                "steps", f"{len(missing)} of {STEPS} steps not captured yet ({', '.join(missing)})"
            )
        try:
            self.result = calibrate(np.array(self.pixels), world=np.array(self.world))
        except ValueError as exc:
            raise CalibrationError("steps", str(exc)) from None
        return self.result

    def apply_result(self) -> dict[str, Any]:
        """Use the fitted homography and detector settings in the running rig; the
        ``[camera]`` and ``[detector]`` tables for the rig config."""
        if self.result is None:
            raise CalibrationError("steps", "fit the calibration first")
        self.hw.camera_model = self.result.camera()
        detector = dataclasses.asdict(self.detector_config())
        detector["weights"] = list(detector["weights"])
        return {"camera": self.result.to_table(), "detector": detector}

    def finish(self, supervisor: Any, t: float) -> None:
        """Level the beam (the nearest level angle, in calibrate mode); the session ends
        once it is there."""
        self.capture = None
        theta = self.reading.theta if self.reading is not None else 0.0
        level = math.pi * round(theta / math.pi)
        supervisor.turn_beam(level, t, "calibration finishing: beam level")
        self.step, self.target = None, level
        self.finishing = True
        if hasattr(self.rig, "marker"):
            self.rig.marker = None

    @staticmethod
    def _step(c: dict[str, Any]) -> int:
        step = c.get("step")
        if isinstance(step, bool) or not isinstance(step, int) or not 1 <= step <= STEPS:
            raise CalibrationError("step", f"must be an integer in 1..{STEPS}, got {step!r}")
        return step - 1

    # -- views ------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Everything the page shows except the image (JSON-able)."""
        errors = None
        if self.result is not None:
            errors = _errors_mm(self.result)
        steps = []
        for i, (angle, d) in enumerate(marker_steps()):
            p, w = self.pixels[i], self.world[i]
            steps.append({
                "step": i + 1, "angle_deg": round(math.degrees(angle)), "marker_mm": 1000 * d,
                "u": p[0] if p else None, "v": p[1] if p else None,
                "theta_deg": math.degrees(math.atan2(w[1], w[0])) if w else None,
                "error_mm": errors[i] if errors is not None else None,
            })  # fmt: skip
        r = self.reading
        cam = r.camera if r is not None else None
        c = self.capture
        return {
            "active": True,
            "settings": dict(self.settings),
            "limits": {k: list(v) for k, v in SETTING_LIMITS.items()},
            "step": None if self.step is None else self.step + 1,
            "target_deg": None if self.target is None else math.degrees(self.target),
            "theta_deg": math.degrees(r.theta) if r is not None else None,
            "settled": self.settled(),
            "finishing": self.finishing,
            "capture": None
            if c is None
            else {"step": c.step + 1, "frames": c.frames, "found": len(c.found)},
            "failure": self.failure,
            "detection": None if cam is None else {"found": cam.found, "u": cam.u, "v": cam.v},
            "steps": steps,
            "result": None
            if self.result is None
            else {
                "rms_mm": self.result.rms_mm,
                "max_mm": self.result.max_mm,
                "date": self.result.date,
                "H": [list(row) for row in self.result.H],
            },
        }

    def view(self, t: float) -> dict[str, Any]:
        """The newest frame as a small JPEG with the mask (``jpeg`` None before a frame)."""
        frame = self.hw.newest_frame
        if frame is None:
            return {"jpeg": None, "seq": -1}
        key = (frame.seq, tuple(self.settings.values()))
        if self._view is not None and (key == self._view_key or t - self._view_t < VIEW_INTERVAL):
            return self._view
        self._view = {"jpeg": self._encode(frame.image), "seq": frame.seq}
        self._view_key, self._view_t = key, t
        return self._view

    def _encode(self, image: np.ndarray) -> bytes:
        h, w = image.shape[:2]
        scale = VIEW_SIZE / max(h, w)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        s = self.settings
        gains = np.array([s["red_gain"], 1.0, s["blue_gain"]])
        lut = np.clip(np.arange(256)[:, None] * gains, 0, 255).astype(np.uint8)
        out = cv2.LUT(small, lut.reshape(1, 256, 3))  # white-balanced
        weights = (np.asarray(self.base.weights) * gains).reshape(1, 3)
        grey = cv2.transform(small.astype(np.float32), weights)  # the detector's grey
        mask = (grey > s["threshold"]).astype(np.uint8)
        tint = cv2.add(cv2.convertScaleAbs(out, alpha=0.4), (0, 150, 0, 0))
        cv2.copyTo(tint, mask, out)  # above the threshold: tinted green
        cam = self.reading.camera if self.reading is not None else None
        if cam is not None and cam.found:
            centre = (round(cam.u * scale), round(cam.v * scale))
            cv2.drawMarker(out, centre, (255, 230, 0), cv2.MARKER_CROSS, 14, 1)
        upright = cv2.flip(out, -1)  # the camera's image is upside down
        ok, data = cv2.imencode(".jpg", cv2.cvtColor(upright, cv2.COLOR_RGB2BGR))
        if not ok:
            raise CalibrationError("view", "the frame could not be encoded")
        return data.tobytes()


def _errors_mm(cal: Calibration) -> list[float]:
    pts = np.array(cal.points)
    return [float(e) for e in reprojection_errors_mm(np.array(cal.H), pts[:, :2], pts[:, 2:])]
