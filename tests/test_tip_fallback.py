"""lqr-beam's fallback to the camera-only lqr when the beam's model is off (virtual clock)."""

from __future__ import annotations

import numpy as np
import pytest

from server.control.round_balance import FALLBACK_NOTE, FALLBACK_RATE
from server.trials import tip_trial
from sim import Params
from sim.params import IDENTIFIED_B2

IDENTIFIED = Params.thesis().replace(b2=IDENTIFIED_B2)


def test_a_wrong_beam_model_falls_back_to_lqr_and_keeps_the_ball():
    """The plant's beam inertia 5 % off the model: lqr-beam's filter chases a ball that is
    not there and the beam speeds up; past FALLBACK_RATE the balancing goes on as lqr in
    the same tick, says so once, and holds the ball 5 s."""
    plant = IDENTIFIED.replace(I1=IDENTIFIED.I1 * 1.05)
    run = tip_trial(IDENTIFIED, "lqr-beam", 0.03, 0, 5.0, alpha0=0.01, plant=plant)
    assert not run.failed and run.final.contact == "rounded"
    assert run.notes == [FALLBACK_NOTE] and run.behaviour.balancer.controller == "lqr"
    assert run["mode"][-1] == "balance_round" and run["t"][-1] > 4.9
    fast = np.flatnonzero(np.abs(run["theta_dot"]) > FALLBACK_RATE)
    assert 0 < run["t"][fast[0]] < 0.5  # caught at once, before the ball is lost
    # the ball stays on the end through the handover; lqr walks it, as lqr does
    assert np.abs(run["alpha"]).max() < 0.5


@pytest.mark.parametrize("seed", range(3))
def test_the_right_model_never_falls_back(seed):
    """With the beam's model right lqr-beam keeps its filter and the ball close."""
    run = tip_trial(IDENTIFIED, "lqr-beam", 0.03, seed, 5.0, alpha0=0.01)
    assert not run.failed and run.notes == [] and run.behaviour.balancer.controller == "lqr-beam"
    assert np.abs(run["theta_dot"]).max() < 0.5 * FALLBACK_RATE
    assert np.abs(run["alpha"]).max() < 0.1
    # the camera-only filter runs alongside: it agrees with lqr-beam's on the ball
    b = run.behaviour.balancer
    assert abs(b.kalman.d - b.tip.x[2]) < 0.05


def test_a_ball_lqr_too_would_lose_still_fails():
    """b1 four times the model's: lqr-beam falls back, and lqr loses the ball too: the
    hard failure stays ("ball fell off"), the beam levelled by the supervisor."""
    plant = IDENTIFIED.replace(b1=IDENTIFIED.b1 * 4)
    run = tip_trial(IDENTIFIED, "lqr-beam", 0.03, 0, 5.0, alpha0=0.01, plant=plant)
    assert run.notes == [FALLBACK_NOTE] and run.failed == "ball fell off"
