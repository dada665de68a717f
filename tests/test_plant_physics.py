"""The hybrid plant against physics: energy, flight, normal force, lift-off, impact, Fig. 5.6."""

import functools
import math

import pytest

from sim import Params, Plant
from sim.model import Dynamics, rk4

FREE = Params.thesis().replace(b1=0.0, b2=0.0)  # frictionless
DT = 1e-3


def _energy_drift(plant: Plant, seconds: float) -> tuple[float, float]:
    """Largest |E - E0| over the run and the largest kinetic energy, zero torque."""
    p = plant.params
    e0 = plant.energy()
    drift = kinetic = 0.0
    for _ in range(round(seconds / DT)):
        plant.step(0.0, DT)
        e = plant.energy()
        drift = max(drift, abs(e - e0))
        kinetic = max(kinetic, e - p.m2 * p.g * plant.state.y)
    return drift, kinetic


#: Scenarios that stay in contact for 10 s (a free beam tips within a second):
#: flat: a heavy beam (I1 = 1000 kg m^2) on a long face (d1 = 1 m), the ball rolling
#: at 3 cm/s: the beam turns by a few mrad, and beam, ball and gravity trade energy;
#: rounded: the right end hanging down (theta = -pi/2), the ball swinging on it, held
#: in the groove (bilateral);
#: transitions: Fig. 5.6's start, held in the groove: the ball runs round the stadium.
SCENARIOS = {
    "flat": (
        FREE.replace(I1=1e3, d1=1.0),
        {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.03},
    ),
    "rounded": (
        FREE.replace(bilateral=True),
        {"contact": "rounded", "theta": -math.pi / 2, "theta_dot": 0.0, "alpha": 0.5,
         "alpha_dot": 0.0},
    ),
    "transitions": (
        FREE.replace(bilateral=True),
        {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.03, "d_dot": 0.0},
    ),
}  # fmt: skip


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_energy_drift_below_1e_6_over_10_s(name: str) -> None:
    params, x0 = SCENARIOS[name]
    plant = Plant(params, x0=x0)
    drift, kinetic = _energy_drift(plant, 10.0)
    edges = [e for e in plant.events if e.kind == "edge"]
    if name == "transitions":
        assert len(edges) > 20
    else:
        assert plant.contact_label == name and not plant.events
    assert kinetic > 1e-4  # energy is really traded
    # relative to the largest kinetic energy, stricter than to |E0| (E0 ~ 1e-2 J)
    assert drift / kinetic < 1e-6


@pytest.mark.parametrize("name", ["flat", "rounded"])
def test_the_drift_check_catches_a_one_percent_error_in_one_term(name: str) -> None:
    params, x0 = SCENARIOS[name]
    plant = Plant(params, x0=x0)
    broken = Dynamics(params.replace(I2=1.01 * params.I2)).seg_accel  # the broken term
    plant._rk4s = [functools.partial(rk4, acc) for acc in broken]
    drift, kinetic = _energy_drift(plant, 10.0)
    assert drift / kinetic > 1e-4


def test_thesis_energies_are_not_conserved_across_the_edge() -> None:
    """The thesis's face energy leaves out R, so its energy jumps at each edge."""
    params, x0 = SCENARIOS["transitions"]
    plant = Plant(params, model="thesis", x0=x0)
    drift, kinetic = _energy_drift(plant, 2.0)
    assert drift / kinetic > 1e-2


def test_flight_is_the_exact_parabola() -> None:
    params = Params.thesis()
    x0, y0, vx, vy, th_dot = 0.05, 0.30, 0.2, 1.0, 3.0
    plant = Plant(params, x0={"contact": "flight", "theta": 0.0, "theta_dot": th_dot, "x": x0,
                              "y": y0, "x_dot": vx, "y_dot": vy, "spin": 7.0})  # fmt: skip
    tau = 0.01
    for _ in range(150):
        plant.step(tau, DT)
    t = plant.t
    st = plant.state
    assert st.contact == "flight" and not plant.events
    assert st.x == pytest.approx(x0 + vx * t, abs=1e-14)
    assert st.y == pytest.approx(y0 + vy * t - 0.5 * params.g * t * t, abs=1e-14)
    assert st.y_dot == pytest.approx(vy - params.g * t, abs=1e-13)
    assert (st.x_dot, st.spin) == (vx, 7.0)
    # the beam is a free rotor: I1 w' = tau - b1 w
    k = params.b1 / params.I1
    w_inf = tau / params.b1
    assert st.theta_dot == pytest.approx(w_inf + (th_dot - w_inf) * math.exp(-k * t), rel=1e-12)


def test_flight_below_the_rig_is_lost_at_the_right_time() -> None:
    params = Params.thesis()
    plant = Plant(params, x0={"contact": "flight", "theta": 0.0, "theta_dot": 0.0, "x": 0.3,
                              "y": 0.0, "x_dot": 0.0, "y_dot": 0.0})  # fmt: skip
    for _ in range(200):
        plant.step(0.0, DT)
    (event,) = plant.events
    assert event.kind == "lost" and plant.contact_label == "lost"
    assert event.t == pytest.approx(math.sqrt(2 * params.lost_depth / params.g), abs=1e-12)


