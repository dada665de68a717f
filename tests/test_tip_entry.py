"""Into rounded-end balancing from hold (issue 16): the beam presents the right end's tip,
waits with the ball off (no ball-not-seen stop), and balances once the camera sees the
ball placed there; on the simulated and emulated rigs the lab's hands take the ball off
and put it on, on a real rig a person does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.commands import CommandError
from server.control.tip_entry import PROMPT, tip_angle
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset
from server.rig.emulated import build_emulated_rig
from server.rigs import initial_state
from sim import Params
from sim.params import IDENTIFIED_B2

#: the ball friction of thesis chapter 4, with which the LQR holds the ball on the tip
IDENTIFIED = Params.thesis().replace(b2=IDENTIFIED_B2)
PRESET = Preset.from_dict(
    {
        "name": "tip-entry",
        "pipeline": "lqr",
        "initial_mode": "hold",
        "modes": ["hold", "balance", "balance_round"],
    }
)


class PersonsRig:
    """A rig as real hardware is to the lab: no truth, no hands (a person's are the
    test's, through ``world``)."""

    kind = "hardware"

    def __init__(self, world) -> None:
        self.world = world
        self.limits = world.limits

    def read(self, t):
        return self.world.read(t)

    def command(self, cmd) -> None:
        self.world.command(cmd)

    def advance(self, t) -> None:
        self.world.advance(t)

    def safe_stop(self) -> None:
        self.world.safe_stop()

    def close(self) -> None:
        self.world.close()


def _run(lab: LabCore, duration: float) -> list[dict]:
    rows: list[dict] = []
    run_virtual(lab, duration, rows.append)
    return rows


def _waiting(lab: LabCore, duration: float = 2.0) -> list[dict]:
    """balance_round pressed from hold; the samples of the ``duration`` after it (the
    beam presented the tip and waits)."""
    _run(lab, 0.3)
    lab.apply({"type": "mode", "mode": "balance_round"})
    return _run(lab, duration)


def _held_on_tip(rows: list[dict]) -> None:
    """The ball stayed on the right end, balanced (the ball wanders along the family of
    balanced states driven by the camera noise: rms alpha below 0.2 rad)."""
    assert {r["mode"] for r in rows} == {"balance_round"}
    assert {r["contact"] for r in rows} == {"rounded"}
    alpha = np.array([r["alpha"] for r in rows[len(rows) // 5 :]])
    assert np.sqrt(np.mean(alpha**2)) < 0.2 and np.abs(alpha).max() < 0.6


def test_from_hold_the_beam_presents_the_tip_waits_and_balances_the_placed_ball():
    lab = LabCore(PRESET, params=IDENTIFIED)
    try:
        waiting = _waiting(lab, 3.0)  # far beyond the ball-not-seen rule's 0.2 s
        assert {r["mode"] for r in waiting} == {"balance_round"} and lab.safety["ok"]
        assert waiting[0]["phase"] == "present"
        assert waiting[-1]["phase"] == "wait_ball" and waiting[-1]["contact"] == "lost"
        assert abs(waiting[-1]["theta"] - 0.5 * math.pi) < 0.01
        messages = [e["message"] for e in lab.drain_events()]
        assert any("took the ball off the beam" in m for m in messages)
        assert PROMPT in messages and not any("not seen" in m for m in messages)
        assert lab.apply({"type": "place_tip", "alpha": 0.01})["alpha"] == 0.01
        rows = _run(lab, 5.0)
        assert rows[-1]["phase"] == "balance_round"
        _held_on_tip(rows)
        assert lab.safety["ok"]
    finally:
        lab.close()


def test_the_ball_off_exception_ends_when_the_ball_is_back():
    """Once the ball is on the tip a ball leaving the beam is a fall again: a trip."""
    lab = LabCore(PRESET, params=IDENTIFIED)
    try:
        _waiting(lab)
        lab.apply({"type": "place_tip"})
        _run(lab, 1.0)
        lab.rig.remove_ball()  # not the lab's hands: the ball is gone
        rows = _run(lab, 0.5)
        assert rows[-1]["mode"] == "stop"
        assert lab.safety == {"ok": False, "reason": "the ball fell off the beam"}
    finally:
        lab.close()


def test_place_tip_is_refused_outside_the_wait_and_out_of_range():
    lab = LabCore(PRESET, params=IDENTIFIED)
    try:
        _run(lab, 0.3)
        with pytest.raises(CommandError) as err:
            lab.apply({"type": "place_tip"})
        assert err.value.field == "mode" and "press balance_round from hold" in str(err.value)
        with pytest.raises(CommandError) as err:
            lab.apply({"type": "place_tip", "alpha": 0.2})
        assert err.value.field == "alpha" and "[-0.05, 0.05]" in str(err.value)
        with pytest.raises(CommandError) as err:
            lab.apply({"type": "place_tip", "alpha": "tip"})
        assert err.value.field == "alpha"
    finally:
        lab.close()


def test_hold_from_the_wait_puts_the_simulated_ball_back():
    lab = LabCore(PRESET, params=IDENTIFIED)
    try:
        _waiting(lab)
        lab.apply({"type": "mode", "mode": "hold"})
        rows = _run(lab, 1.0)
        assert {r["mode"] for r in rows} == {"hold"} and lab.safety["ok"]
        assert rows[-1]["contact"] == "flat" and abs(rows[-1]["theta"]) < 0.01
        assert any("put it back" in e["message"] for e in lab.drain_events())
    finally:
        lab.close()


def test_a_beam_left_a_whole_turn_round_presents_the_tip_without_unwinding():
    lab = LabCore(PRESET, params=IDENTIFIED)
    try:
        lab.rig.reset_ball(0.0, theta=2 * math.pi)
        lab.apply({"type": "mode", "mode": "hold"})  # hold takes the level nearest, 2 pi
        _run(lab, 0.3)
        lab.apply({"type": "mode", "mode": "balance_round"})
        waiting = _run(lab, 2.0)
        assert tip_angle(2 * math.pi) == pytest.approx(2.5 * math.pi)
        assert abs(waiting[-1]["theta"] - 2.5 * math.pi) < 0.01
        lab.apply({"type": "place_tip"})
        _held_on_tip(_run(lab, 3.0))
    finally:
        lab.close()


def test_on_a_real_rig_a_person_takes_the_ball_off_and_places_it():
    """The emulated rig (the real moteus library over the virtual bus, rendered frames)
    behind a rig with no hands and no truth, as hardware is: the lab asks the person."""
    start = initial_state(PRESET)
    world = build_emulated_rig(params=IDENTIFIED, x0=start)
    lab = LabCore(PRESET, rig=PersonsRig(world), params=IDENTIFIED)
    try:
        _run(lab, 0.5)
        with pytest.raises(CommandError) as err:
            lab.apply({"type": "mode", "mode": "balance_round"})
        assert err.value.field == "mode" and "take the ball off the beam first" in str(err.value)
        with pytest.raises(CommandError) as err:
            lab.apply({"type": "place_tip"})
        assert err.value.field == "type" and "by hand" in str(err.value)
        world.remove_ball()  # the person's hand
        _run(lab, 0.3)
        lab.apply({"type": "mode", "mode": "balance_round"})
        waiting = _run(lab, 2.0)
        assert {r["mode"] for r in waiting} == {"balance_round"}
        assert waiting[-1]["phase"] == "wait_ball"
        world.place_on_tip(0.01)
        rows = _run(lab, 4.0)
        assert rows[-1]["phase"] == "balance_round" and {r["mode"] for r in rows} == {
            "balance_round"
        }
        assert world.truth().contact == "rounded" and abs(world.truth().alpha) < 0.6
        assert lab.safety["ok"]
    finally:
        lab.close()


def test_the_emulated_rigs_hands_do_the_whole_entry():
    lab = LabCore(PRESET, rig="emulated", params=IDENTIFIED)
    try:
        _waiting(lab)
        lab.apply({"type": "place_tip"})
        _held_on_tip(_run(lab, 4.0))
    finally:
        lab.close()


def test_place_tip_through_the_api_names_its_field(lab_server):
    with lab_server.client() as http:
        auth = {"Authorization": f"Bearer {http.post('/api/driver').json()['token']}"}
        assert http.post("/api/mode", json={"mode": "hold"}, headers=auth).status_code == 200
        bad = http.post("/api/place_tip", json={"alpha": 0.2}, headers=auth)
        assert bad.status_code == 422 and "alpha" in str(bad.json()["detail"]), bad.text
        early = http.post("/api/place_tip", json={}, headers=auth)
        assert early.status_code == 422 and early.json()["field"] == "mode", early.text
        assert http.post("/api/place_tip", json={}).status_code == 401  # observers may not


@pytest.mark.parametrize("seed", range(2))
def test_the_placed_ball_stays_close_to_the_tip(seed):
    """With the identified b2 and the default camera the tip balancing (lqr-beam: the
    encoder reads the ball's push between frames, the motor's command latency in its
    model) keeps a ball placed 0.01 rad off within 0.1 rad for 5 s, rms below 0.03 rad
    (these seeds: at most 0.078 and 0.020 rad; the LQG floor is 0.005 rad rms); the
    camera-only LQR walked it 0.26-0.32 rad along the balanced family.
    benchmarks/tip_entry_success.py measures it over 50 seeds."""
    lab = LabCore(PRESET, seed=seed, params=IDENTIFIED)
    try:
        _waiting(lab)
        lab.apply({"type": "place_tip", "alpha": 0.01 if seed % 2 else -0.01})
        rows = _run(lab, 5.0)
    finally:
        lab.close()
    assert {(r["mode"], r["contact"]) for r in rows} == {("balance_round", "rounded")}
    assert rows[-1]["phase"] == "balance_round"
    alpha = np.array([r["alpha"] for r in rows])
    assert np.abs(alpha).max() < 0.1 and np.sqrt(np.mean(alpha**2)) < 0.03
    assert np.abs([r["theta_dot"] for r in rows]).max() < 1.0
