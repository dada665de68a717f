"""The rig config file: one TOML with everything the real rig needs, validated at start.

Tables (all optional except where a command needs one; unknown tables are refused):

- ``[transport]``: ``kind = "fdcanusb"`` (``path``: the adapter's device, default
  auto-detect) or ``"pythoncan"`` (``channel``: the socketcan interface, default ``can0``);
- ``[motor]``: :class:`server.rig.motor.MotorConfig` (controller id, zero, direction,
  watchdog, the controller's kp/kd);
- ``[limits]``: ``torque`` (N m), ``angle_min`` / ``angle_max`` (rad) and ``velocity``
  (rad/s), the driver's stop limits; they fill MotorConfig's ``torque_limit``,
  ``angle_min``, ``angle_max`` and ``velocity_limit`` (``MotorConfig.save`` writes them
  into ``[motor]`` too; the two must then agree);
- ``[camera_source]``: ``kind = "picamera2"`` (``fps``, ``exposure_us``, ``gain``,
  ``warmup``), ``"opencv"`` (``device``, ``fps``, ``latency``) or ``"video"``
  (``path``, ``speed``);
- ``[camera]``: the homography (:class:`server.rig.calibration.Calibration`), written by
  ``flyingball calibrate``;
- ``[detector]``: :class:`server.rig.detect.DetectorConfig`;
- ``[model]``: the measured model parameters (any field of :class:`sim.params.Params`,
  typically ``d1``, ``r1``, ``r2`` in m and ``m2`` in kg; the thesis's Table 2.1
  otherwise) except I1 and b1 (``[identification]``) and the torque limit (``[limits]``);
  given ``m2`` or ``r2`` without ``I2``, I2 is a solid ball's 2/5 m2 r2^2;
- ``[identification]``: I1 and b1 with the fit quality, written by
  ``flyingball identify --save``;
- ``[torque]``: the torque constant's check (:mod:`server.rig.torque_constant`:
  ``ratio`` of reported to expected torque and the teacher's ``tolerance``), written by
  ``flyingball identify-torque --save``; beyond the tolerance the lab refuses the modes
  that command torque through a model;
- ``[loop_delay]``: the camera's latency (exposure to arrival, s) and frame period the
  loop-delay check measured, with when and how (:mod:`server.rig.loop_delay`), written by
  ``flyingball check-rig --write``; ``flyingball run --config`` simulates at them.

Each table is checked by its own class; errors are re-worded to name the file's
``table.field`` (``limits.torque: must be > 0 and <= 5 N m, got 7``).
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from server.limits import SENSOR
from server.rig.calibration import Calibration
from server.rig.camera import CameraSource, OpenCVSource, Picamera2Source, VideoFileSource
from server.rig.detect import BallDetector, DetectorConfig
from server.rig.hardware import HardwareRig
from server.rig.motor import SyncMoteusMotor, make_transport
from server.rig.motor_config import MotorConfig
from server.rig.torque_constant import TorqueCheck
from sim.params import Params

TABLES = (
    "transport", "motor", "limits", "camera_source", "camera", "detector", "model",
    "identification", "torque", "loop_delay",
)  # fmt: skip
#: [limits] key -> the MotorConfig field it sets.
LIMIT_FIELDS = {
    "torque": "torque_limit",
    "angle_min": "angle_min",
    "angle_max": "angle_max",
    "velocity": "velocity_limit",
}
#: Params fields another table sets -> that table ([model] refuses them).
MODEL_OWNED = {
    "I1": "[identification] (flyingball identify --save)",
    "b1": "[identification] (flyingball identify --save)",
    "torque_limit": "[limits] (torque)",
}
CAMERA_KINDS = ("picamera2", "opencv", "video")
#: per camera kind: key -> (low, high, integer?)
_CAMERA_KEYS: dict[str, dict[str, tuple[float, float, bool]]] = {
    "picamera2": {
        "fps": (1.0, 200.0, False),
        "exposure_us": (10, 1_000_000, True),
        "gain": (1.0, 16.0, False),
        "warmup": (0.0, 30.0, False),
        "stamp_offset": (-0.1, 0.1, False),  # s added to the sensor's exposure start
    },
    "opencv": {"device": (0, 63, True), "fps": (1.0, 200.0, False), "latency": (0.0, 1.0, False)},
    "video": {"speed": (0.01, math.inf, False)},
}


@dataclass(frozen=True)
class TransportConfig:
    """How the Pi reaches the moteus controller."""

    kind: str = "fdcanusb"
    path: str = ""  # fdcanusb device ("" = the library's auto-detection)
    channel: str = "can0"  # socketcan interface of the pythoncan transport

    def __post_init__(self) -> None:
        if self.kind not in ("fdcanusb", "pythoncan"):
            raise ValueError(
                f"transport.kind: must be 'fdcanusb' or 'pythoncan', got {self.kind!r}"
            )
        for name in ("path", "channel"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(
                    f"transport.{name}: expected a string, got {getattr(self, name)!r}"
                )

    def factory(self) -> Callable[[], Any]:
        """A no-argument transport maker for :class:`SyncMoteusMotor` (called in its loop)."""
        if self.kind == "fdcanusb":
            kwargs = {"path": self.path} if self.path else {}
            return lambda: make_transport("fdcanusb", **kwargs)
        return lambda: make_transport("pythoncan", channel=self.channel)


@dataclass(frozen=True)
class CameraSourceConfig:
    """Which camera the rig reads and its settings (the source's own defaults otherwise)."""

    kind: str = "picamera2"
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in CAMERA_KINDS:
            raise ValueError(
                f"camera_source.kind: must be one of {', '.join(CAMERA_KINDS)}, got {self.kind!r}"
            )
        allowed = _CAMERA_KEYS[self.kind]
        extra = {"path"} if self.kind == "video" else set()
        unknown = sorted(set(self.options) - set(allowed) - extra)
        if unknown:
            known = sorted(set(allowed) | extra)
            raise ValueError(
                f"camera_source: unknown key(s) {unknown} for kind {self.kind!r}; known: {known}"
            )
        for key, value in self.options.items():
            if key == "path":
                continue
            low, high, integer = allowed[key]
            ok = isinstance(value, int) if integer else isinstance(value, int | float)
            if isinstance(value, bool) or not ok or not (low <= value <= high):
                kind = "an integer" if integer else "a number"
                raise ValueError(
                    f"camera_source.{key}: must be {kind} in {low:g}..{high:g}, got {value!r}"
                )
        if self.kind == "video" and not isinstance(self.options.get("path"), str):
            raise ValueError("camera_source.path: a video source needs the file's path (a string)")

    def key_range(self, key: str) -> tuple[float, float]:
        """The allowed ``[low, high]`` of the option ``key`` of this kind of camera."""
        low, high, _ = _CAMERA_KEYS[self.kind][key]
        return low, high

    @classmethod
    def from_spec(cls, spec: str) -> CameraSourceConfig:
        """From the CLI's ``picamera2``, ``opencv:INDEX`` or ``video:FILE``."""
        kind, _, arg = spec.partition(":")
        if kind == "picamera2" and not arg:
            return cls("picamera2")
        if kind == "opencv":
            if not arg.isdigit():
                raise ValueError(f"--camera: expected opencv:INDEX (e.g. opencv:0), got {spec!r}")
            return cls("opencv", {"device": int(arg)})
        if kind == "video" and arg:
            return cls("video", {"path": arg})
        raise ValueError(
            f"--camera: must be picamera2, opencv:INDEX, video:FILE or sim, got {spec!r}"
        )

    def open(self) -> CameraSource:
        """Open the camera (raises if it is not there)."""
        opts = dict(self.options)
        if self.kind == "picamera2":
            return Picamera2Source(**opts)
        if self.kind == "opencv":
            return OpenCVSource(**opts)
        return VideoFileSource(opts.pop("path"), **opts)

    def describe(self) -> str:
        return self.kind + "".join(f" {k}={v}" for k, v in self.options.items())


@dataclass(frozen=True)
class RigConfig:
    """The validated rig config file."""

    path: Path
    transport: TransportConfig
    motor: MotorConfig  # with [limits] applied
    camera_source: CameraSourceConfig
    calibration: Calibration | None  # None: not calibrated yet
    detector: DetectorConfig
    model: Mapping[str, float | bool]  # measured Params fields (empty: Table 2.1's)
    identification: Mapping[str, Any] | None  # None: not identified yet
    torque: TorqueCheck | None = None  # None: the torque constant not checked yet
    loop_delay: Mapping[str, Any] | None = None  # None: the loop's delay not measured yet

    @classmethod
    def load(cls, path: str | Path) -> RigConfig:
        """Read and check every table; a missing file or a bad value raises ``ValueError``."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"rig config {str(path)!r}: no such file (see docs/raspberry-pi.md)")
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"rig config {str(path)!r}: not valid TOML: {exc}") from None
        unknown = sorted(set(data) - set(TABLES))
        if unknown:
            raise ValueError(
                f"rig config {str(path)!r}: unknown table(s) {unknown}; known: {list(TABLES)}"
            )
        for name, value in data.items():
            if not isinstance(value, dict):
                raise ValueError(f"{name}: must be a table, got {type(value).__name__}")
        try:
            return cls(
                path=path,
                transport=_build("transport", TransportConfig, data.get("transport", {})),
                motor=_motor(data.get("motor", {}), data.get("limits", {})),
                camera_source=_camera_source(data.get("camera_source", {})),
                calibration=Calibration.from_table(data["camera"]) if "camera" in data else None,
                detector=_build("detector", DetectorConfig, data.get("detector", {})),
                model=_model(data.get("model", {})),
                identification=_identification(data.get("identification")),
                torque=_torque(data.get("torque"), path),
                loop_delay=_loop_delay(data.get("loop_delay")),
            )
        except ValueError as exc:
            raise ValueError(f"rig config {str(path)!r}: {exc}") from None

    def params(self, base: Params | None = None) -> Params:
        """The model parameters for this rig: ``base`` (the thesis's) with the measured
        [model], then the identified I1, b1 and the torque limit."""
        base = base or Params.thesis()
        base = base.replace(**_with_ball_inertia(self.model, base))
        changes: dict[str, float] = {"torque_limit": self.motor.torque_limit}
        if self.identification:
            changes.update(I1=self.identification["I1"], b1=self.identification["b1"])
        return base.replace(**changes)


class ConfiguredHardwareRig(HardwareRig):
    """A HardwareRig that owns its motor driver: :meth:`close` releases it too."""

    def close(self) -> None:
        try:
            super().close()
        finally:
            self.motor.close()


def build_hardware_rig(config: RigConfig | str | Path) -> ConfiguredHardwareRig:
    """The real rig from a rig config: moteus over its transport, camera, detector, H.

    Build it in the process and thread that run the loop (the driver's event loop and the
    camera thread belong there). Needs the ``[camera]`` calibration.
    """
    if not isinstance(config, RigConfig):
        config = RigConfig.load(config)
    if config.calibration is None:
        raise ValueError(
            f"camera: {config.path} has no [camera] calibration; run "
            f"`flyingball calibrate --config {config.path}` first"
        )
    motor = SyncMoteusMotor(config.motor, config.transport.factory())
    try:
        camera = config.camera_source.open()
    except BaseException:
        motor.close()
        raise
    return ConfiguredHardwareRig(
        motor, camera, BallDetector(config.detector), config.calibration.camera()
    )


# -- table loaders -----------------------------------------------------------------------
def _build(table: str, cls: type, values: Mapping[str, Any]) -> Any:
    """``cls(**values)`` with unknown keys and the class's own errors named ``table.key``."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{table}: unknown key(s) {unknown}; known: {sorted(known)}")
    try:
        return cls(**values)
    except ValueError as exc:
        raise ValueError(re.sub(rf"^{cls.__name__}\.", f"{table}.", str(exc))) from None


def _motor(motor: Mapping[str, Any], limits: Mapping[str, Any]) -> MotorConfig:
    unknown = sorted(set(limits) - set(LIMIT_FIELDS))
    if unknown:
        raise ValueError(f"limits: unknown key(s) {unknown}; known: {list(LIMIT_FIELDS)}")
    source = {name: f"motor.{name}" for name in motor}
    values = dict(motor)
    for key, name in LIMIT_FIELDS.items():
        if key in limits:
            if name in motor and motor[name] != limits[key]:
                raise ValueError(
                    f"limits.{key}: {limits[key]!r} differs from motor.{name} = "
                    f"{motor[name]!r}; keep one of them"
                )
            values[name] = limits[key]
            source[name] = f"limits.{key}"
    try:
        return MotorConfig.from_dict(values)
    except ValueError as exc:
        message = str(exc)
        match = re.match(r"MotorConfig\.(\w+)", message)
        if match:
            where = source.get(match.group(1), f"motor.{match.group(1)}")
            raise ValueError(where + message[match.end() :]) from None
        raise ValueError(message.replace("MotorConfig:", "motor:", 1)) from None


def _camera_source(table: Mapping[str, Any]) -> CameraSourceConfig:
    options = {k: v for k, v in table.items() if k != "kind"}
    return CameraSourceConfig(table.get("kind", "picamera2"), options)


def _identification(table: Mapping[str, Any] | None) -> Mapping[str, Any] | None:
    """I1 and b1 checked as model parameters; the rest is a record of the fit."""
    if table is None:
        return None
    for name in ("I1", "b1"):
        if name not in table:
            raise ValueError(f"identification.{name}: missing")
    try:
        Params.thesis().replace(I1=table["I1"], b1=table["b1"])
    except ValueError as exc:
        raise ValueError(str(exc).replace("Params.", "identification.", 1)) from None
    return dict(table)


def _torque(table: Mapping[str, Any] | None, path: Path) -> TorqueCheck | None:
    """The stored ratio and tolerance (the rest is a record of the measurement)."""
    return None if table is None else TorqueCheck.from_table(dict(table), str(path))


def _loop_delay(table: Mapping[str, Any] | None) -> Mapping[str, Any] | None:
    """The measured latency and frame period, in the simulated camera's ranges (they set
    its ``sensor.latency`` and ``sensor.frame_period``); the rest records the measurement."""
    if table is None:
        return None
    for name in ("latency", "frame_period"):
        if name not in table:
            raise ValueError(f"loop_delay.{name}: missing (run flyingball check-rig --write)")
        refusal = SENSOR[name].refusal(table[name])
        if refusal:
            raise ValueError(f"loop_delay.{name}: {refusal}")
    return dict(table)


def _model(table: Mapping[str, Any]) -> Mapping[str, float | bool]:
    """Measured Params fields, checked as model parameters (errors name ``model.field``)."""
    for name, owner in MODEL_OWNED.items():
        if name in table:
            raise ValueError(f"model.{name}: set by {owner}, not by [model]")
    known = sorted(f.name for f in dataclasses.fields(Params) if f.name not in MODEL_OWNED)
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ValueError(f"model: unknown key(s) {unknown}; known: {known}")
    try:
        Params.thesis().replace(**_with_ball_inertia(table, Params.thesis()))
    except ValueError as exc:
        message = str(exc).replace("Params.", "model.", 1)
        if message.startswith("model.I2") and "I2" not in table:
            message += " (I2 = 2/5 m2 r2^2 of the measured ball: check model.m2 and model.r2)"
        raise ValueError(message) from None
    return dict(table)


def _with_ball_inertia(model: Mapping[str, Any], base: Params) -> dict[str, Any]:
    """``model`` plus I2 = 2/5 m2 r2^2 (a solid ball, as Table 2.1's) when it measures the
    ball's m2 or r2 without I2: ``base``'s I2 belongs to ``base``'s ball."""
    changes = dict(model)
    if ("m2" in changes or "r2" in changes) and "I2" not in changes:
        m2, r2 = changes.get("m2", base.m2), changes.get("r2", base.r2)
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in (m2, r2)):
            changes["I2"] = 0.4 * m2 * (r2 * r2)  # not r2**2: it raises on a huge r2
    return changes
