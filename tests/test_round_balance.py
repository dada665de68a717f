"""Rounded-end balancing: a small version of benchmarks/delay_margin.py and its physics."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from server.control.discrete import zoh as discretize
from server.control.round_balance import TIP_CONTROLLER, RoundBalanceBehaviour
from server.control.tip_kalman import TipKalman
from server.control.tip_limits import min_peak_alpha, tip_floor
from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.trials import tip_trial
from sim import Params, linearize
from sim.params import IDENTIFIED_B2

IDENTIFIED = Params.thesis().replace(b2=IDENTIFIED_B2)


@pytest.mark.parametrize("seed", range(2))
def test_lqr_with_kalman_holds_the_ball_with_the_default_camera(seed):
    run = tip_trial(IDENTIFIED, "lqr", 0.03, seed, 4.0)
    assert not run.failed
    assert run.final.contact == "rounded" and run.final.end == "right"
    late = run["alpha"][len(run["alpha"]) // 2 :]
    # the ball wanders along the family of balanced states (alpha = -(theta - pi/2))
    # driven by the camera noise: a few mm around the tip, rms below 0.2 rad
    assert np.sqrt(np.mean(late**2)) < 0.2 and np.abs(late).max() < 0.6
    assert run["normal_force"].min() > 0.15  # of m2 g = 0.32 N: never near lift-off
    assert np.abs(run["tau"]).max() <= 0.1 + 1e-12


def test_the_delay_margin_trial_is_the_lab_loop():
    """tip_trial runs the balance-round exercise as the lab does (LabCore on SimRig through
    run_virtual: command latency, encoder steps, the supervisor's estimate), not a copy of
    the loop: tick for tick the same telemetry as the shipped preset on the same plant."""
    trial = tip_trial(IDENTIFIED, TIP_CONTROLLER, 0.03, 0, 1.0, alpha0=0.0)
    core = LabCore(find_preset("balance-round"), seed=0, params=IDENTIFIED)
    rows: list[dict] = []
    try:
        run_virtual(core, 1.0, rows.append)
    finally:
        core.close()
    assert len(trial.samples) == len(rows) == 200
    for column in ("theta", "theta_dot", "alpha", "tau", "normal_force"):
        np.testing.assert_array_equal(trial[column], [r[column] for r in rows], err_msg=column)
    # the encoder's 16384 counts per turn: theta is whole counts (no harness's true angle)
    counts = trial["theta"] / (2 * np.pi / 16384)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)


def test_lqr_fails_beyond_its_delay_margin():
    run = tip_trial(IDENTIFIED, "lqr", 0.09, 0, 4.0)
    assert run.failed == "ball fell off"


def test_pid_fails_with_the_thesis_90_ms_loop():
    run = tip_trial(IDENTIFIED, "pid", 0.09, 0, 2.0)
    assert run.failed and run["t"][-1] < 1.0


@pytest.mark.filterwarnings("ignore:Badly conditioned")
def test_tuned_ball_friction_puts_a_zero_next_to_the_unstable_pole():
    """Why the default model cannot be balanced: tau -> psi = theta + alpha."""
    for params, zero_range, pole_range in (
        (Params.thesis(), (8.0, 8.5), (9.5, 9.9)),
        (IDENTIFIED, (0.2, 0.35), (16.5, 17.1)),
    ):
        A, B = linearize("revolving", params)
        C = np.array([[1.0, 0.0, 1.0, 0.0]])
        zeros, poles, _ = scipy.signal.ss2zpk(A, B, C, np.zeros((1, 1)))
        rhp_zero = max(z.real for z in zeros if abs(z) < 1e3)
        assert zero_range[0] < rhp_zero < zero_range[1]
        assert pole_range[0] < max(poles.real) < pole_range[1]


def test_default_model_is_balanced_with_a_noise_free_camera_only():
    """The tuned b2 leaves the tip stabilizable: a noise-free camera with the default 30 ms
    latency holds it; the default camera's 0.25 mm noise walks the ball off."""
    quiet = tip_trial(Params.thesis(), "lqr", 0.03, 0, 4.0, noise=0.0)
    assert not quiet.failed and quiet.final.contact == "rounded"
    noisy = tip_trial(Params.thesis(), "lqr", 0.03, 0, 4.0)
    assert noisy.failed == "ball fell off" and noisy["t"][-1] < 2.0


def test_lqg_floor_of_the_default_plant_is_fifty_times_the_identified_one():
    """No controller keeps rms alpha below the floor; the tuned b2 raises it ~50-fold."""
    default = tip_floor(Params.thesis(), latency=0.03)
    identified = tip_floor(IDENTIFIED, latency=0.03)
    assert 0.22 < default.alpha < 0.26 and identified.alpha < 0.006
    assert default.error < 0.007  # the estimate is good: the control must amplify it
    assert 0.06 < tip_floor(Params.thesis(), latency=0.03, output="psi").rms < 0.09
    # a five times quieter camera: about a third (the encoder's counts add their own)
    assert 0.06 < tip_floor(Params.thesis(), noise=0.00005, latency=0.03).alpha < 0.08
    # more latency, more wander
    assert tip_floor(Params.thesis(), latency=0.09).alpha > default.alpha


def test_any_torque_program_rolls_the_ball_far_on_the_default_plant():
    """From alpha = 0.02 rad with the full state: 15 times that on the default plant."""
    assert 0.28 < min_peak_alpha(Params.thesis(), 0.02) < 0.31
    assert 0.37 < min_peak_alpha(Params.thesis(), 0.02, torque_limit=0.1) < 0.41
    assert min_peak_alpha(IDENTIFIED, 0.02) < 0.02


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="controller"):
        RoundBalanceBehaviour(IDENTIFIED, "mpc")
    with pytest.raises(ValueError, match="torque_limit"):
        RoundBalanceBehaviour(IDENTIFIED, torque_limit=0.0)
    with pytest.raises(ValueError, match="noise"):
        tip_floor(IDENTIFIED, noise=0.0)
    with pytest.raises(ValueError, match="output"):
        tip_floor(IDENTIFIED, output="theta")
    with pytest.raises(ValueError, match="alpha0"):
        min_peak_alpha(IDENTIFIED, 0.0)
    A, B = linearize("revolving", IDENTIFIED)
    with pytest.raises(ValueError, match="torque_noise"):
        TipKalman(A, B, 0.01, torque_noise=-1.0)
    with pytest.raises(ValueError, match=r"command_latency: must be within \[0, 0.001\] s"):
        TipKalman(A, B, 0.01, command_latency=0.002)
    with pytest.raises(ValueError, match="latency_spread"):
        TipKalman(A, B, 0.01, latency_spread=-1e-4)


