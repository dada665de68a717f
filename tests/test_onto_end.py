"""The carry from flat balancing onto the rounded end's tip (issue 16), through the lab."""

from __future__ import annotations

import numpy as np
import pytest

from server.control.manoeuvres import manoeuvre_factories
from server.control.onto_end import OntoEndBehaviour
from server.control.round_balance import ALPHA_LIMIT
from server.control.supervisor import Supervisor
from server.control.tip_entry import TipEntry
from server.headless import find_preset
from server.trials import onto_end_trial
from sim import Params
from sim.params import IDENTIFIED_B2

IDENTIFIED = Params.thesis().replace(b2=IDENTIFIED_B2)
#: The carry's own test: a camera with no position noise (30 ms frames, 30 ms latency).
#: The default 0.25 mm noise: LOST_BEFORE below (benchmarks/onto_end_success.py: 96 %).
QUIET = {"noise": 0.0}
#: The emulated rig's seed of the carry test (the default camera), and how long it
#: holds the ball on the tip after the carry, s.
SEED, HELD = 0, 3.0


def test_balance_round_requested_from_balance_is_the_carry():
    gains = find_preset("lqr").gain_values()
    sup = Supervisor("lqr", gains, IDENTIFIED, behaviours=manoeuvre_factories(IDENTIFIED, 0.005))
    sup.request_mode("balance_round", 0.0, "from hold: the tip is presented")
    assert type(sup.behaviour) is TipEntry
    sup.request_mode("hold", 0.0, "test")
    sup.request_mode("balance", 0.0, "test")
    sup.request_mode("balance_round", 0.0, "from balance: the ball is on the face")
    assert type(sup.behaviour) is OntoEndBehaviour


def test_the_carry_from_balance_ends_balanced_on_the_tip():
    run = onto_end_trial(IDENTIFIED, 0, 16.0, sensor=QUIET)
    assert not run.failed
    phases = [s["phase"] for s in run.samples if s["mode"] == "balance_round"]
    # approach, carry, balance_round: each once, in that order
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == ["approach", "carry", "balance_round"]
    tip = [i for i, s in enumerate(run.samples) if s["phase"] == "balance_round"]
    held = run["alpha"][tip]
    assert len(tip) * 0.005 >= 5.0  # balanced on the tip for 5 s after the carry
    assert {run.samples[i]["contact"] for i in tip} == {"rounded"}
    # handed over at the profile's end 0.12 rad off, the tip balancing brings it in: within
    # 0.1 rad from 0.3 s on (where the carry's last gain used to hand over)
    assert np.abs(held).max() < 0.2 and np.abs(held[60:]).max() < 0.1
    assert np.abs(run["theta"][tip][-200:] - np.pi / 2).max() < 0.1  # the beam upright
    assert run.final.contact == "rounded" and run.final.end == "right"


#: Seeds of the simulated rig (the default camera) whose ball fell off the tip within
#: 0.2 s of the handover while the carry estimated the ball with the approach's rate gain.
LOST_BEFORE = (1, 2, 6)


@pytest.mark.parametrize("seed", LOST_BEFORE)
def test_the_carry_with_the_default_camera_delivers_a_ball_the_tip_keeps(seed):
    """The carry's estimator follows the ball's rate on the end (CARRY_GAINS): the ball
    arrives near the tip and is held there 5 s, within 0.6 rad all along."""
    run = onto_end_trial(IDENTIFIED, seed, 16.0)
    tip = [i for i, s in enumerate(run.samples) if s["phase"] == "balance_round"]
    assert not run.failed
    assert len(tip) * 0.005 >= 5.0
    assert {run.samples[i]["contact"] for i in tip} == {"rounded"}
    assert np.abs(run["alpha"][tip[:1000]]).max() < 0.6


def test_a_push_in_the_carry_goes_to_hold_with_the_beam_level():
    """A ball pushed back as the carry starts is left on the face: the carry stops while
    the beam is slow, the supervisor holds the beam level and the ball stays on it."""
    run = onto_end_trial(IDENTIFIED, 0, 16.0, sensor=QUIET, push=(0.0, -0.05), after_failure=2.0)
    assert run.failed == "ball did not go over the corner"
    modes = [s["mode"] for s in run.samples]
    failed = modes.index("hold")
    assert run.samples[failed - 1]["phase"] == "carry"
    assert set(modes[failed:]) == {"hold"}  # no stop: the lab never tripped
    theta = run["theta"][failed:]
    assert np.abs(theta).max() < 0.2  # it stopped near level, at the carry's start
    assert np.abs(theta[-100:]).max() < 0.01 and np.abs(run["theta_dot"][-100:]).max() < 0.1
    assert run.final.contact == "flat"  # the ball is still on the beam


def _balance_preset():
    from server.presets import Preset

    return Preset.from_dict({"name": "x", "pipeline": "lqr", "initial_mode": "balance",
                             "modes": ["hold", "balance", "balance_round"]})  # fmt: skip


def test_the_carry_holds_the_ball_on_the_tip_on_the_emulated_rig():
    """The real moteus driver, rendered frames with the camera's shake, noise and 5 ms
    blur, and the real detector: requested through the lab, the carry takes the ball over
    the corner and onto the tip, and the tip balancing keeps it there 3 s (the emulated
    rig's true ball, the telemetry's truth columns). Before the handover was seeded from
    the carry's estimate at the profile's end, the carry's last gain swung the ball up to
    0.5 rad off and the tip balancing, started from a stale frame at rest, lost it within
    0.5 s (this seed: 0.17 s)."""
    run = onto_end_trial(IDENTIFIED, SEED, 14.0, rig="emulated")
    assert not run.failed
    phases = [s["phase"] for s in run.samples if s["mode"] == "balance_round"]
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == ["approach", "carry", "balance_round"]
    tip = [s for s in run.samples if s["phase"] == "balance_round"][: round(HELD / 0.005)]
    assert len(tip) * 0.005 >= HELD  # 3 s of tip balancing after the carry
    assert {s["contact"] for s in tip} == {"rounded"}  # the true ball on the end all along
    assert max(abs(s["alpha"]) for s in tip) < ALPHA_LIMIT


def test_on_the_real_rig_the_carry_is_refused_with_what_to_do_instead():
    """Not yet measured on hardware: the request says so and what works there. (The
    emulated rig's HardwareRig is the real rig's code, with the emulator behind it.)"""
    from server.commands import CommandError
    from server.lab import LabCore
    from server.rig.emulated import build_emulated_rig

    emulated = build_emulated_rig(IDENTIFIED)
    lab = LabCore(_balance_preset(), rig=emulated.hardware, params=IDENTIFIED)
    try:
        assert lab.supervisor.mode.value == "balance"
        with pytest.raises(CommandError) as err:
            lab.apply({"type": "mode", "mode": "balance_round"})
        assert err.value.field == "mode" and "not yet measured on the real rig" in str(err.value)
        assert "press hold, take the ball off" in str(err.value)
        assert lab.supervisor.mode.value == "balance"  # nothing moved
    finally:
        lab.close()
        emulated.close()
