"""The twin beside the rig (issue 16): the lab's model predicts forward from the
estimate, its prediction is in the telemetry, and a rig that leaves its model raises an
event naming what parted and by how much."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset
from server.rig.simrig import SimRig
from server.telemetry import COLUMNS
from server.twin import D_BOUND, HORIZON, THETA_BOUND
from sim import Params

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
