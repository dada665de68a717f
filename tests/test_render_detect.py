"""Rendered camera frames, the ball detector on them, and the camera sources."""

import math

import cv2
import numpy as np
import pytest

from server.rig.camera import RenderedCameraSource, VideoFileSource, center_crop
from server.rig.detect import BallDetector, DetectorConfig
from sim.camera import CameraModel
from sim.params import Params
from sim.render import BALL_RGB, BEAM_RGB, camera_frame

P = Params.thesis()
CAM = CameraModel.default()


def _on_beam(theta: float, d: float, offset: float) -> tuple[float, float]:
    """World point at ``d`` along the beam and ``offset`` above its axis."""
    c, s = math.cos(theta), math.sin(theta)
    return d * c - offset * s, d * s + offset * c


def _errors(rng, n, camera=CAM, noise=0.0, offsets=(P.r1 - 0.006, P.R + 0.003)):
    det = BallDetector()
    errs = []
    for _ in range(n):
        theta = rng.uniform(-math.pi, math.pi)
        ball = _on_beam(theta, rng.uniform(-P.d1 / 2, P.d1 / 2), rng.uniform(*offsets))
        frame = camera_frame(theta, ball, camera, P, noise_std=noise, rng=rng)
        r = det.detect(frame)
        assert r.found
        u, v = camera.world_to_pixel(*ball)
        errs.append(math.hypot(r.u - u, r.v - v))
    return np.array(errs)


def test_frame_layout_and_colours():
    frame = camera_frame(0.0, (0.05, P.R), CAM, P)
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    # Upside down: world +x is towards smaller u, world +y towards larger v.
    u, v = (round(c) for c in CAM.world_to_pixel(0.05, P.R))
    assert u < 240 and v > 240
    assert tuple(frame[v, u]) == pytest.approx(BALL_RGB, abs=3)
    assert tuple(frame[240, 240]) == BEAM_RGB  # pivot: inside the beam
    # Beam tip at d1/2 + r1 = 0.1026 m: inside just before, background just after.
    tip = 0.5 * P.d1 + P.r1
    assert tuple(frame[240, round(float(CAM.world_to_pixel(tip - 0.002, 0)[0]))]) == BEAM_RGB
    assert frame[240, round(float(CAM.world_to_pixel(tip + 0.002, 0)[0]))].max() < 30
    # The beam turns counter-clockwise with theta: at 90 deg its tip is above the pivot.
    up = camera_frame(math.pi / 2, None, CAM, P)
    assert tuple(up[round(float(CAM.world_to_pixel(0, tip - 0.002)[1])), 240]) == BEAM_RGB
    assert up[240, round(float(CAM.world_to_pixel(tip - 0.002, 0)[0]))].max() < 30


def test_detector_sub_pixel_on_random_positions_including_ball_over_beam():
    # Ball centre from r1 - 6 mm (ball 40 % in front of the beam) to just off the surface.
    errs = _errors(np.random.default_rng(5), 150)
    rms = float(np.sqrt(np.mean(errs**2)))
    assert rms < 0.3
    assert rms < 0.1  # measured 0.06 px
    assert errs.max() < 0.25


def test_detector_with_pixel_noise_and_perspective():
    H = np.array([[-1480.0, 25.0, 242.0], [12.0, 1510.0, 236.0], [0.15, -0.1, 1.0]])
    errs = _errors(np.random.default_rng(6), 80, camera=CameraModel(H=H), noise=4.0)
    assert float(np.sqrt(np.mean(errs**2))) < 0.3


def test_no_ball_is_not_found_not_an_error():
    det = BallDetector()
    for theta in np.linspace(-3, 3, 7):
        assert not det.detect(camera_frame(theta, None, CAM, P)).found
    rng = np.random.default_rng(1)
    assert not det.detect(camera_frame(0.3, None, CAM, P, noise_std=8.0, rng=rng)).found
    assert not det.detect(camera_frame(0.0, (1.0, 1.0), CAM, P)).found  # outside the image
    assert not det.detect(np.zeros((480, 480, 3), np.uint8)).found


def test_area_gate_rejects_a_big_blob_and_a_speck():
    frame = camera_frame(0.0, None, CAM, P)
    frame[100:160, 100:160] = BALL_RGB  # 3600 px > max_area
    assert not BallDetector().detect(frame).found
    frame = camera_frame(0.0, None, CAM, P)
    frame[100:103, 100:103] = BALL_RGB  # 9 px < min_area
    assert not BallDetector(DetectorConfig(downsample=1)).detect(frame).found


