"""The carry from flat balancing onto the rounded end's tip (issue 16), through the lab."""

from __future__ import annotations

import numpy as np
import pytest

from server.control.manoeuvres import manoeuvre_factories
from server.control.onto_end import OntoEndBehaviour
from server.control.supervisor import Supervisor
from server.control.tip_entry import TipEntry
from server.headless import find_preset
from server.trials import onto_end_trial
from sim import Params
from sim.params import IDENTIFIED_B2

IDENTIFIED = Params.thesis().replace(b2=IDENTIFIED_B2)
#: The carry's own test: a camera with no position noise (30 ms frames, 30 ms latency).
#: With the default 0.25 mm noise it fails most seeds (benchmarks/onto_end_success.py).
QUIET = {"noise": 0.0}
#: The emulated rig's seed of the carry test (the default camera).
SEED = 3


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
    assert np.abs(held).max() < 0.1
    assert np.abs(run["theta"][tip][-200:] - np.pi / 2).max() < 0.1  # the beam upright
    assert run.final.contact == "rounded" and run.final.end == "right"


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


def test_the_carry_works_on_the_emulated_rig():
    """The real moteus driver, rendered frames with the camera's shake, noise and 5 ms
    blur, and the real detector: requested through the lab, the carry takes the ball over
    the corner and onto the tip, where the tip balancing takes over (before the frames
    were stamped at the blur's middle the estimate was 0.5 mm off towards the face at
    the carry's speed and the feedback ran the beam off its profile)."""
    from server.lab import LabCore
    from server.loop import run_virtual
    from server.rig.emulated import build_emulated_rig

    x0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
    lab = LabCore(_balance_preset(), rig=build_emulated_rig(IDENTIFIED, seed=SEED, x0=x0),
                  seed=SEED, params=IDENTIFIED)  # fmt: skip
    rows: list[dict] = []
    try:
        run_virtual(lab, 2.0)
        lab.apply({"type": "mode", "mode": "balance_round"})
        run_virtual(lab, 12.0, rows.append, until=lambda s: s["t"] > 0 and _tip_for(rows, 1.0))
        events = [e["message"] for e in lab.drain_events() if e["kind"] == "safety"]
    finally:
        lab.close()
    assert not events
    phases = [r["phase"] for r in rows if r["mode"] == "balance_round"]
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == ["approach", "carry", "balance_round"]
    tip = [r for r in rows if r["phase"] == "balance_round"]
    assert len(tip) * 0.005 >= 1.0  # 1 s of tip balancing after the carry
    assert {r["contact"] for r in tip} == {"rounded"}  # the true ball on the end all along
    assert abs(tip[-1]["theta"] - np.pi / 2) < 0.2  # the beam upright


def _tip_for(rows: list[dict], seconds: float) -> bool:
    return sum(r["phase"] == "balance_round" for r in rows) * 0.005 >= seconds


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
