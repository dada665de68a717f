"""Throw: the planner's prediction and a small version of benchmarks/throw_success.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.control.throw import ThrowBehaviour, ThrowPlanner, predict_landing
from server.control.trajectory import run_behaviour
from sim import Params, Plant
from sim.sensors import SensorSettings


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


def _perturbed(seed: int) -> Params:
    rng = np.random.default_rng(seed)
    base = Params.thesis()
    keys = ("m2", "r2", "I1", "b1", "b2", "d1", "r1")
    return base.replace(**{k: getattr(base, k) * (1 + rng.uniform(-0.05, 0.05)) for k in keys})


@pytest.mark.parametrize("seed", range(5))
def test_throw_is_caught_and_balanced_on_a_perturbed_plant_with_the_camera(plan, seed):
    plant = Plant(
        _perturbed(seed),
        x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": -0.05, "d_dot": 0.0},
    )
    run = run_behaviour(ThrowBehaviour(plan), plant, 3.0, sensors=SensorSettings(), seed=seed)
    kinds = [e.kind for e in run.events]
    assert kinds[0] == "liftoff" and "impact" in kinds and "lost" not in kinds
    assert not run.failed and run.done
    assert run.final.contact == "flat" and run.final.face == "top"
    assert abs(run.final.d - 0.05) < 0.003
    phases = list(dict.fromkeys(run.phase))
    assert phases == ["approach", "wind-up", "launch", "flight", "catch", "balance"]
