"""Delay-compensating Kalman filter and LQR with integral action, with numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim
from server.control.discrete import zoh as discretize
from server.control.kalman import BallKalman, DelayedKalman
from server.control.lqr import balancing_lqr, lqr, revolving_lqr
from tests.conftest import load_benchmark

DT = 0.005


def _bench():
    return load_benchmark("thesis_pid_units")


def _double_integrator(history: float = 0.25) -> DelayedKalman:
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    kf = DelayedKalman(A, B, np.array([[1.0, 0.0]]), np.diag([0.0, 0.5]), np.array([[1e-6]]),
                       history=history)  # fmt: skip
    kf.reset(np.zeros(2), np.diag([1e-4, 1e-2]))
    return kf


def test_delayed_measurements_give_the_same_estimate_as_timely_ones() -> None:
    """Applied at capture time and replayed, a late frame lands where a timely one would."""
    rng = np.random.default_rng(1)
    timely, late = _double_integrator(), _double_integrator()
    frames = []
    for k in range(1, 121):
        t = k * DT
        u = np.array([math.sin(3 * t)])
        timely.predict(u, DT)
        late.predict(u, DT)
        if k % 6 == 0:
            z = 0.5 * t**2 * 0.1 + 1e-3 * rng.standard_normal()
            timely.correct(z, t, seq=k)
            frames.append((t + 0.030, z, t, k))  # arrives 30 ms later
        while frames and frames[0][0] <= t + 1e-12:
            _, z, tc, seq = frames.pop(0)
            assert late.correct(z, tc, seq=seq)
    # the last frame has not reached the late filter: bring it in, then compare
    for _, z, tc, seq in frames:
        late.correct(z, tc, seq=seq)
    np.testing.assert_allclose(late.x, timely.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(late.P, timely.P, rtol=1e-9, atol=1e-15)


def test_measurement_between_ticks_is_applied_at_its_time() -> None:
    kf = _double_integrator()
    for _ in range(4):
        kf.predict(np.array([0.0]), DT)
    kf.correct(0.01, 0.0075)  # between the 1st and 2nd tick
    # one more at a later in-between time lands on the inserted node, not before it
    assert kf.correct(0.011, 0.0085)
    assert kf.counters.applied == 2


def test_bad_measurements_are_counted_and_ignored() -> None:
    kf = _double_integrator(history=0.05)
    for _ in range(20):
        kf.predict(np.array([0.0]), DT)
    x = kf.x.copy()
    assert not kf.correct(None, 0.09, seq=1)  # frame without the ball
    assert not kf.correct(math.nan, 0.09, seq=2)
    assert kf.correct(0.001, 0.09, seq=3)
    assert not kf.correct(0.001, 0.09, seq=3)  # same frame again
    assert not kf.correct(0.002, 0.09, seq=4)  # same capture time
    assert not kf.correct(0.002, 0.08, seq=5)  # older than the last applied
    assert not kf.correct(0.002, 0.5, seq=6)  # from the future
    c = kf.counters
    assert (c.applied, c.no_ball, c.duplicate, c.out_of_order, c.future) == (1, 2, 2, 1, 1)
    kf2 = _double_integrator(history=0.05)
    for _ in range(20):
        kf2.predict(np.array([0.0]), DT)
    assert not kf2.correct(0.001, 0.01)  # beyond the 50 ms history
    assert kf2.counters.too_old == 1
    np.testing.assert_array_equal(kf2.x, x)


def test_lqr_double_integrator_and_controllability() -> None:
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    res = lqr(A, B, np.eye(2), np.eye(1))
    np.testing.assert_allclose(res.K, [[1.0, math.sqrt(3.0)]], rtol=1e-9)
    assert np.all(res.poles.real < 0)
    with pytest.raises(ValueError, match="not controllable"):
        lqr(np.diag([1.0, 2.0]), np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))
    with pytest.raises(ValueError, match="R"):
        lqr(A, B, np.eye(2), -np.eye(1))


def test_design_poles_are_stable_for_both_modes() -> None:
    for mode, design in (("balancing", balancing_lqr), ("revolving", revolving_lqr)):
        A, B = sim.linearize(mode)
        _, res = design(A, B, DT)
        assert np.max(np.abs(res.poles)) < 0.999, mode

    # the revolving controller holds the ball above the end's centre: theta = pi/2 - alpha_ref
    ctrl, _ = revolving_lqr(*sim.linearize("revolving"), DT)
    np.testing.assert_allclose(ctrl.x_per_ref, [-1.0, 0.0, 1.0, 0.0], atol=1e-9)
    p = sim.Params.thesis()  # and the motor carries the ball's weight on the lever d1/2
    assert ctrl.u_per_ref == pytest.approx(p.m2 * p.g * p.d1 / 2, rel=1e-3)


def test_discretize_matches_exact_double_integrator() -> None:
    Phi, Gam = discretize(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), 0.1)
    np.testing.assert_allclose(Phi, [[1.0, 0.1], [0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(Gam, [[0.005], [0.1]], atol=1e-12)


def _lqr_kalman_step(seed: int, step: float = 0.05, duration: float = 4.0):
    bench = _bench()
    A, B = sim.linearize("balancing")
    ctrl, _ = balancing_lqr(A, B, DT)
    kf = BallKalman(A, B)
    x0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
    plant = sim.Plant(x0=x0, max_step=DT)
    camera = bench.DelayedCamera(period=0.030, latency=0.030, noise=5e-4, seed=seed)
    n = round(duration / DT)
    d, est = np.zeros(n), np.zeros(n)
    prev, tau = None, 0.0
    for k in range(n):
        st = plant.state
        assert st.contact == "flat", f"ball left the face at {k * DT:.3f} s"
        if prev is not None:  # the interval's mean encoder values and its torque
            kf.predict(0.5 * (prev[0] + st.theta), 0.5 * (prev[1] + st.theta_dot), tau, DT)
        frame = camera.sense(k * DT, plant)
        if frame is not None:
            kf.correct(frame.d, frame.t_capture, frame.seq)
        tau = ctrl.update(np.array([st.theta, st.theta_dot, kf.d, kf.d_dot]), step, DT)
        prev = (st.theta, st.theta_dot)
        d[k], est[k] = st.d, kf.d
        plant.step(tau, DT)
    t = np.arange(n) * DT
    return bench.settling_times(t, d, np.full(n, step))[0], d, est, kf


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lqr_kalman_settles_50mm_step_within_2mm_in_3s(seed: int) -> None:
    settle, d, est, kf = _lqr_kalman_step(seed)
    assert settle < 3.0
    assert np.max(np.abs(d[-200:] - 0.05)) < 2e-3
    # the filter tracks the true position to better than the camera noise at rest
    assert np.sqrt(np.mean((est[-200:] - d[-200:]) ** 2)) < 5e-4
    assert kf.counters.applied == 133 and kf.counters.too_old == 0


def test_zero_integral_weight_designs_plain_state_feedback() -> None:
    from server.control.lqr import design_tracking_lqr

    A, B = sim.linearize("balancing")
    ctrl, res = design_tracking_lqr(A, B, 2, np.array([100.0, 0.01, 2e5, 10.0]), 0.0, 400.0, DT)
    assert ctrl.ki == 0.0
    assert np.all(np.abs(res.poles) < 1.0)  # stable (z-plane)
    assert len(res.poles) == 4