def test_normal_force_at_rest_on_a_level_beam_is_the_weight() -> None:
    params = Params.thesis()
    plant = Plant(params, x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0,
                              "d_dot": 0.0})  # fmt: skip
    assert plant.normal_force() == pytest.approx(params.m2 * params.g, rel=1e-12)
    for _ in range(100):
        plant.step(0.0, DT)
    assert plant.normal_force() == pytest.approx(params.m2 * params.g, rel=1e-12)
    # on the bottom face the weight pulls the ball off: the normal force is -m2 g
    plant.reset({"contact": "flat", "face": "bottom", "theta": 0.0, "theta_dot": 0.0, "d": 0.0,
                 "d_dot": 0.0})  # fmt: skip
    assert plant.normal_force() == pytest.approx(-params.m2 * params.g, rel=1e-12)


def test_lift_off_happens_exactly_when_the_normal_force_reaches_zero() -> None:
    """Spin the beam up counter-clockwise: the ball is launched from the top face."""
    tau = 0.05
    x0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.02, "d_dot": 0.0}
    plant = Plant(Params.thesis(), x0=x0)
    before, normal = plant.state, plant.normal_force()
    while not plant.events:
        before, t_before, normal = plant.state, plant.t, plant.normal_force()
        assert normal > 0.0
        plant.step(tau, DT)
    (event,) = plant.events
    assert event.kind == "liftoff" and plant.contact_label == "flight"
    assert t_before < event.t <= t_before + DT
    # replay the step up to just before and just after the event time
    probe = Plant(Params.thesis(), x0=before)
    probe.reset(before, t=t_before)
    probe.step(tau, event.t - t_before - 1e-7)
    assert probe.contact_label == "flat"
    assert 0.0 < probe.normal_force() < 1e-5 * plant.params.m2 * plant.params.g
    probe.step(tau, 2e-7)
    assert probe.contact_label == "flight"
    assert probe.events[0].t == pytest.approx(event.t, abs=1e-12)
    # the ball leaves with the velocity it had on the beam
    assert (event.detail["vx"], event.detail["vy"]) == pytest.approx(
        (probe.events[0].detail["vx"], probe.events[0].detail["vy"]), abs=1e-9
    )


def test_bilateral_contact_never_lifts_off() -> None:
    x0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.02, "d_dot": 0.0}
    plant = Plant(Params.thesis().replace(bilateral=True), x0=x0)
    for _ in range(400):
        plant.step(0.05, DT)
    assert all(e.kind == "edge" for e in plant.events) and plant.contact_label != "flight"


@pytest.mark.parametrize("restitution", [0.0, 0.8])
def test_impact_conserves_angular_momentum_about_the_pivot(restitution: float) -> None:
    """g = 0 and no friction: nothing outside ball + beam exerts a torque about the pivot."""
    params = FREE.replace(g=0.0, restitution=restitution)
    x0 = {"contact": "flight", "theta": 0.1, "theta_dot": 2.0, "x": 0.03, "y": 0.06,
          "x_dot": 0.1, "y_dot": -1.0, "spin": 5.0}  # fmt: skip
    plant = Plant(params, x0=x0)
    L0, E0 = plant.angular_momentum(), plant.energy()
    while not plant.events:
        plant.step(0.0, DT)
    event = plant.events[0]
    assert event.kind == ("bounce" if restitution else "impact")
    assert event.detail["normal_speed"] > 0.5
    assert plant.angular_momentum() == pytest.approx(L0, rel=1e-9)
    assert plant.energy() < E0  # an impact dissipates
    if not restitution:  # into rolling contact (with g = 0 the spinning beam then sheds it)
        assert event.after == "flat"


@pytest.mark.parametrize("model", ["thesis", "exact"])
def test_fig_5_6_the_beam_tips_clockwise_and_the_ball_rolls_off_to_the_right(model: str) -> None:
    """d = 30 mm at rest, zero torque, the thesis parameters."""
    times = {}
    for bilateral in (True, False):  # held in the groove (the thesis's assumption), or not
        plant = Plant(Params.thesis().replace(bilateral=bilateral), model=model,
                      x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.03,
                          "d_dot": 0.0})  # fmt: skip
        last_d = 0.03
        while not plant.events:
            last_d = plant.state.d
            plant.step(0.0, DT)
            assert plant.state.theta < 0.0  # the right end goes down
        assert last_d > 0.07  # the ball ran to the right (the exact model first backs 0.1 um)
        event = plant.events[0]
        times[bilateral] = event.t
        if bilateral:  # over the right end
            assert (event.kind, event.after, plant.seg) == ("edge", "rounded", 3)
        else:  # the beam falls away from the ball before it reaches the end
            assert event.kind == "liftoff"
    print(f"Fig. 5.6 ({model}): ball off the flat part at {times[True]:.3f} s in the groove, "
          f"lifts off at {times[False]:.3f} s if free")  # fmt: skip
    expected = {"thesis": (0.4287, 0.4045), "exact": (0.4886, 0.4567)}[model]
    assert times[True] == pytest.approx(expected[0], abs=1e-3)
    assert times[False] == pytest.approx(expected[1], abs=1e-3)
