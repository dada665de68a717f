"""The loop's real periods reach the controllers: the camera's frame period (measured,
not the preset's nominal one) and the loop's period; a manoeuvre planned for the 200 Hz
loop is refused at another rate, naming the field."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from server.commands import CommandError
from server.control.manoeuvres import manoeuvre_factories
from server.control.model_predictor import ModelPredictor
from server.control.modes import Mode
from server.headless import find_preset
from server.lab import LabCore
from server.presets import Preset
from server.rigs import make_rig, rig_params
from sim import Plant
from sim.sensors import Frame

EXAMPLE_CONFIG = Path(__file__).resolve().parents[1] / "deploy" / "rig.example.toml"


def test_a_60_fps_rig_config_gives_the_thesis_estimator_the_true_ball_velocity():
    """The example rig config's camera runs at 60 fps while the preset says 30 ms: the
    linear estimator (7.2) must divide by the camera's 16.7 ms (with 30 ms its velocities
    were 0.56 of the truth). On the emulated rig: rendered frames, real detection."""
    preset = Preset.from_dict(
        {"name": "x", "pipeline": "thesis", "modes": ["hold", "balance"],
         "initial_mode": "balance", "reference": {"d": 0.0, "ball": 0.04},
         "sensor": {"noise": 0.0}, "gains": {"kp": 0.006, "ki": 0.0, "kd": 0.0}}
    )  # fmt: skip
    params = rig_params("emulated", EXAMPLE_CONFIG)
    rig = make_rig("emulated", preset, params, config=EXAMPLE_CONFIG)
    assert rig.frame_period == pytest.approx(1 / 60)
    core = LabCore(preset, rig=rig, params=params)
    times, truth, frames = [], [], []  # frames: (tick time, estimated velocity) when new
    last = None
    try:
        for k in range(round(1.5 / core.period)):
            t = k * core.period
            core.tick(t)
            times.append(t)
            truth.append(rig.truth().d_dot)
            est = core.supervisor.behaviour.estimator
            if est.i == 0 and math.isfinite(est.d_c) and (est.d_c, est.velocity) != last:
                last = (est.d_c, est.velocity)
                frames.append((t, est.velocity))
    finally:
        core.close()
    # the secant over the last frame interval is the velocity half a frame before the
    # capture, which is the preset's 30 ms of latency before the frame's arrival
    t_est, v_est = np.array(frames[5:]).T
    v_true = np.interp(t_est - 0.03 - 0.5 / 60, times, truth)
    moving = np.abs(v_true) > 0.01
    assert moving.sum() > 20  # the ball rolls back to the middle
    slope = float(v_est[moving] @ v_true[moving] / (v_true[moving] @ v_true[moving]))
    assert slope == pytest.approx(1.0, abs=0.1), slope
    assert core.supervisor.frame_period == pytest.approx(1 / 60, rel=0.02)


def test_the_measured_frame_period_is_not_doubled_by_dropped_frames():
    """The supervisor counts the frames between two arrivals (their sequence numbers):
    with 30 % of the frames lost the camera's period is still its 30 ms."""
    preset = Preset.from_dict({"name": "x", "sensor": {"drop_rate": 0.3}})
    core = LabCore(preset)
    try:
        for k in range(round(1.0 / core.period)):
            core.tick(k * core.period)
    finally:
        core.close()
    assert core.supervisor.frame_period == pytest.approx(0.03, rel=1e-6)


@pytest.mark.parametrize("name", ["throw", "revolve"])
def test_a_planned_manoeuvre_at_another_loop_rate_is_refused_naming_rate_hz(name):
    """The throw is planned at 5 ms ticks on the web side and the revolve's shipped plans
    are tracked per 5 ms tick: at 500 Hz the exercise runs (balancing), the event log
    says at its activation that the manoeuvre is disabled and why, and requesting it is
    refused with that reason; the lab stays in balance."""
    why = r"rate_hz: \w+ is planned for the 200 Hz loop only; this loop runs at 500 Hz"
    core = LabCore(find_preset("thesis-pid"), rate_hz=500.0)
    try:
        core.drain_events()
        core.apply({"type": "preset", "preset": find_preset(name).to_dict()})
        events = [e["message"] for e in core.drain_events() if e["kind"] == "error"]
        assert any(re.match(why + r" \(run the lab at rate_hz = 200 for \w+\): disabled", m)
                   for m in events), events  # fmt: skip
        for k in range(3):
            core.tick(k * core.period)
        with pytest.raises(CommandError, match=why):
            core.apply({"type": "mode", "mode": name})
        assert core.supervisor.mode == Mode.BALANCE
    finally:
        core.close()


def test_rounded_end_balancing_is_designed_for_the_loop_period():
    """At 500 Hz the tip LQR is discretized at 2 ms and the thesis estimator extrapolates
    in 2 ms steps (the factories ignored the period: 5 ms)."""
    entry = manoeuvre_factories(rig_params("sim"), 0.002)[Mode.BALANCE_ROUND]()
    behaviour = entry.balancer  # after the entry's steps (TipEntry), the tip controller
    assert behaviour.design.dt == pytest.approx(0.002)
    assert behaviour.linear.loop_period == pytest.approx(0.002)


@pytest.mark.parametrize("fps", [60.0, 1 / 0.03])
def test_the_predictors_rate_correction_is_per_frame_period_of_the_camera(fps):
    """The alpha-beta step adds ``rate_gain * e / T_c`` to the ball's speed: a first frame
    1 mm off a ball at rest gives 0.15 * 1 mm / T_c (it divided by 30 ms at any rate)."""
    rest = Plant(x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0})
    pred = ModelPredictor()
    pred.start(rest.state, 0.0)
    frame = Frame(0, 0.0, 0.0, True, rest.state.x + 0.001, rest.state.y)
    est = pred.update(0.0, 0.0, 0.0, frame, 0.0, 1 / fps)
    assert est.d_dot == pytest.approx(pred.rate_gain * 0.001 * fps, rel=1e-3)
    assert math.isfinite(est.d) and est.d == pytest.approx(pred.gain * 0.001, rel=1e-3)


def test_a_changed_camera_period_is_measured_afresh():
    """The teacher sets the simulated camera to 20 ms mid-run: the supervisor's period
    follows at once and is then the camera's (not the median of the old frames)."""
    core = LabCore(Preset.from_dict({"name": "x"}))
    try:
        for k in range(100):
            core.tick(k * core.period)
        assert core.supervisor.frame_period == pytest.approx(0.03, rel=1e-6)
        core.apply({"type": "sensor", "frame_period": 0.02})
        assert core.supervisor.frame_period == 0.02
        for k in range(100, 200):
            core.tick(k * core.period)
        assert core.supervisor.frame_period == pytest.approx(0.02, rel=1e-6)
    finally:
        core.close()


def test_a_camera_latency_beyond_the_ball_timeout_still_balances():
    """The teacher may set up to 0.3 s of camera latency; the ball-not-seen rule (0.2 s)
    counts from a frame's arrival, so at 0.25 s the ball at rest stays balanced instead of
    the beam levelling at the first tick (the rule counted from the capture time)."""
    preset = find_preset("thesis-pid").to_dict()
    preset["sensor"] = {**preset.get("sensor", {}), "latency": 0.25}
    preset["program"] = {"events": []}
    core = LabCore(Preset.from_dict(preset), rig="sim")
    try:
        for k in range(400):  # 2 s
            core.tick(k * core.period)
        assert core.supervisor.mode == Mode.BALANCE
        assert not [e for e in core.drain_events() if e["kind"] == "safety"]
    finally:
        core.close()
