"""sim.simulate: inputs, the Trajectory's arrays and labels, and agreement with Plant."""

import math

import numpy as np
import pytest

from sim import Params, Plant, State, simulate

X0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.03, "d_dot": 0.0}


def test_trajectory_arrays_labels_and_events() -> None:
    tr = simulate(X0, 0.0, 0.6)
    assert len(tr) == 601 and tr.t[-1] == pytest.approx(0.6)
    assert tr.contact[0] == "flat" and tr.contact[-1] == "lost"
    lift = tr.first_event("liftoff")
    assert lift is not None and tr.first_event("lost").t > lift.t
    k = int(lift.t / 1e-3)
    flat, flying = slice(0, k + 1), slice(k + 2, None)
    assert not np.isnan(tr.d[flat]).any() and np.isnan(tr.alpha).all()
    assert np.isnan(tr.d[flying]).all() and (tr.normal_force[flying] == 0.0).all()
    assert tr.normal_force[0] == pytest.approx(Params.thesis().m2 * Params.thesis().g, rel=0.05)
    in_flight = [i for i, c in enumerate(tr.contact) if c == "flight"]
    assert in_flight and np.isfinite(tr.ball_x[in_flight]).all()
    lost = [i for i, c in enumerate(tr.contact) if c == "lost"]
    assert np.isnan(tr.ball_x[lost]).all() and np.isfinite(tr.theta[lost]).all()


def test_torque_as_number_callable_and_array_give_the_same_run() -> None:
    n = 300
    grid = 0.01 * np.sin(np.arange(n) * 1e-3 * 20)
    a = simulate(X0, grid, 0.3)
    b = simulate(X0, lambda t, st: 0.01 * math.sin(round(t / 1e-3) * 1e-3 * 20), 0.3)
    np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(a.tau[:-1], grid)
    c = simulate(X0, 0.002, 0.3)
    plant = Plant(x0=X0)
    for _ in range(n):
        plant.step(0.002, 1e-3)
    assert c.theta[-1] == plant.th and c.d[-1] == plant.state.d


def test_callable_torque_sees_the_state() -> None:
    seen: list[State] = []

    def law(t: float, st: State) -> float:
        seen.append(st)
        return -0.05 * (20 * st.theta + 2 * st.theta_dot)

    tr = simulate(
        {"contact": "rounded", "theta": 1.5, "theta_dot": 0.0, "alpha": 0.0, "alpha_dot": 0.0},
        law, 0.05, params=Params.thesis().replace(bilateral=True),
    )  # fmt: skip
    assert len(seen) == 51 and seen[0].contact == "rounded" and abs(seen[0].alpha) < 1e-12
    assert not np.isnan(tr.alpha).any()


@pytest.mark.parametrize(
    ("x0", "kw", "match"),
    [
        ({"contact": "sliding", "theta": 0.0}, {}, "state.contact"),
        ({"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0}, {}, "state.d_dot"),
        ({**X0, "d": 0.2}, {}, "state.d"),
        ({**X0, "alpha": 0.1}, {}, "alpha"),
        ({**X0, "theta": math.nan}, {}, "state.theta"),
        (X0, {"duration": -1.0}, "duration"),
        (X0, {"torque": [0.0, 0.0]}, "torque"),
        (X0, {"model": "fancy"}, "model"),
    ],
)
def test_bad_input_is_a_value_error_naming_the_field(x0: dict, kw: dict, match: str) -> None:
    args = {"torque": 0.0, "duration": 0.01, **kw}
    with pytest.raises(ValueError, match=match):
        simulate(x0, **args)
