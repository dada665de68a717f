"""The loop's whole delay, camera to command, measured on the emulated rig (issue 16).

The emulated camera's true latency is known (its exposure start to arrival, the frames'
stamps); the measurement sees only the encoder and the ball's image, like on a rig.
"""

from __future__ import annotations

import re
import sys
import types

import numpy as np
import pytest

from server.cli import main
from server.loop import run_virtual
from server.rig.check import MAX_STAMP_ERROR, RigProbe, check_loop_delay, emulated_probe
from server.rig.config import CameraSourceConfig, RigConfig
from server.rig.emulated import build_emulated_rig
from server.rig.loop_delay import DelayProbe, measured_delay, save_loop_delay
from sim import Params


def _measure(params: Params, latency: float, seed: int, stamp_error: float = 0.0):
    rig = build_emulated_rig(params=params, seed=seed, latency=latency)
    rig.stamp_error = stamp_error
    try:
        probe = DelayProbe(rig, params)
        run_virtual(probe, probe.duration)
        assert rig.plant.state.contact == "flat"  # the ball stayed on the beam
        return probe.result(), rig.exposure
    finally:
        rig.close()


@pytest.mark.parametrize(
    ("params", "latency", "seed"),
    [(Params.thesis(), 0.03, 0), (Params.thesis(), 0.06, 1), (Params.identified(), 0.09, 2)],
    ids=["tuned-b2-30ms", "tuned-b2-60ms", "identified-b2-90ms"],
)
def test_the_camera_latency_is_recovered_from_the_ball_s_image_and_the_encoder(
    params, latency, seed
):
    result, exposure = _measure(params, latency, seed)
    truth = result.stamped_latency  # stamped at the exposure's middle, what the blur shows
    # from the exposure's middle, + jitter
    assert result.stamped_latency == pytest.approx(latency - exposure / 2 + 0.002, abs=0.003)
    assert result.latency == pytest.approx(truth, abs=0.007)
    assert abs(result.stamp_error) < MAX_STAMP_ERROR
    # the whole delay: the latency, half a frame and the wait for the tick after arrival
    assert result.frame_period == pytest.approx(0.03, abs=1e-6)
    assert 0.0 <= result.wait <= 0.01
    assert result.whole == pytest.approx(result.latency + 0.015 + result.wait)
    assert result.rms < 0.0005  # the model explains the image to the camera's noise


@pytest.mark.parametrize(
    ("camera", "key", "moved"),
    [
        (CameraSourceConfig("opencv", {"latency": 0.05}), "latency", 0.02),
        (CameraSourceConfig("picamera2"), "stamp_offset", 0.03),
    ],
    ids=["opencv", "picamera2"],
)
def test_wrong_capture_stamps_fail_the_check_and_say_what_to_set(camera, key, moved):
    """A camera whose stamps claim exposures 30 ms too early (an opencv source with its
    latency set 30 ms too high, or a Pi camera whose sensor stamps run early): the
    estimators would compensate 30 ms too much."""
    probe = emulated_probe()
    rig_probe = probe.delay

    def skewed(make):
        def with_error(rig):
            rig.stamp_error = 0.03
            return make(rig)

        return rig_probe(with_error)

    try:
        result = check_loop_delay(RigProbe(**{**probe.__dict__, "delay": skewed, "camera": camera}))
    finally:
        probe.close()
    assert not result.passed
    assert "capture stamps are +3" in result.figure
    advice = re.search(
        rf"Set \[camera_source\] {key} = (-?[0-9.]+) \(check-rig --write", result.figure
    )
    assert advice, result.figure  # the value that cancels the stamps' error, as measured
    assert float(advice[1]) == pytest.approx(moved, abs=0.01)


def test_check_rig_reports_the_loop_delay_and_exercise_7_s_setting(capsys):
    assert main(["check-rig", "--frames", "20"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "loop delay" in x)
    assert line.startswith("[PASS]") and "camera to command" in line
    assert "--preset ex07-delay-and-the-rounded-end --set sensor.latency=0.0" in line


def test_check_rig_writes_the_measured_delay_into_the_rig_config(tmp_path, capsys):
    """``--write``: the figure goes to ``[loop_delay]`` of the config (its other tables and
    comments kept), within 7 ms of the emulated camera's 30 ms, and reads back."""
    path = tmp_path / "rig.toml"
    path.write_text("# our rig\n[detector]\nmin_area = 40  # the teacher's\n")
    argv = ["check-rig", "--frames", "20", "--config", str(path), "--write"]
    assert main(argv) == 1  # not calibrated: the only failure
    out = capsys.readouterr().out
    assert "FAILED: homography\n" in out and "[PASS] loop delay" in out
    text = path.read_text()
    assert text.startswith("# our rig\n") and "min_area = 40  # the teacher's" in text
    record = RigConfig.load(path).loop_delay
    assert record["latency"] == pytest.approx(0.03, abs=0.007)
    assert record["frame_period"] == pytest.approx(0.03, abs=1e-6)
    assert record["whole"] > record["latency"]
    assert record["source"] == "emulated" and "check-rig" in record["method"]
    assert record["date"][:4].isdigit()
    assert f"saved [loop_delay] to {path}" in out
    assert f"flyingball run --preset ex07-delay-and-the-rounded-end --config {path}" in out
    # a second run at the written delay round-trips: the emulation takes the figure
    assert main(argv) == 1
    again = RigConfig.load(path).loop_delay
    assert again["latency"] == pytest.approx(record["latency"], abs=0.007)


def test_check_rig_write_needs_a_rig_config(capsys):
    assert main(["check-rig", "--frames", "20", "--write"]) == 2
    assert "--write: needs a rig config" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ("latency = 0.5\nframe_period = 0.03", "loop_delay.latency: must be within [0, 0.3] s"),
        (
            "latency = 0.03\nframe_period = 0",
            "loop_delay.frame_period: must be within [0.001, 0.2] s",
        ),
        ("latency = 'slow'\nframe_period = 0.03", "loop_delay.latency: must be a number"),
        ("frame_period = 0.03", "loop_delay.latency: missing"),
    ],
)
def test_a_bad_loop_delay_in_a_rig_config_names_the_field_and_range(tmp_path, capsys, line, words):
    path = tmp_path / "rig.toml"
    path.write_text(f"[loop_delay]\n{line}\n")
    with pytest.raises(ValueError, match=re.escape(words)):
        RigConfig.load(path)
    assert main(["check-rig", "--frames", "20", "--config", str(path)]) == 2
    assert words in capsys.readouterr().err


