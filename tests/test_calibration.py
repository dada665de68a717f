"""Homography calibration: fit, errors in mm, the config file, the terminal procedure."""

import math
import tomllib

import numpy as np
import pytest

from server.rig.calibration import (
    Calibration,
    calibrate,
    load_calibration,
    marker_steps,
    marker_world_points,
    run_terminal_calibration,
    save_calibration,
)
from server.rig.camera import RenderedCameraSource
from server.rig.detect import BallDetector, DetectorConfig
from server.tomlio import dumps
from sim.camera import CameraModel
from sim.params import Params

#: A camera with slight perspective and rotation, as a real mount would give.
H_TRUE = np.array([[-1480.0, 25.0, 242.0], [12.0, 1510.0, 236.0], [0.15, -0.1, 1.0]])


def test_marker_points_of_section_3_5():
    w = marker_world_points()
    assert w.shape == (12, 2)
    assert sorted({round(float(np.hypot(*p)), 6) for p in w}) == [0.03, 0.06]
    assert w[0] == pytest.approx((0.03, 0.0)) and w[1] == pytest.approx((0.06, 0.0))
    assert w[3] == pytest.approx((0.06 * 0.5, 0.06 * math.sqrt(3) / 2))  # 60 deg, 60 mm
    assert [a for a, _ in marker_steps()[::2]] == pytest.approx([k * math.pi / 3 for k in range(6)])


def test_exact_points_recover_h_exactly():
    cam = CameraModel(H=H_TRUE)
    u, v = cam.world_to_pixel(*marker_world_points().T)
    cal = calibrate(np.column_stack((u, v)))
    assert cal.rms_mm < 1e-4 and cal.max_mm < 1e-4
    assert _map_error_mm(cal.camera(), CameraModel(H=H_TRUE), 0.12) < 1e-3


def _map_error_mm(cam, truth, reach):
    """Largest distance (mm) between the two cameras' world points for the same pixels."""
    r, a = np.meshgrid(np.linspace(0, reach, 13), np.linspace(0, 2 * np.pi, 24))
    gu, gv = truth.world_to_pixel((r * np.cos(a)).ravel(), (r * np.sin(a)).ravel())
    x, y = cam.pixel_to_world(gu, gv)
    tx, ty = truth.pixel_to_world(gu, gv)
    return float(1000 * np.max(np.hypot(x - tx, y - ty)))


@pytest.mark.parametrize("H", [CameraModel.default().H, H_TRUE])
def test_half_pixel_noise_maps_back_within_stated_error(H):
    """0.5 px noise per coordinate (0.33 mm at 1500 px/m), 50 seeded trials.

    Stated bound (500 trials measured: median / p95 / max): within the markers' circle
    (r <= 60 mm) the recovered H maps pixels back within 0.5 / 0.75 / 1.0 mm; extrapolated
    to the ball's whole reach (r <= 120 mm) within 1.4 / 2.6 / 4.0 mm.
    """
    cam = CameraModel(H=H)
    rng = np.random.default_rng(42)
    u, v = cam.world_to_pixel(*marker_world_points().T)
    inner, outer, rms = [], [], []
    for _ in range(50):
        cal = calibrate(np.column_stack((u, v)) + rng.normal(0, 0.5, (12, 2)))
        assert cal.max_mm >= cal.rms_mm
        rms.append(cal.rms_mm)
        inner.append(_map_error_mm(cal.camera(), cam, 0.06))
        outer.append(_map_error_mm(cal.camera(), cam, 0.12))
    # 0.5 px is 0.47 mm per point; 8 of the 24 coordinates are absorbed by the fit.
    assert 0.47 * math.sqrt(16 / 24) == pytest.approx(np.sqrt(np.mean(np.square(rms))), rel=0.15)
    assert np.median(inner) < 0.6 and max(inner) < 1.2
    assert np.median(outer) < 1.7 and max(outer) < 4.5


def test_too_few_or_collinear_points_raise():
    w = marker_world_points()
    u, v = CameraModel.default().world_to_pixel(*w.T)
    px = np.column_stack((u, v))
    with pytest.raises(ValueError, match="at least 4 points, got 3"):
        calibrate(px[:3], world=w[:3])
    line = np.column_stack((np.linspace(0, 0.06, 6), np.zeros(6)))
    with pytest.raises(ValueError, match="world points: the points are collinear"):
        calibrate(px[:6], world=line)
    with pytest.raises(ValueError, match="pixel points: the points are collinear"):
        calibrate(np.column_stack((np.arange(12.0), 2 * np.arange(12.0))))
    with pytest.raises(ValueError, match="expected 12 points, got 11"):
        calibrate(px[:11])
    with pytest.raises(ValueError, match="finite"):
        calibrate(np.where(np.arange(24).reshape(12, 2) == 5, np.nan, px))


