"""The ball friction fitted to the ball's motion on the top face (before the revolve)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.control.friction_fit import MIN_FRAMES, FrictionFit
from sim import Params, Plant
from sim.model import Dynamics

DEFAULT = Params.thesis()
DT = 0.005


def _fit(
    scale: float, noise: float, tilt: float = 0.03, seed: int = 0, late: int = 0
) -> FrictionFit:
    """A plant with ``scale`` times the model's b2 under a slow tilt wave; frames every
    30 ms of the ball's d with ``noise`` m of Gaussian noise, each reaching the fit
    ``late`` ticks after its capture (the camera's latency); the fit on the nominal model."""
    plant = Plant(
        DEFAULT.replace(b2=DEFAULT.b2 * scale),
        x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.05, "d_dot": 0.0},
    )
    fit = FrictionFit(Dynamics(DEFAULT))
    rng = np.random.default_rng(seed)
    st = plant.state
    fit.start(0.0, st.theta, st.theta_dot)
    frames: dict[int, tuple[float, float]] = {}  # by the tick they reach the fit
    for k in range(1, 400 + late):
        t = k * DT
        # torque that drives the beam along theta = tilt sin(2 pi t / 2 s) (PD on it)
        ref = tilt * math.sin(math.pi * t)
        rate = tilt * math.pi * math.cos(math.pi * t)
        plant.step(0.5 * (ref - st.theta) + 0.05 * (rate - st.theta_dot), DT)
        st = plant.state
        fit.tick(t, st.theta, st.theta_dot)
        if k % 6 == 0 and k < 400:
            frames[k + late] = (t, st.d + noise * rng.normal())
        if k in frames:
            fit.frame(*frames.pop(k))
    return fit


@pytest.mark.parametrize("scale", [0.8, 1.0, 1.2])
def test_the_fit_recovers_the_plants_friction(scale):
    assert _fit(scale, noise=0.0).scale() == pytest.approx(scale, abs=0.005)


def test_camera_noise_leaves_the_fit_within_two_percent():
    fits = [_fit(1.1, noise=0.00025, seed=s).scale() for s in range(3)]
    assert fits == pytest.approx([1.1] * 3, abs=0.02)


def test_too_little_data_gives_no_estimate():
    fit = FrictionFit(Dynamics(DEFAULT))
    assert fit.scale() is None  # not started
    fit.start(0.0, 0.0, 0.0)
    for k in range(1, MIN_FRAMES):
        fit.tick(k * DT, 0.0, 0.0)
        fit.frame(k * DT, 0.05)
    assert fit.scale() is None  # too few frames
    for k in range(MIN_FRAMES, 3 * MIN_FRAMES):
        fit.tick(k * DT, 0.0, 0.0)
        fit.frame(k * DT, 0.05)
    assert fit.scale() is None  # enough frames, but the ball did not move


def test_a_ball_that_does_not_follow_the_model_is_not_fitted_at_the_grids_edge():
    """A ball moving against the tilt (not this model's friction at any scale)."""
    fit = FrictionFit(Dynamics(DEFAULT))
    fit.start(0.0, 0.0, 0.0)
    for k in range(1, 200):
        fit.tick(k * DT, 0.05, 0.0)  # tilted one way: the ball should roll towards -d
        fit.frame(k * DT, 0.05 + 0.0001 * k)  # it moves steadily towards +d
    assert fit.scale() is None


def test_frames_that_come_late_fit_as_if_they_came_at_their_capture():
    """A frame goes into the fit when it comes (the camera's latency after its capture),
    at its own capture time: the estimate is the one of frames that came at once."""
    at_once = _fit(1.1, noise=0.00025)
    late = _fit(1.1, noise=0.00025, late=7)
    assert late.n_frames == at_once.n_frames
    assert late.scale() == pytest.approx(at_once.scale(), rel=1e-9)


def test_a_frame_captured_after_the_newest_tick_counts_from_the_next_tick():
    fit = FrictionFit(Dynamics(DEFAULT))
    fit.start(0.0, 0.0, 0.0)
    fit.tick(DT, 0.0, 0.0)
    fit.frame(1.5 * DT, 0.05)  # stamped between this tick and the next
    assert fit.n_frames == 0
    fit.tick(2 * DT, 0.0, 0.0)
    assert fit.n_frames == 1