def test_an_opencv_camera_takes_the_latency_that_makes_its_stamps_right(tmp_path):
    """An OpenCV camera stamps a frame its ``latency`` before the grab (it reports no
    exposure time). Stamps 30 ms early (the emulated camera's injected error) with a
    configured 50 ms: the written ``[camera_source] latency`` is 20 ms."""
    path = tmp_path / "rig.toml"
    path.write_text('[camera_source]\nkind = "opencv"\ndevice = 0\nlatency = 0.05\n')
    result, _ = _measure(Params.thesis(), 0.03, 0, stamp_error=0.03)
    save_loop_delay(path, result, "emulated", RigConfig.load(path).camera_source)
    config = RigConfig.load(path)
    assert config.camera_source.options["latency"] == pytest.approx(0.02, abs=0.007)
    assert config.camera_source.options["device"] == 0
    assert config.loop_delay["latency"] == pytest.approx(result.latency, abs=1e-4)


def test_a_pi_camera_takes_the_stamp_offset_that_makes_its_stamps_right(tmp_path):
    """picamera2 stamps a frame at the sensor's exposure start; stamps 30 ms early get a
    ``stamp_offset`` of +30 ms, which the source adds to every frame's stamp."""
    path = tmp_path / "rig.toml"
    path.write_text('[camera_source]\nkind = "picamera2"\nfps = 30.0\n')
    result, _ = _measure(Params.thesis(), 0.03, 0, stamp_error=0.03)
    save_loop_delay(path, result, "emulated", RigConfig.load(path).camera_source)
    config = RigConfig.load(path)
    offset = config.camera_source.options["stamp_offset"]
    assert offset == pytest.approx(0.03, abs=0.007)
    assert config.camera_source.options["fps"] == 30.0
    stamps = _fake_pi_camera_stamps(config.camera_source)
    assert stamps == pytest.approx([1.0 - 0.005 + offset, 1.02 - 0.005 + offset])


def _fake_pi_camera_stamps(camera: CameraSourceConfig) -> list[float]:
    """The stamps :class:`Picamera2Source` from ``camera`` gives two frames whose sensor
    stamps are 1.0 s and 1.02 s with a 5 ms exposure, through a stand-in for the Pi's
    ``picamera2`` module (the real one exists only on a Pi)."""

    class Request:
        def __init__(self, t: float) -> None:
            self.t = t

        def __enter__(self) -> Request:
            return self

        def __exit__(self, *exc: object) -> None:
            return None

        def make_array(self, name: str) -> np.ndarray:
            return np.zeros((480, 640, 3), np.uint8)

        def get_metadata(self) -> dict[str, int]:
            return {"SensorTimestamp": round(self.t * 1e9), "ExposureTime": 5000}

    class Picamera2:
        def __init__(self) -> None:
            self.times = iter((1.0, 1.02))

        def create_video_configuration(self, **kwargs: object) -> dict[str, object]:
            return kwargs

        def configure(self, config: object) -> None: ...
        def start(self) -> None: ...
        def set_controls(self, controls: object) -> None: ...

        def capture_metadata(self) -> dict[str, object]:
            return {"ColourGains": (1.5, 1.5)}

        def captured_request(self) -> Request:
            return Request(next(self.times))

    module = types.ModuleType("picamera2")
    module.Picamera2 = Picamera2
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(sys.modules, "picamera2", module)
        source = CameraSourceConfig(camera.kind, {**camera.options, "warmup": 0.0}).open()
    return [source.read().t_capture for _ in range(2)]


def test_exercise_7_runs_at_the_rig_config_s_measured_delay(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text('[loop_delay]\nlatency = 0.085\nframe_period = 0.04\ndate = "2026-12-01"\n')
    values = measured_delay(RigConfig.load(path))
    assert values == {"sensor.latency": 0.085, "sensor.frame_period": 0.04}
    argv = ["run", "--preset", "ex07-delay-and-the-rounded-end", "--config", str(path),
            "--duration", "0.5", "--quiet"]  # fmt: skip
    main(argv)
    out = capsys.readouterr().out
    assert "sensor.latency=0.085, sensor.frame_period=0.04" in out
    assert "2026-12-01" in out