def test_ball_off_the_coarse_window_centre_is_recentred():
    # A window barely larger than the ball: the coarse hit is off-centre, the blob touches
    # the window's border and the detector re-centres once.
    det = BallDetector(DetectorConfig(window=34, max_area=1000))
    ball = (0.0123, 0.0457)
    r = det.detect(camera_frame(0.0, ball, CAM, P))
    u, v = CAM.world_to_pixel(*ball)
    assert r.found and math.hypot(r.u - u, r.v - v) < 0.2
    assert r.area == pytest.approx(math.pi * (1500 * P.r2) ** 2, rel=0.03)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"weights": (1.0, 0.5)}, "weights"),
        ({"weights": (-1.0, -0.5, 0.0)}, "weights"),
        ({"weights": (1.0, math.nan, 0.0)}, "weights"),
        ({"threshold": 0.0}, "threshold"),
        ({"min_area": 0.0}, "min_area"),
        ({"max_area": 10.0}, "max_area"),  # below min_area
        ({"max_area": 5000.0}, "max_area"),  # more than the 64 x 64 window
        ({"downsample": 0}, "downsample"),
        ({"downsample": 2.5}, "downsample"),
        ({"window": 4}, "window"),
    ],
)
def test_bad_config_names_the_field(changes, field):
    with pytest.raises(ValueError, match=f"DetectorConfig.{field}"):
        DetectorConfig(**changes)


def test_bad_frame_and_render_inputs_raise():
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        BallDetector().detect(np.zeros((480, 480), np.uint8))
    with pytest.raises(ValueError, match="rng"):
        camera_frame(0.0, None, noise_std=2.0)
    with pytest.raises(ValueError, match="ball_xy"):
        camera_frame(0.0, (math.nan, 0.0))
    with pytest.raises(ValueError, match="theta"):
        camera_frame(math.inf, None)


def test_noise_is_seeded():
    a = camera_frame(0.2, (0.0, P.R), noise_std=3.0, rng=np.random.default_rng(9))
    b = camera_frame(0.2, (0.0, P.R), noise_std=3.0, rng=np.random.default_rng(9))
    clean = camera_frame(0.2, (0.0, P.R))
    assert np.array_equal(a, b)
    assert np.std(a.astype(float) - clean) == pytest.approx(3.0, rel=0.05)


def test_rendered_source_end_to_end_within_half_a_millimetre():
    rng = np.random.default_rng(11)
    truth = []

    def scene():
        t = 0.03 * len(truth)
        theta = rng.uniform(-1.0, 1.0)
        ball = _on_beam(theta, rng.uniform(-0.08, 0.08), P.R)
        truth.append(ball)
        return t, theta, ball

    source = RenderedCameraSource(scene, noise_std=2.0, seed=3)
    det = BallDetector()
    for k in range(40):
        frame = source.read()
        assert frame.seq == k and frame.t_capture == pytest.approx(0.03 * k)
        r = det.detect(frame.image)
        x, y = CAM.pixel_to_world(r.u, r.v)
        assert math.hypot(x - truth[k][0], y - truth[k][1]) < 0.5e-3
    source.close()
    assert RenderedCameraSource(lambda: None).read() is None


def test_video_file_source_replays_frames_and_times(tmp_path):
    path = tmp_path / "clip.avi"
    fps = 25.0
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    balls = [(-0.06 + 0.02 * k, P.R) for k in range(6)]
    for ball in balls:
        rgb = np.zeros((480, 640, 3), np.uint8)
        rgb[:, 80:560] = camera_frame(0.0, ball, CAM, P)
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()

    source = VideoFileSource(path, speed=math.inf)  # centre-crops 640x480 to 480x480
    det = BallDetector()
    frames = []
    while (frame := source.read()) is not None:
        frames.append(frame)
    source.close()
    assert [f.seq for f in frames] == list(range(6))
    assert [f.t_capture for f in frames] == pytest.approx([k / fps for k in range(6)])
    for frame, ball in zip(frames, balls, strict=True):
        assert frame.image.shape == (480, 480, 3)
        r = det.detect(frame.image)  # through JPEG compression
        u, v = CAM.world_to_pixel(*ball)
        assert r.found and math.hypot(r.u - u, r.v - v) < 0.5


def test_video_file_source_bad_input(tmp_path):
    with pytest.raises(ValueError, match="path"):
        VideoFileSource(tmp_path / "missing.avi")
    (tmp_path / "junk.avi").write_bytes(b"not a video")
    with pytest.raises(ValueError, match="path"):
        VideoFileSource(tmp_path / "junk.avi")
    with pytest.raises(ValueError, match="speed"):
        VideoFileSource(tmp_path / "junk.avi", speed=0)
    with pytest.raises(ValueError, match="crop size"):
        center_crop(np.zeros((400, 640, 3), np.uint8))
