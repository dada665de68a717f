"""Transforms, PID/PD, cascade motor control and the thesis blocks, with numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim
from server.control.cascade import (
    CascadeController,
    CascadeGains,
    position_mode_gains,
)
from server.control.pid import PD, PID
from server.control.thesis_blocks import (
    THESIS_READING,
    DeadZone,
    GainReading,
    LinearEstimator,
    MovingMean,
    ThesisPID,
)
from server.control.transforms import (
    distance_to_world,
    end_angle,
    end_angle_to_world,
    signed_distance,
)
from tests.conftest import load_benchmark

P = sim.Params.thesis()
DT = 0.005


def _bench():
    return load_benchmark("thesis_pid_units")


# -- transforms ---------------------------------------------------------------------------
@pytest.mark.parametrize("theta", [-0.6, -0.1, 0.0, 0.3, 1.2, 2.5])
@pytest.mark.parametrize("d", [-0.08, -0.02, 0.0, 0.05])
def test_signed_distance_recovers_plant_d(theta: float, d: float) -> None:
    st = sim.Plant(x0={"contact": "flat", "theta": theta, "theta_dot": 0, "d": d, "d_dot": 0}).state
    assert signed_distance(st.x, st.y, theta) == pytest.approx(d, abs=1e-12)
    # P of (5.28) lies on the beam normal: the height does not change d
    assert signed_distance(st.x, st.y, theta, height=P.R) == pytest.approx(d, abs=1e-12)
    x, y = distance_to_world(d, theta, height=P.R)
    assert (x, y) == pytest.approx((st.x, st.y), abs=1e-12)


def test_distance_to_world_default_height_is_groove_and_bottom_face() -> None:
    assert distance_to_world(0.0, 0.0) == pytest.approx((0.0, 0.0243))
    assert distance_to_world(0.01, 0.0, face="bottom") == pytest.approx((0.01, -0.0243))
    with pytest.raises(ValueError, match="face"):
        distance_to_world(0.0, 0.0, face="side")


@pytest.mark.parametrize("end", ["right", "left"])
@pytest.mark.parametrize("theta", [0.0, 0.7, math.pi / 2, 2.0, -1.0])
@pytest.mark.parametrize("alpha", [-1.2, -0.3, 0.0, 0.4, 1.5])
def test_end_angle_recovers_plant_alpha(end: str, theta: float, alpha: float) -> None:
    x0 = {"contact": "rounded", "theta": theta, "theta_dot": 0, "alpha": alpha, "alpha_dot": 0}
    st = sim.Plant(x0={**x0, "end": end}).state
    assert end_angle(st.x, st.y, theta, end) == pytest.approx(alpha, abs=1e-12)
    x, y = end_angle_to_world(alpha, theta, end, height=P.R)
    assert (x, y) == pytest.approx((st.x, st.y), abs=1e-12)


@pytest.mark.parametrize("alpha", [-1.0, -0.2, 0.0, 0.3, 1.1])
def test_end_angle_equals_thesis_formula_at_vertical(alpha: float) -> None:
    theta = math.pi / 2
    x, y = end_angle_to_world(alpha, theta)
    px, py = 0.0, P.d1 / 2  # the right end's centre when the beam stands vertical
    assert end_angle(x, y, theta) == pytest.approx(-math.atan((x - px) / (y - py)), abs=1e-12)


# -- PID ----------------------------------------------------------------------------------
def test_pid_terms_and_derivative_on_measurement() -> None:
    pid = PID(2.0, 1.0, 0.5)
    pid.reset(measurement=0.0)
    # reference step: no derivative kick; the integral (forward Euler) counts from the next tick
    assert pid.update(1.0, 0.0, 0.01) == pytest.approx(2.0)
    # measurement moves by 0.1 in 0.01 s: D = -0.5 * 10; I = 1 * 1 * 0.01
    u = pid.update(1.0, 0.1, 0.01)
    assert u == pytest.approx(2 * 0.9 + 0.01 - 5.0)


def test_pid_measured_rate_and_filter() -> None:
    pid = PID(0.0, 0.0, 2.0)
    assert pid.update(0.0, 0.0, 0.01, rate=3.0) == pytest.approx(-6.0)
    f = PID(0.0, 0.0, 1.0, derivative_filter=0.09)
    f.reset(measurement=0.0)
    # a ramp of slope 1: the filtered rate approaches 1 with a = dt / (tau + dt) = 0.1
    outs = [f.update(0.0, 0.01 * (k + 1), 0.01) for k in range(3)]
    assert outs == pytest.approx([-0.1, -0.19, -0.271])


def test_pid_anti_windup_clamps_integral() -> None:
    pid = PID(1.0, 10.0, output_min=-1.0, output_max=1.0)
    for _ in range(100):
        assert pid.update(5.0, 0.0, 0.01) == 1.0
    # integral did not grow while saturated: back in range at once when the error flips
    assert pid.integral < 1.0
    assert pid.update(0.0, 0.5, 0.01) == pytest.approx(-0.5 + pid.integral + 0.05, abs=0.06)
    assert pid.update(0.0, 0.5, 0.01) < 0.6


def test_pid_bumpless_reset_and_pd() -> None:
    pid = PID(2.0, 1.0)
    pid.reset(output=0.3, error=0.1)
    assert pid.update(0.1, 0.0, 1e-9) == pytest.approx(0.3, abs=1e-6)
    pd = PD(2.0, 0.0)
    pd.reset(output=0.3, error=0.1)
    assert pd.update(0.1, 0.0, 0.01) == pytest.approx(0.2)  # no integral offset in a PD
    for bad in ({"dt": 0.0}, {"dt": math.nan}):
        with pytest.raises(ValueError, match="dt"):
            pid.update(0.0, 0.0, **bad)
    with pytest.raises(ValueError, match="kp"):
        PID(math.inf)
    with pytest.raises(ValueError, match="output_min"):
        PID(1.0, output_min=1.0, output_max=-1.0)


# -- cascade ------------------------------------------------------------------------------
def _angle_step(torque_law, ref: float = 0.1, n: int = 100, sub: int = 10):
    plant = sim.Plant(P, x0={"contact": "lost", "theta": 0.0, "theta_dot": 0.0}, max_step=1e-4)
    th, taus = [], []
    for _ in range(n):
        st = plant.state
        tau = torque_law(st)
        taus.append(tau)
        for _ in range(sub):
            th.append(plant.state.theta)
            plant.step(tau, DT / sub)
    th = np.array(th)
    t = np.arange(len(th)) * DT / sub
    rise = t[np.argmax(th >= 0.9 * ref)] - t[np.argmax(th >= 0.1 * ref)]
    return rise, (th.max() - ref) / ref, th[-1], max(np.abs(taus))


def test_cascade_step_response_rise_time_and_damping() -> None:
    ctrl = CascadeController()
    rise, overshoot, final, peak = _angle_step(
        lambda st: ctrl.update(0.1, st.theta, st.theta_dot, DT)
    )
    assert 0.050 <= rise <= 0.080
    assert overshoot < 0.01
    assert final == pytest.approx(0.1, abs=1e-4)
    assert peak <= ctrl.gains.torque_limit


def test_cascade_limits_velocity_and_torque() -> None:
    g = CascadeGains.default().__class__(kp_angle=30, kp_velocity=0.14, velocity_limit=2.0,
                                         torque_limit=0.2)  # fmt: skip
    ctrl = CascadeController(g)
    tau = ctrl.update(1.0, 0.0, 0.0, DT)
    assert ctrl.velocity_ref == 2.0 and tau == pytest.approx(0.2)
    with pytest.raises(ValueError, match="torque_limit"):
        CascadeGains(kp_angle=1, kp_velocity=1, torque_limit=0)


def test_position_mode_gains_reproduce_cascade() -> None:
    g = CascadeGains.default()
    pm = position_mode_gains(g)
    assert pm.kp == pytest.approx(g.kp_velocity * g.kp_angle)
    assert pm.kd == pytest.approx(g.kp_velocity)
    # the same step through the position-mode law, limited like the cascade
    rise, overshoot, _, _ = _angle_step(
        lambda st: float(np.clip(pm.kp * (0.1 - st.theta) - pm.kd * st.theta_dot, -1, 1))
    )
    assert 0.050 <= rise <= 0.080 and overshoot < 0.01


# -- thesis blocks --------------------------------------------------------------------------
def test_linear_estimator_follows_7_2_and_7_3() -> None:
    est = LinearEstimator()
    assert est.update(0.010, True) == 0.010
    assert est.update(0.010, False) == 0.010  # no velocity yet
    assert est.update(0.013, True) == pytest.approx(0.013)  # v = 3 mm / 30 ms = 0.1 m/s
    outs = [est.update(0.013, False) for _ in range(5)]
    assert outs == pytest.approx([0.013 + 0.1 * 0.005 * i for i in range(1, 6)])
    est.enabled = False
    assert est.update(0.013, False) == 0.013


def test_moving_mean_and_dead_zone() -> None:
    mm = MovingMean()
    outs = [mm.update(float(u)) for u in range(1, 9)]
    assert outs == pytest.approx([1, 1.5, 2, 2.5, 3, 3.5, 4.5, 5.5])
    assert MovingMean(enabled=False).update(7.0) == 7.0
    dz = DeadZone()
    assert dz.apply(0.0014) == 0.0 and dz.apply(-0.0014) == 0.0
    assert dz.apply(0.0016) == 0.0016
    assert DeadZone(enabled=False).apply(0.001) == 0.001


def test_thesis_pid_reading_and_sign() -> None:
    assert ThesisPID.si_gains(0.0031, 0.0021, 0.0029) == pytest.approx((3.1, 2.1, 2.9))
    assert GainReading("mm", "deg", -1).scale == pytest.approx(1000 * math.pi / 180)
    assert GainReading("m", "rad", 1).scale == 1.0
    pid = ThesisPID()
    # ball 20 mm on the +d side of the reference: tilt counter-clockwise, 3.1 rad/m * 0.02 m
    assert pid.update(0.0, 0.02, DT) == pytest.approx(0.062)
    pid.reset()
    assert pid.update(0.0, 0.001, DT) == 0.0  # inside the dead zone
    with pytest.raises(ValueError, match="error_unit"):
        GainReading("cm", "rad", 1)


def test_unit_reading_of_7_1_balances_only_as_documented() -> None:
    bench = _bench()
    # steps 0 -> +20 -> 0 -> -20 -> 0 mm, 10 s each (the benchmark's program)
    res = bench.run_thesis_pipeline(THESIS_READING)
    assert not res.lost
    assert max(bench.tail_errors(res)) < bench.HOLD
    for other in (GainReading("mm", "rad", 1), GainReading("mm", "deg", -1)):
        res = bench.run_thesis_pipeline(other)
        assert res.lost or max(bench.tail_errors(res)) > bench.HOLD, other.name
