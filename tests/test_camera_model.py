"""CameraModel: the default view of section 3.5, round trips, validation."""

import numpy as np
import pytest

from sim.camera import CameraModel


def test_default_orientation_is_upside_down_with_pivot_at_centre():
    cam = CameraModel.default()
    assert cam.world_to_pixel(0.0, 0.0) == pytest.approx((239.5, 239.5))
    # World +x (right in the scene) -> smaller u; world +y (up) -> larger v.
    u, v = cam.world_to_pixel(0.1, 0.0)
    assert (u, v) == pytest.approx((239.5 - 150.0, 239.5))
    u, v = cam.world_to_pixel(0.0, 0.1)
    assert (u, v) == pytest.approx((239.5, 239.5 + 150.0))
    # The beam end plus a ball (0.122 m from the pivot) stays inside the image at any angle.
    a = np.linspace(0, 2 * np.pi, 73)
    u, v = cam.world_to_pixel(0.122 * np.cos(a), 0.122 * np.sin(a))
    assert np.all((u > 20) & (u < 460) & (v > 20) & (v < 460))


def test_round_trip_with_perspective_and_arrays():
    H = np.array([[-1480.0, 25.0, 242.0], [12.0, 1510.0, 236.0], [0.3, -0.2, 1.0]])
    cam = CameraModel(H=H)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-0.15, 0.15, (2, 100))
    u, v = cam.world_to_pixel(x, y)
    assert u.shape == (100,)
    x2, y2 = cam.pixel_to_world(u, v)
    assert np.max(np.abs(x2 - x)) < 1e-12
    assert np.max(np.abs(y2 - y)) < 1e-12
    assert isinstance(cam.pixel_to_world(10.0, 20.0)[0], float)


def test_h_is_read_only_and_equality_by_value():
    cam = CameraModel.default()
    with pytest.raises(ValueError):
        cam.H[0, 0] = 1.0
    assert cam == CameraModel.default()
    assert cam != CameraModel.default(scale=1400.0)


@pytest.mark.parametrize(
    ("H", "match"),
    [
        (np.zeros((3, 3)), "invertible"),
        ([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]], "invertible"),
        (np.eye(2), "3x3"),
        ([[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]], "finite"),
    ],
)
def test_bad_homography_raises(H, match):
    with pytest.raises(ValueError, match=match):
        CameraModel(H=H)


def test_bad_size_raises():
    with pytest.raises(ValueError, match="width"):
        CameraModel(H=np.eye(3), width=0)