def test_lqg_floor_matches_a_monte_carlo_of_the_same_loop():
    """The covariance propagation of tip_floor against a simulation of its controller."""
    params, latency, rho, noise = Params.thesis(), 0.01, 1e-2, 0.00025
    floor = tip_floor(params, noise, latency=latency, rho=rho)
    A, B = linearize("revolving", params)
    Phi, Gam = discretize(A, B, 0.005)
    g = Gam[:, 0]
    delay, n = 2, 6  # 10 ms of latency: alpha two ticks old
    F = np.zeros((n, n))
    F[:4, :4], F[4, 2], F[5, 4] = Phi, 1.0, 1.0
    G = np.r_[g, 0.0, 0.0]
    S = scipy.linalg.solve_discrete_are(Phi, Gam, np.diag([1e-9, 1e-9, 1.0, 1e-9]), [[rho]])
    K = np.r_[np.linalg.solve(rho + Gam.T @ S @ Gam, Gam.T @ S @ Phi)[0], 0.0, 0.0]
    v_enc, v_cam = (2 * np.pi / 16384) ** 2 / 12, (noise / params.R) ** 2
    rng = np.random.default_rng(0)
    x, xh, P = np.zeros(n), np.zeros(n), np.eye(n) * 1e-2
    alphas = []
    for k in range(60000):
        for row, v in [(0, v_enc)] + ([(3 + delay, v_cam)] if k % 6 == 0 else []):
            y = x[row] + rng.normal() * np.sqrt(v)
            gain = P[:, row] / (P[row, row] + v)
            xh = xh + gain * (y - xh[row])
            P = P - np.outer(gain, P[row])
        if k >= 1000:
            alphas.append(x[2])
        u = -K @ xh
        x = F @ x + G * (u + 1e-6 * rng.normal())
        xh = F @ xh + G * u
        P = F @ P @ F.T + 1e-12 * np.outer(G, G)
    assert np.sqrt(np.mean(np.square(alphas))) == pytest.approx(floor.alpha, rel=0.1)


def test_tip_kalman_applies_a_late_frame_as_if_it_had_come_on_time():
    A, B = linearize("revolving", IDENTIFIED)
    rng = np.random.default_rng(3)
    readings = [(0.005 * k, *rng.normal(0, 1e-3, 2), rng.normal(0, 0.01)) for k in range(12)]
    on_time, late = TipKalman(A, B, 0.01), TipKalman(A, B, 0.01)
    for f in (on_time, late):
        f.reset(np.zeros(4), np.eye(4) * 1e-2, 0.0)
    for k, (t, th, thd, tau) in enumerate(readings):
        on_time.tick(t, th, thd, tau)
        late.tick(t, th, thd, tau)
        if k == 3:
            assert on_time.correct(0.02, t, seq=0)
        if k == 9:  # the same frame, 30 ms late
            assert late.correct(0.02, readings[3][0], seq=0)
            assert not late.correct(0.02, readings[3][0], seq=0)  # a duplicate
    np.testing.assert_allclose(late.x, on_time.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(late.P, on_time.P, rtol=1e-9, atol=1e-15)


def test_reading_the_ball_from_the_beam_outlasts_the_camera_latency():
    """lqr-beam: the encoder sees the ball's push on the beam, so 60 ms of camera latency
    still holds it for 10 s (identified b2, exact model), where the camera-only LQR loses
    it (its margin is 45 ms: benchmarks/delay_margin.py)."""
    run = tip_trial(IDENTIFIED, "lqr-beam", 0.06, 0, 10.0)
    assert not run.failed and run.final.contact == "rounded"
    assert np.sqrt(np.mean(np.square(run["alpha"][len(run.samples) // 2 :]))) < 0.2
    assert tip_trial(IDENTIFIED, "lqr", 0.06, 0, 10.0).failed == "ball fell off"


def test_reading_the_ball_from_the_beam_needs_the_beam_model():
    """With the plant's beam inertia 2 % off the model the beam's push misleads the
    filter at once: lqr-beam stops the balancing before the beam whips round, where the
    camera-only LQR (the encoder only an input of the ball's row) still holds."""
    plant = IDENTIFIED.replace(I1=IDENTIFIED.I1 * 1.02)
    off = tip_trial(IDENTIFIED, "lqr-beam", 0.03, 0, 4.0, plant=plant)
    assert (
        off.failed.startswith("beam faster than 1 rad/s: lqr-beam lost the ball")
        and off["t"][-1] < 0.5
    )
    assert np.abs(off["theta_dot"]).max() < 1.5 and off.final.contact == "rounded"
    held = tip_trial(IDENTIFIED, "lqr", 0.03, 0, 4.0, plant=plant)
    assert not held.failed and held.final.contact == "rounded"
