"""Throw: the planner's prediction, the predictor's history, and a 5-seed version of
benchmarks/throw_success.py (the throw preset through LabCore on SimRig)."""

from __future__ import annotations

import math

import pytest

from server.control.model_predictor import ModelPredictor
from server.control.throw import ThrowPlanner, predict_landing
from server.control.timing import LOOP_PERIOD as LOOP_DT
from sim import Params, Plant
from sim.sensors import Frame
from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def plan():
    return ThrowPlanner().plan(-0.05, 0.05)


def test_plan_lands_on_target_and_flight_is_a_parabola(plan):
    assert plan.landing_x == pytest.approx(0.05, abs=1e-4)
    assert plan.launch_amplitude < 0  # a throw to the right turns the beam clockwise
    x, y, vx, vy = plan.liftoff
    assert vy > 0.5 and vx > 0
    assert plan.flight[0] == pytest.approx((x, y))
    assert plan.flight[-1][0] == pytest.approx(plan.landing_x)
    assert plan.flight[-1][1] == pytest.approx(Params.thesis().R, abs=1e-9)
    apex = max(p[1] for p in plan.flight)
    assert apex == pytest.approx(y + vy**2 / (2 * 9.807), rel=0.02)


def test_open_loop_waveform_reproduces_the_predicted_liftoff(plan):
    planner = ThrowPlanner()
    t_lift, state = planner._liftoff(-0.05, plan.waveform)
    assert t_lift == pytest.approx(plan.liftoff_time)
    assert state == pytest.approx(plan.liftoff)


@pytest.mark.parametrize(
    ("release", "target", "field"),
    [(0.09, 0.0, "release_d"), (-0.05, math.nan, "target_d"), (0.05, 0.06, "target_d")],
)
def test_bad_points_name_the_field(release, target, field):
    with pytest.raises(ValueError, match=field):
        ThrowPlanner().plan(release, target)


def test_predict_landing_matches_free_fall():
    t, x, vy = predict_landing(0.0, 0.1, 0.2, 0.0, 0.0, 9.807)
    assert t == pytest.approx(math.sqrt(0.2 / 9.807))
    assert x == pytest.approx(0.2 * t)
    assert vy == pytest.approx(-9.807 * t)
    assert predict_landing(0.0, 0.0, 0.0, -1.0, 0.1, 9.807) is None


def _benchmark():
    return load_benchmark("throw_success")


@pytest.mark.parametrize("seed", range(5))
def test_throw_preset_is_caught_and_balanced_through_the_lab_on_a_perturbed_plant(seed):
    """The preset on SimRig with the full sensor model, as benchmarks/throw_success.py."""
    result = _benchmark().trial(seed)
    assert result["landed"] and result["caught"] and not result["lost"]
    assert not result["failed"]
    assert result["error"] <= 0.003  # over the last 0.5 s of the run
    assert result["phases"] == ["approach", "wind-up", "launch", "flight", "catch", "balance"]


def test_model_predictor_keeps_half_a_second_and_still_tracks():
    """History is bounded (one tick per update otherwise, for the whole session)."""
    params = Params.thesis()
    rest = Plant(
        params, x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
    )
    x, y = rest.state.x, rest.state.y
    pred = ModelPredictor(params)
    pred.start(rest.state, 0.0)
    frames = []
    for k in range(600):  # 3 s at 200 Hz, a frame every 30 ms arriving 30 ms late
        t = k * LOOP_DT
        if k % 6 == 0:
            frames.append(Frame(k // 6, t, t + 0.03, True, x + 0.001, y))
        frame = next((f for f in reversed(frames) if f.t_available <= t + 1e-9), None)
        est = pred.update(t, 0.0, 0.0, frame, 0.0, 0.03)
        pred.applied(0.0)
    assert len(pred.history) == round(ModelPredictor.HISTORY / LOOP_DT)
    assert pred.history[-1][0] == pytest.approx(599 * LOOP_DT)
    assert est.d == pytest.approx(0.001, abs=1e-4)  # follows the frames' 1 mm offset


def test_model_predictor_does_not_step_twice_at_one_tick():
    """A behaviour's start and first update both ask for the estimate at the same tick."""
    rest = Plant(x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0})
    pred = ModelPredictor()
    pred.start(rest.state, 3.0)
    first = pred.update(3.0, 0.0, 0.0, None, 0.0, 0.03)
    again = pred.update(3.0, 0.0, 0.0, None, 0.5, 0.03)
    assert len(pred.history) == 1 and pred.plant.t == pytest.approx(3.0)
    assert again.theta_dot == first.theta_dot == 0.0
    pred.update(3.005, 0.0, 0.0, None, 0.0, 0.03)
    assert len(pred.history) == 2 and pred.plant.t == pytest.approx(3.005)
