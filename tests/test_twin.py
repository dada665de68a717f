"""The twin beside the rig (issue 16): the lab's model predicts forward from the
estimate, its prediction is in the telemetry, and a rig that leaves its model raises an
event naming what parted and by how much."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from server.commands import CommandError
from server.control import manoeuvres
from server.control.behaviour import Estimate
from server.control.face_frame import FaceFrame
from server.control.model_predictor import perfect_estimate
from server.control.round_balance import RoundBalanceBehaviour
from server.headless import apply_overrides, find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.plans import family_for
from server.presets import Preset, PresetError
from server.rig.simrig import SimRig
from server.rigs import make_rig
from server.telemetry import COLUMNS
from server.twin import BOUNDS, D_BOUND, HORIZON, THETA_BOUND, TWIN_COLUMNS
from sim import Params, Plant, State
from sim.params import IDENTIFIED_B2

PARAMS = Params.thesis()


def _run(lab: LabCore, seconds: float = 2.0) -> tuple[list[dict], list[dict], list[dict]]:
    """Steps of the reference (30, -30, 40, 0 mm), ``seconds`` each; (samples, residuals
    per horizon, twin events)."""
    rows, residuals = [], []

    def on(sample: dict) -> None:
        rows.append(sample)
        if abs(math.remainder(sample["t"], HORIZON)) < 1e-6:
            residuals.append(dict(lab.twin.residual))

    for d in (0.03, -0.03, 0.04, 0.0):
        lab.apply({"type": "reference", "d": d})
        run_virtual(lab, seconds, on_sample=on)
    events = [e for e in lab.drain_events() if e["kind"] == "twin"]
    return rows, residuals, events


def _worst(residuals: list[dict], key: str) -> float:
    return float(np.nanmax(np.abs([r[key] for r in residuals])))


@pytest.mark.parametrize("preset", ["thesis-pid", "lqr"])
def test_on_its_own_model_the_twin_predicts_within_a_fifth_of_its_bounds(preset):
    rows, residuals, events = _run(LabCore(find_preset(preset)))
    assert {"theta_twin", "d_twin"} <= set(COLUMNS)
    predicted = np.array([r["theta_twin"] for r in rows[80:]])
    assert np.isfinite(predicted).all()  # a ball on the face from the first frames on
    assert _worst(residuals, "theta") < THETA_BOUND / 5
    assert _worst(residuals, "d") < D_BOUND / 5
    assert events == []


@pytest.mark.parametrize(
    ("world", "parted"),
    [
        (PARAMS.replace(I1=1.5 * PARAMS.I1), "the beam"),  # a heavier beam than modelled
        (PARAMS.replace(b2=0.3 * PARAMS.b2), "the ball"),  # a ball rolling more freely
    ],
    ids=["beam-inertia", "ball-friction"],
)
def test_a_rig_that_leaves_its_model_raises_an_event_that_says_what_parted(world, parted):
    lab = LabCore(find_preset("thesis-pid"), rig=SimRig(world))
    _, residuals, events = _run(lab)
    assert events, "no twin event"
    message = events[0]["message"]
    assert message.startswith("the rig left its model:") and parted in message
    assert f"off the prediction {HORIZON:g} s ahead" in message
    assert max(_worst(residuals, "theta") / THETA_BOUND, _worst(residuals, "d") / D_BOUND) > 1


def test_the_thesis_s_equations_differ_from_the_exact_ones_where_the_twin_can_show_it():
    """An exercise with model = "thesis": the world runs the thesis's equations, the twin
    the exact ones; the residual shows the difference (three times the exact world's and more),
    though within the fault bound."""
    data = find_preset("thesis-pid").to_dict()
    _, exact, _ = _run(LabCore(find_preset("thesis-pid")))
    _, thesis, _ = _run(LabCore(Preset.from_dict({**data, "model": "thesis"})))
    assert _worst(thesis, "theta") > 3 * _worst(exact, "theta")


def test_without_a_ball_on_a_face_there_is_no_prediction():
    lab = LabCore(find_preset("thesis-pid"))
    run_virtual(lab, 0.5)
    lab.apply({"type": "mode", "mode": "hold"})
    lab.rig.reset({"contact": "lost", "theta": 0.0, "theta_dot": 0.0})
    rows: list[dict] = []
    run_virtual(lab, 1.0, on_sample=rows.append)
    assert all(math.isnan(r["theta_twin"]) and math.isnan(r["d_twin"]) for r in rows[-100:])


def test_on_the_emulated_rig_the_twin_agrees_as_on_the_simulated_one():
    lab = LabCore(find_preset("thesis-pid"), rig="emulated")
    try:
        _, residuals, events = _run(lab, 1.0)
    finally:
        lab.rig.close()
    assert _worst(residuals, "theta") < THETA_BOUND / 4 and _worst(residuals, "d") < D_BOUND / 4
    assert events == []


# -- the manoeuvres: the behaviour's own estimator seeds the twin -------------------------
def _manoeuvre(name: str, seconds: float, params: Params = PARAMS, world: Params | None = None):
    """``seconds`` of the shipped preset ``name`` on the sim rig (``world``: its physics,
    default the lab's model); (samples, (mode, residual) per judged horizon, twin events)."""
    preset = find_preset(name)
    lab = LabCore(preset, rig=make_rig("sim", preset, world or params), params=params)
    rows, judged = [], []
    last = [None]

    def on(sample: dict) -> None:
        rows.append(sample)
        if lab.twin.residual is not last[0]:  # a new horizon was judged
            last[0] = lab.twin.residual
            judged.append(lab.twin.residual)

    run_virtual(lab, seconds, on_sample=on)
    events = [e for e in lab.drain_events() if e["kind"] == "twin"]
    return rows, judged, events


#: (preset, seconds, parameters): the shipped manoeuvre exercises on the lab's own model
#: (the rounded end with its solution's identified ball friction, on which it holds)
MANOEUVRES = [
    ("throw", "throw", 5.5, PARAMS),
    ("revolve", "revolve", 6.0, PARAMS),
    ("balance-round", "balance_round", 3.0, PARAMS.replace(b2=IDENTIFIED_B2)),
]


@pytest.mark.parametrize(
    ("name", "mode", "seconds", "params"), MANOEUVRES, ids=[m[1] for m in MANOEUVRES]
)
def test_in_a_manoeuvre_the_twin_predicts_from_the_behaviour_s_estimate_within_its_bounds(
    name, mode, seconds, params
):
    rows, judged, events = _manoeuvre(name, seconds, params)
    inside = [r for r in rows if r["mode"] == mode]
    assert inside, f"{mode} never ran"
    predicted = [r for r in inside if math.isfinite(r["theta_twin"])]
    assert len(predicted) > 0.8 * len(inside)
    assert all(math.isfinite(r["ball_x_twin"]) for r in predicted)
    off_face = [r for r in predicted if math.isnan(r["d_twin"])]
    on_end = [r for r in predicted if math.isfinite(r["alpha_twin"])]
    if name == "throw":  # the model's ball in flight: neither on a face nor on an end
        assert any(math.isnan(r["alpha_twin"]) for r in off_face)
    else:  # over the end (revolve) and on the tip (balance_round)
        assert on_end and all(math.isnan(r["d_twin"]) for r in on_end)
    theta_bound, ball_bound = BOUNDS[mode]
    mine = [j for j in judged if j["mode"] == mode]
    assert len(mine) >= 4
    assert max(abs(j["theta"]) for j in mine) < theta_bound
    assert np.nanmax([j["ball"] for j in mine]) < ball_bound
    assert events == []


def test_a_beam_heavier_than_modelled_raises_the_twin_event_on_the_rounded_end(monkeypatch):
    # the camera-only LQR balances on: the default lqr-beam reads the ball through the
    # beam's model and stops at once on this beam (its 1 rad/s guard, before the twin's
    # first 0.1 s horizon: tests/test_round_balance.py)
    monkeypatch.setattr(manoeuvres, "TIP_CONTROLLER", "lqr")
    params = PARAMS.replace(b2=IDENTIFIED_B2)
    _, judged, events = _manoeuvre(
        "balance-round", 3.0, params, params.replace(I1=1.25 * PARAMS.I1)
    )
    beam = max(abs(j["theta"]) for j in judged if j["mode"] == "balance_round")
    assert beam > BOUNDS["balance_round"][0]
    assert events, "no twin event"
    assert events[0]["message"].startswith("the rig left its model:")
    assert "balance_round" in events[0]["message"]


def test_the_switch_turns_the_twin_off_its_columns_empty_and_its_model_never_run():
    data = find_preset("throw").to_dict()
    lab = LabCore(Preset.from_dict({**data, "twin": False}))
    rows: list[dict] = []
    run_virtual(lab, 4.0, on_sample=rows.append)
    for col in TWIN_COLUMNS:
        assert all(math.isnan(r[col]) for r in rows), col
    assert lab.twin.ticks == 0
    assert Preset.from_dict({**data, "twin": False}).to_dict()["twin"] is False


def test_the_switch_must_be_true_or_false_in_a_preset_and_on_the_command_line():
    data = find_preset("throw").to_dict()
    with pytest.raises(PresetError, match=r"^twin: must be true or false, got 'no'"):
        Preset.from_dict({**data, "twin": "no"})
    off, _ = apply_overrides(find_preset("throw"), PARAMS, ["twin=false"])
    assert off.twin is False and find_preset("throw").twin is True
    with pytest.raises(PresetError, match=r"^twin: must be true or false, got 1"):
        apply_overrides(find_preset("throw"), PARAMS, ["twin=1"])


def test_the_drop_without_the_twin_is_refused_naming_the_switch():
    lab = LabCore(Preset.from_dict({**find_preset("thesis-pid").to_dict(), "twin": False}))
    lab.apply({"type": "mode", "mode": "hold"})
    with pytest.raises(CommandError, match="twin"):
        lab.apply({"type": "drop", "d": 0.03})


@pytest.mark.parametrize(
    "frame", [FaceFrame(0.0, -1.0), FaceFrame(math.pi, 1.0), FaceFrame(math.pi, -1.0)]
)
@pytest.mark.parametrize(
    "state",
    [
        State("flat", 0.1, 0.3, d=0.04, d_dot=-0.05),
        State("flat", 3.0, -0.2, d=-0.02, d_dot=0.1, face="bottom"),
        State("rounded", 1.4, 0.5, alpha=0.2, alpha_dot=-1.0),
        State("rounded", -1.2, 0.1, alpha=-0.3, alpha_dot=0.4, end="left"),
        State("flight", 0.05, 1.0, x=0.03, y=0.06, x_dot=0.2, y_dot=-0.4, spin=5.0),
    ],
    ids=["top", "bottom", "right-end", "left-end", "flight"],
)
def test_a_behaviour_s_state_taken_into_the_world_puts_the_ball_at_the_frame_s_image(frame, state):
    """The revolve's predictor runs in its face frame; the twin starts from its state in
    the world: the same ball (world x mirrored by the frame's sign, y the same) on the
    beam at the frame's angle, whatever its contact."""
    inside = Plant(PARAMS, x0=state).state
    world = Plant(PARAMS, x0=frame.state(state)).state
    assert world.contact == state.contact
    assert frame.theta(world.theta) == pytest.approx(state.theta)
    assert frame.sign * world.theta_dot == pytest.approx(state.theta_dot)
    mirrored = (frame.sign * world.x, world.y, frame.sign * world.x_dot, world.y_dot)
    assert mirrored == pytest.approx((inside.x, inside.y, inside.x_dot, inside.y_dot), abs=1e-12)


def test_over_the_left_end_and_back_from_the_turned_beam_the_twin_follows_the_revolve():
    """The revolve runs in its face frame (mirrored over the left end, turned from the
    bottom face): the twin's start, its state taken into the world, predicts as well as
    over the right end from the top face."""
    lab = LabCore(find_preset("revolve"), params=PARAMS, revolve=family_for(PARAMS))
    rows, judged, events = [], [], []

    def run(seconds: float) -> None:
        for _ in range(round(seconds / lab.period)):
            rows.append(lab.tick(lab.t_next))
            events.extend(e for e in lab.drain_events() if e["kind"] == "twin")
            if not judged or lab.twin.residual is not judged[-1]:
                judged.append(lab.twin.residual)

    run(1.9)  # balanced at 70 mm; a command stops the program's own revolve at 2 s
    lab.apply({"type": "mode", "mode": "revolve", "end": "left"})
    run(7.0)
    lab.apply({"type": "mode", "mode": "balance"})
    run(2.0)
    lab.apply({"type": "mode", "mode": "revolve", "end": "right"})
    run(7.0)
    assert abs(rows[-1]["theta"]) < 0.05 and rows[-1]["contact"] == "flat"  # back on top
    turning = [r for r in rows if r["mode"] == "revolve"]
    assert all(math.isfinite(r["theta_twin"]) for r in turning)
    assert sum(math.isfinite(r["alpha_twin"]) for r in turning) > 100  # over both ends
    theta_bound, ball_bound = BOUNDS["revolve"]
    mine = [j for j in judged if j["mode"] == "revolve"]
    assert max(abs(j["theta"]) for j in mine) < theta_bound
    assert np.nanmax([j["ball"] for j in mine]) < ball_bound
    assert events == []


@pytest.mark.parametrize("controller", ["lqr", "lqr-beam", "pid"])
def test_each_tip_controller_s_filter_gives_the_twin_the_ball_on_the_right_end(controller):
    """The LQRs' filters keep alpha and its rate: holding the ball on the plant's tip (a
    camera frame every tick), they give the twin the ball on the right end where the plant
    has it; the PID's estimator (7.2)-(7.3) keeps no rate, so there is no start."""
    params = PARAMS.replace(b2=IDENTIFIED_B2)
    x0 = {"contact": "rounded", "theta": 0.5 * math.pi, "theta_dot": 0.0, "alpha": 0.02,
          "alpha_dot": 0.0}  # fmt: skip
    plant, tip = Plant(params, x0=x0), RoundBalanceBehaviour(params, controller)

    def seen(k: int) -> Estimate:
        st, t = plant.state, 0.005 * k
        e = perfect_estimate(st, t)
        return dataclasses.replace(e, alpha_measured=st.alpha, frame_seq=k, t_capture=t)

    tip.start(seen(0))
    for k in range(40):
        action = tip.update(seen(k), 0.005)
        plant.step(action.torque or 0.0, 0.005)
    tip.update(seen(40), 0.005)
    st, truth = tip.state_estimate(), plant.state
    if controller == "pid":
        assert st is None
        return
    assert (st.contact, st.end, truth.contact) == ("rounded", "right", "rounded")
    assert st.theta == pytest.approx(truth.theta, abs=1e-3)
    assert st.alpha == pytest.approx(truth.alpha, abs=0.005)
    assert st.alpha_dot == pytest.approx(truth.alpha_dot, abs=0.05)


def test_entered_from_hold_on_a_beam_a_turn_round_the_twin_waits_then_follows_the_tip():
    """balance_round from hold presents the tip (here at 5 pi/2: the beam was left at
    2 pi) and waits for the ball: nothing to predict; once it balances the placed ball,
    the twin starts from the tip filter with the whole turn put back."""
    preset = Preset.from_dict({"name": "tip-entry", "pipeline": "lqr", "initial_mode": "hold",
                               "modes": ["hold", "balance", "balance_round"]})  # fmt: skip
    params = PARAMS.replace(b2=IDENTIFIED_B2)
    lab = LabCore(preset, params=params)
    lab.rig.reset_ball(0.0, theta=2 * math.pi)
    lab.apply({"type": "mode", "mode": "hold"})
    run_virtual(lab, 0.3)
    lab.apply({"type": "mode", "mode": "balance_round"})
    waiting: list[dict] = []
    run_virtual(lab, 2.0, on_sample=waiting.append)
    assert waiting[-1]["phase"] == "wait_ball"
    assert all(math.isnan(r["theta_twin"]) for r in waiting[-200:])
    lab.apply({"type": "place_tip"})
    rows: list[dict] = []
    run_virtual(lab, 2.0, on_sample=rows.append)
    balancing = [r for r in rows if r["phase"] == "balance_round"]
    assert len(balancing) > 300
    assert all(math.isfinite(r["alpha_twin"]) for r in balancing[50:])
    assert max(abs(r["theta_twin"] - r["theta"]) for r in balancing[50:]) < 0.02
    assert not [e for e in lab.drain_events() if e["kind"] == "twin"]