def _calibration():
    u, v = CameraModel(H=H_TRUE).world_to_pixel(*marker_world_points().T)
    return calibrate(np.column_stack((u, v)) + 0.3, date="2026-05-01T10:00:00+00:00")


def test_save_and_load_keeps_other_tables(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(
        'name = "rig-1"\n\n[motor]\nzero = 0.125\nsign = -1\n\n[motor.limits]\nv = 3.0\n'
    )
    cal = _calibration()
    save_calibration(path, cal)
    data = tomllib.loads(path.read_text())
    assert data["name"] == "rig-1"
    assert data["motor"] == {"zero": 0.125, "sign": -1, "limits": {"v": 3.0}}
    assert data["camera"]["date"] == "2026-05-01T10:00:00+00:00"
    back = load_calibration(path)
    assert back == cal  # floats survive repr() exactly
    save_calibration(path, back)  # replacing an existing [camera] table
    assert load_calibration(path) == cal
    empty = tmp_path / "empty.toml"
    empty.write_text('name = "rig-2"\n')
    assert load_calibration(empty) is None  # not calibrated yet


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda t: t.update(H=[[1.0, 0.0], [0.0, 1.0]]), "camera.H"),
        (lambda t: t["H"][0].__setitem__(0, "nan"), "camera.H"),
        (lambda t: t.update(H=[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]), "camera.H"),
        (lambda t: t.pop("date"), "camera.date: missing"),
        (lambda t: t.update(date="yesterday"), "camera.date"),
        (lambda t: t.update(rms_mm="nan"), "camera.rms_mm"),
        (lambda t: t.update(max_mm="big"), "camera.max_mm"),
        (lambda t: t.update(points=[[0.0, 0.0, 1.0]]), "camera.points"),
        (lambda t: t["points"][2].__setitem__(3, "inf"), "camera.points"),
    ],
)
def test_corrupt_calibration_names_the_field(tmp_path, edit, field):
    table = _calibration().to_table()
    edit(table)
    path = tmp_path / "rig.toml"
    # The writer refuses nan and inf; a hand-edited file may still hold them.
    path.write_text(dumps({"camera": table}).replace('"nan"', "nan").replace('"inf"', "inf"))
    with pytest.raises(ValueError, match=field):
        load_calibration(path)


def test_truncated_file_is_a_value_error(tmp_path):
    path = tmp_path / "rig.toml"
    save_calibration(path, _calibration())
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"not valid TOML|camera\."):
        load_calibration(path)


def test_terminal_calibration_with_rendered_markers():
    """The scripted user turns the beam and shows each marker; the rendered camera sees it."""
    cam = CameraModel(H=H_TRUE)
    marker = Params.thesis().replace(r2=0.004)  # a 8 mm marker rendered as the "ball"
    steps = marker_steps()
    state = {"step": -1, "t": 0.0}
    prompts, out = [], []

    def input_fn(prompt):
        prompts.append(prompt)
        state["step"] += 1
        return ""

    def scene():
        state["t"] += 0.01
        angle, d = steps[state["step"]]
        return state["t"], angle, (d * math.cos(angle), d * math.sin(angle))

    source = RenderedCameraSource(scene, camera=cam, params=marker, noise_std=3.0, seed=1)
    detector = BallDetector(DetectorConfig(downsample=4, min_area=10))
    cal = run_terminal_calibration(source, detector, input_fn, out.append, samples=5)
    assert len(prompts) == 12
    assert "Step 4/12" in prompts[3] and "60 deg" in prompts[3] and "60 mm" in prompts[3]
    assert cal.rms_mm < 0.05  # sub-pixel markers through the perspective camera
    assert _map_error_mm(cal.camera(), cam, 0.12) < 0.3
    assert "RMS" in out[-1]


def test_terminal_calibration_retries_a_missed_step_and_can_abort():
    answers = iter(["", "q"])
    source = RenderedCameraSource(lambda: (0.0, 0.0, None))  # marker never visible
    out = []
    with pytest.raises(RuntimeError, match="aborted"):
        run_terminal_calibration(
            source, BallDetector(), lambda _: next(answers), out.append, samples=3, max_frames=4
        )
    assert "found in 0 of 4 frames" in out[-1]
    with pytest.raises(ValueError, match="samples"):
        run_terminal_calibration(source, BallDetector(), samples=0)


def test_calibration_record_rejects_bad_h_directly():
    with pytest.raises(ValueError, match=r"camera\.H"):
        Calibration(H=np.zeros((3, 3)), date="2026-01-01", rms_mm=0, max_mm=0, points=())
