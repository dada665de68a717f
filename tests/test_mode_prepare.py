"""No mode request designs its controller in the loop's tick (server/control/designs.py).

Each test starts the process's design memory empty, builds the exercise (its configure
designs what the preset's requests will need), lets the loop run, then counts the designs
made while the request is applied and in the ticks after it: none. A request whose design
depends on what it asks (a throw's release and target, a revolve's target, a gains
apply's weights) is prepared as the web side does (:func:`server.commands.prepare`, in
a memory of its own, the command pickled as through the loop's queue).
"""

from __future__ import annotations

import pickle
from collections import OrderedDict
from typing import Any

import numpy as np
import pytest

from server.commands import LoopView, prepare
from server.control import designs
from server.control.lqr import design_tracking_lqr
from server.control.lqr_balance import LqrBalance
from server.control.modes import Mode
from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset
from sim import Params, linearize

ALL = ["hold", "balance", "balance_round", "throw", "revolve", "stop"]


@pytest.fixture(autouse=True)
def empty_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop process's design memory starts empty (a spawned loop's does)."""
    monkeypatch.setattr(designs, "_designs", OrderedDict())


def lab_for(name: str, initial: str, modes: list[str] | None = None) -> LabCore:
    data = {**find_preset(name).to_dict(), "initial_mode": initial}
    if modes is not None:
        data["modes"] = modes
    return LabCore(Preset.from_dict(data))


def from_web_side(
    lab: LabCore, command: dict[str, Any], params: Params | None = None
) -> dict[str, Any]:
    """``command`` prepared in a design memory of the web side's own, as the loop gets it
    (for the lab's model, or ``params``)."""
    loop_memory = designs._designs
    designs._designs = OrderedDict()
    try:
        view = LoopView(lab.preset.pipeline, lab.status()["gains"], lab.period)
        prepared = prepare(command, params or lab.params, loop=view)
    finally:
        designs._designs = loop_memory
    return pickle.loads(pickle.dumps(prepared))


def designs_in_request(lab: LabCore, command: dict[str, Any], after: float = 0.5) -> int:
    """Designs made while ``command`` is applied and in the ``after`` s of ticks after it."""
    before = designs.made
    lab.apply(command)
    run_virtual(lab, after)
    return designs.made - before


@pytest.mark.parametrize(
    ("name", "initial", "modes", "mode"),
    [
        ("lqr", "hold", None, "balance"),
        ("thesis-pid", "hold", None, "balance"),
        ("lqr", "hold", ALL, "balance_round"),  # the tip entry
        ("lqr", "balance", ALL, "balance_round"),  # the carry onto the end
        ("revolve", "balance", None, "revolve"),
        ("lqr", "balance", None, "stop"),
    ],
)
def test_a_mode_request_takes_its_design_from_the_exercise_start(
    name: str, initial: str, modes: list[str] | None, mode: str
) -> None:
    lab = lab_for(name, initial, modes)
    run_virtual(lab, 1.0)
    assert designs_in_request(lab, {"type": "mode", "mode": mode}) == 0
    assert lab.supervisor.mode == Mode(mode)


def test_a_throw_and_a_revolve_anywhere_bring_their_designs_from_the_web_side() -> None:
    lab = lab_for("lqr", "balance", ALL)
    run_virtual(lab, 1.0)
    throw = {"type": "mode", "mode": "throw", "release": -0.04, "target": 0.03}
    assert designs_in_request(lab, from_web_side(lab, throw)) == 0
    assert lab.supervisor.mode == Mode.THROW
    lab = lab_for("revolve", "balance")
    run_virtual(lab, 1.5)
    revolve = {"type": "mode", "mode": "revolve", "target": 0.03}
    prepared = from_web_side(lab, revolve)
    assert prepared["designs"]  # the bottom face's gains at the target, either face up
    assert designs_in_request(lab, prepared) == 0
    assert lab.supervisor.mode == Mode.REVOLVE


def test_the_program_s_throw_was_designed_at_the_start() -> None:
    lab = lab_for("throw", "balance")
    made = designs.made
    run_virtual(lab, 4.0)  # the program throws at 3 s
    assert lab.supervisor.mode == Mode.THROW
    assert designs.made == made


def test_a_gains_apply_runs_the_new_weights_designed_off_the_tick() -> None:
    lab = lab_for("lqr", "balance")
    run_virtual(lab, 1.0)
    old = np.array(lab.supervisor.behaviour.design.K)
    command = from_web_side(lab, {"type": "gains", "values": {"q_d": 1.5e5}})
    assert designs_in_request(lab, command) == 0
    behaviour = lab.supervisor.behaviour
    assert isinstance(behaviour, LqrBalance) and lab.supervisor.gains["q_d"] == 1.5e5
    g = lab.supervisor.gains
    A, B = linearize("balancing", lab.params)
    q = np.array([g["q_theta"], g["q_theta_dot"], g["q_d"], g["q_d_dot"]])
    designs._designs.clear()  # the same weights designed here, from scratch
    _, fresh = design_tracking_lqr(A, B, 2, q, g["q_int"], g["r"], lab.period)
    np.testing.assert_allclose(behaviour.design.K, fresh.K)
    assert not np.allclose(behaviour.design.K, old)


def test_a_teacher_s_edit_of_the_running_exercise_s_weights_is_designed_off_the_tick() -> None:
    lab = lab_for("lqr", "balance")
    run_virtual(lab, 1.0)
    data = lab.preset.to_dict()
    data["gains"]["q_d"] = {**data["gains"]["q_d"], "value": 1.2e5}
    command = from_web_side(lab, {"type": "preset", "preset": data, "restart": False})
    assert designs_in_request(lab, command) == 0
    assert lab.supervisor.gains["q_d"] == 1.2e5


def test_an_exercise_activated_from_the_web_side_is_designed_there() -> None:
    """Every mode's design (balance, the tip entry, the carry, the program's throws) is
    made by the web side's pass: the loop's configure, between two ticks, makes none."""
    lab = lab_for("lqr", "balance")
    run_virtual(lab, 1.0)
    data = {**find_preset("throw").to_dict(), "modes": ALL, "initial_mode": "balance"}
    command = from_web_side(lab, {"type": "preset", "preset": data, "restart": True})
    assert designs_in_request(lab, command) == 0
    assert lab.preset.name == "throw" and lab.supervisor.mode == Mode.BALANCE
    carry = {"type": "mode", "mode": "balance_round"}  # from balance: designed there too
    assert designs_in_request(lab, carry) == 0
    assert lab.supervisor.mode == Mode.BALANCE_ROUND


def test_a_new_ball_friction_goes_into_use_with_its_designs_made_off_the_tick() -> None:
    """The calibration page's Write in hold: the web side plans and designs the exercise
    for the new b2; the loop's rebuild designs nothing (it took 0.4-0.5 s in the loop
    for an exercise with balance and balance_round)."""
    lab = lab_for("lqr", "hold", ALL)
    run_virtual(lab, 1.0)
    params = lab.params.replace(b2=2.574e-6)
    planned = from_web_side(lab, {"type": "preset", "preset": lab.preset.to_dict()}, params)
    use = {"type": "ball_friction", "action": "use", "b2": params.b2, "preset": lab.preset.name,
           **{k: planned[k] for k in ("plans", "revolve", "designs")}}  # fmt: skip
    assert ("carry_tracker", params, lab.period) in planned["designs"]  # 60 ms, sent along
    assert designs_in_request(lab, use) == 0
    assert lab.params.b2 == params.b2 and lab.supervisor.mode == Mode.HOLD
    before = designs.made
    lab.apply({"type": "mode", "mode": "balance"})
    run_virtual(lab, 0.5)
    assert designs.made == before


def test_a_gains_apply_not_prepared_still_takes_effect() -> None:
    lab = lab_for("lqr", "balance")
    run_virtual(lab, 1.0)
    old = np.array(lab.supervisor.behaviour.design.K)
    assert designs_in_request(lab, {"type": "gains", "values": {"r": 300.0}}) == 1
    assert not np.allclose(lab.supervisor.behaviour.design.K, old)


def test_a_shared_design_cannot_be_changed_by_one_behaviour() -> None:
    first = LqrBalance(find_preset("lqr").gain_values(), Params.thesis(), 0.005)
    second = LqrBalance(find_preset("lqr").gain_values(), Params.thesis(), 0.005)
    assert first.design is second.design
    with pytest.raises(ValueError, match="read-only"):
        first.design.K[0, 0] = 0.0
