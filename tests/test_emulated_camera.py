"""The emulated rig's camera is a realistic one by default: the thesis's +-0.5 mm of d at
rest, the ball blurred over the exposure, frames arriving with jitter, all from the seed."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import numpy as np
import pytest

from server.headless import find_preset, run_preset
from server.rig.detect import BallDetector
from server.rig.emulated import EXACT, CameraEffects, EmulatedRig, build_emulated_rig

AT_REST = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
FRAME = 0.03  # s, the default frame period


@contextlib.contextmanager
def emulated(**kw) -> Iterator[EmulatedRig]:
    rig = build_emulated_rig(**kw)
    try:
        yield rig
    finally:
        rig.close()


def _frames(rig: EmulatedRig, n: int) -> list:
    """The next ``n`` camera measurements (the beam is left alone: no motor traffic)."""
    got = []
    while len(got) < n:
        seen = rig.delivered
        rig.advance(rig.emulator.t + FRAME)
        if rig.delivered > seen:
            got.append(rig.measurement)
    return got


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_d_at_rest_fluctuates_half_a_millimetre(seed):
    """Thesis 7.2: the ball at rest, d measured +-0.5 mm around it (2 standard
    deviations here). Measured over 200 frames: std 0.24-0.27 mm, 95 % of the
    deviations within 0.49-0.59 mm for seeds 1-3."""
    with emulated(seed=seed, x0=AT_REST) as rig:
        d = np.array([m.x for m in _frames(rig, 200)])  # level beam: d = x
        assert rig.truth().d == 0.0 and rig.truth().contact == "flat"  # the ball never moved
    assert 0.20e-3 < d.std() < 0.30e-3
    assert 0.40e-3 < np.percentile(np.abs(d), 95) < 0.65e-3  # the truth is d = 0
    assert abs(d.mean()) < 0.06e-3  # no bias: 200 frames average to within 3 standard errors


def test_the_seed_changes_the_measurements():
    figures = {}
    for seed in (1, 2, 3):
        with emulated(seed=seed, x0=AT_REST) as rig:
            figures[seed] = tuple(round(m.x, 12) for m in _frames(rig, 20))
    assert len(set(figures.values())) == 3
    with emulated(seed=2, x0=AT_REST) as rig:  # the same seed: the same frames
        assert tuple(round(m.x, 12) for m in _frames(rig, 20)) == figures[2]


def test_without_shake_pixel_noise_alone_moves_d_by_hundredths_of_a_mm():
    """Why the shake is there: sensor noise moves the centroid far less than +-0.5 mm."""
    with emulated(seed=1, x0=AT_REST, effects=CameraEffects(shake=0.0)) as rig:
        d = np.array([m.x for m in _frames(rig, 100)])
    assert 0.005e-3 < d.std() < 0.05e-3  # measured: 0.012 mm


def test_a_moving_ball_is_blurred_over_the_exposure():
    """A ball rolling at 1 m/s moves 5 mm (7.5 px) in the 5 ms exposure: its image is
    that much longer along the beam, and its centroid is the exposure's middle."""
    rolling = {**AT_REST, "d": -0.03, "d_dot": 1.0}
    widths, xs = {}, {}
    for name, effects in (("blurred", CameraEffects(0.0, 0.0, 0.005, 0.0)), ("sharp", EXACT)):
        with emulated(x0=rolling, effects=effects, latency=0.006) as rig:
            rig.advance(0.006)  # the frame exposed at 0 arrives at 6 ms
            m, frame = rig.measurement, rig.hardware.newest_frame
            # stamped at the exposure's middle, where the blurred ball is
            assert m.seq == 0 and m.found and m.t_capture == 0.5 * effects.exposure
            mask = BallDetector().grey(frame.image) > 5.0  # the blur's faint ends too
            cols = np.flatnonzero(mask.any(axis=0))
            widths[name], xs[name] = cols.max() - cols.min() + 1, m.x
    assert widths["blurred"] - widths["sharp"] == pytest.approx(7.5, abs=1.5)  # px; measured 8
    # m: the ball 2.5 ms on (measured 2.43 mm: the ball slows on the damped groove)
    assert xs["blurred"] - xs["sharp"] == pytest.approx(0.0025, abs=0.0004)


def test_frames_arrive_with_jitter_in_order():
    with emulated(seed=4, x0=AT_REST) as rig:
        got = _frames(rig, 150)
    delay = np.array([m.t_available - m.t_capture for m in got])
    captured = np.array([m.t_capture for m in got])
    assert np.allclose(np.diff(captured), FRAME)  # the sensor's frame clock is steady
    arrives = 0.030 - 0.5 * CameraEffects().exposure  # the latency from the exposure's middle
    assert delay.min() >= arrives - 1e-12  # never sooner than the latency
    assert 0.0015 < delay.mean() - arrives < 0.0025  # exponential, mean 2 ms
    assert delay.max() - delay.min() > 0.005  # a real spread, not a constant delay
    assert np.all(np.diff([m.t_available for m in got]) > 0)  # and in order


def test_flyingball_run_on_the_emulated_rig_differs_between_seeds():
    """Before: seeds 1-3 gave the same figures to every digit on the emulated rig."""
    preset = find_preset("lqr")  # no dead zone: the controller answers the noise
    rms = [run_preset(preset, 2.0, seed, rig="emulated")["rms_error"] for seed in (1, 2, 3)]
    assert len(set(rms)) == 3
    assert all(math.isfinite(r) and r < 0.03 for r in rms)  # m: the ball is balanced
