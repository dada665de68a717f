"""Revolve: the planned turn's physics, the behaviour in trials through the lab's loop
(server.trials), and the ``revolve`` preset in LabCore on SimRig (as
benchmarks/revolve_success.py)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from server import plans
from server.commands import prepare
from server.control.behaviour import Estimate
from server.control.revolve import CORNER_GAP, N_MARGIN, RevolveBehaviour, torque_bounds
from server.control.turn_plan import END_RATE, PlanNotFound, TurnProblem
from server.control.turn_tracker import FRICTION_SCALES, TurnTracker
from server.headless import find_preset
from server.lab import LabCore
from server.plans import family_for
from server.trials import run_trial, sim_core
from sim import Params, Plant
from tests.conftest import load_benchmark

DEFAULT = Params.thesis()


@pytest.fixture(scope="module")
def tracker():
    return family_for(DEFAULT).trackers[1.0]


def test_plan_is_a_half_turn_from_rest_to_rest_onto_the_other_face(tracker):
    plan = tracker.plan
    th, thd, u, ud = plan.states[0]
    assert (th, thd, ud) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert u == pytest.approx(CORNER_GAP, abs=1e-9)  # where the approach parks the ball
    th, thd, u, ud = plan.states[-1]
    assert th == pytest.approx(math.pi, abs=1e-9) and thd == pytest.approx(0.0, abs=1e-9)
    past = -u - math.pi * DEFAULT.R  # on the bottom face, this far past its corner
    assert plan.end_gap[0] - 1e-9 <= past <= plan.end_gap[1] + 1e-9
    assert END_RATE[0] - 1e-9 <= ud <= END_RATE[1] + 1e-9
    assert plan.normal.min() >= plan.n_min - 1e-6
    assert np.abs(plan.torques).max() <= plan.torque_max + 1e-9


def test_plan_obeys_the_model_with_the_friction(tracker):
    """Each collocation interval, integrated on sim.Plant with the plan's torque, lands on
    the next node: the plan is a motion of the model with the tuned b2, not of a
    frictionless one (with b2 = 0 the same torques end far off)."""

    def worst(params: Params) -> float:
        plan = tracker.plan
        err = 0.0
        for j in range(len(plan.times) - 1):
            h = plan.times[j + 1] - plan.times[j]
            th, thd, u, ud = plan.states[j]
            plant = Plant(params, max_step=1e-4)
            s = u if u >= 0 else plan.path.perimeter + u  # the arc from the top corner
            seg = 0 if u >= 0 else plan.path.segment_of(s)
            plant.reset({"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0})
            plant.seg, plant.s, plant.sd, plant.th, plant.thd = seg, s, ud, th, thd
            tau = 0.5 * (plan.torques[j] + plan.torques[j + 1])
            for _ in range(10):
                plant.step(tau, h / 10)
            u1 = plant.s if plant.seg == 0 else plant.s - plant.path.perimeter
            err = max(err, abs(u1 - plan.states[j + 1][2]))
        return err

    exact = worst(DEFAULT)
    assert exact < 0.5e-3  # m of the ball's arc per 10-17 ms interval
    assert worst(DEFAULT.replace(b2=0.0)) > 2 * exact


def test_torque_bounds_hold_the_normal_force_margin(tracker):
    dyn, path = tracker.plan.dyn, tracker.plan.path
    seg, s = 3, path.perimeter - 0.3 * DEFAULT.R  # on the end, past the corner
    th, thd, sd = 0.4, 6.0, -0.15
    lo, hi = torque_bounds(dyn, seg, th, thd, s, sd, 1.0)
    assert -1.0 <= lo < hi <= 1.0
    for tau in np.linspace(lo, hi, 7):
        n = dyn.normal_force(seg, th, thd, s, sd, dyn.accel(seg, th, thd, s, sd, tau)[0])
        assert n >= N_MARGIN - 1e-9
    limit = lo if lo > -1.0 else hi  # the bound that the normal force sets
    n = dyn.normal_force(seg, th, thd, s, sd, dyn.accel(seg, th, thd, s, sd, limit)[0])
    assert n == pytest.approx(N_MARGIN, abs=1e-9)


def _run(params: Params, seed: int):
    """The revolve from the ball at rest 70 mm out, through the lab (LabCore on SimRig,
    the default sensors) with the controller on the default model, the plant ``params``,
    until it finishes or fails."""
    x0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.07, "d_dot": 0.0}
    core = sim_core("revolve", DEFAULT, x0, seed, plant=params, revolve=family_for(DEFAULT))
    return run_trial(core, "revolve", 6.0, stop_when_done=True, target=0.05)


@pytest.mark.parametrize("seed", range(2))
def test_revolve_carries_the_ball_to_the_other_face_with_the_camera(tracker, seed):
    run = _run(DEFAULT, seed)
    assert not run.failed and run.done
    assert list(dict.fromkeys(run["phase"])) == ["approach", "turn", "balance"]
    assert run.final.contact == "flat" and run.final.face == "bottom"
    assert abs(run.final.d - 0.05) < 0.003
    assert abs(math.remainder(run.final.theta - math.pi, 2 * math.pi)) < 0.02
    turn = run["normal_force"][run["phase"] == "turn"]
    assert turn.min() > N_MARGIN - 0.005  # the clip's margin, less the model's error
    assert all(e.kind == "edge" for e in run.events)  # never left the surface


@pytest.mark.parametrize("scale", [0.9, 1.1])
def test_revolve_fits_the_ball_friction_on_its_approach_and_turns_with_it(scale):
    """10 % more or less ball friction than the model: the nominal plan alone lost the
    ball from +5 % (docs/manoeuvres.md); the approach fits the friction within 4 % and the
    turn takes the family's plan for it."""
    run = _run(DEFAULT.replace(b2=DEFAULT.b2 * scale), 0)
    assert run.behaviour.friction_scale == pytest.approx(scale, abs=0.04)
    assert not run.failed and run.done
    assert run.final.face == "bottom" and abs(run.final.d - 0.05) < 0.003


def test_the_family_blends_its_two_nearest_plans_and_clamps_at_its_ends():
    family = family_for(DEFAULT)
    assert family.scales == sorted(FRICTION_SCALES)
    a, b = family.trackers[1.0], family.trackers[1.05]
    mid = family.at(1.025)
    assert mid.ref == pytest.approx(0.5 * (a.ref + b.ref))
    assert mid.gains[10] == pytest.approx(0.5 * (a.gains[10] + b.gains[10]))
    assert family.at(1.0) is a
    assert family.at(2.0) is family.trackers[max(FRICTION_SCALES)]
    assert family.at(0.1) is family.trackers[min(FRICTION_SCALES)]


def test_a_friction_without_a_plan_ends_the_family_on_that_side(monkeypatch):
    """No plan for 1.15: the family stops at 1.1 and a higher fitted friction clamps
    there, rather than the revolve failing to load; no plan for the nominal friction is
    a PlanNotFound."""
    plan_for = plans.plan_for

    def no_plan_above(problem):
        if problem.params.b2 > 1.12 * DEFAULT.b2:
            raise PlanNotFound("revolve: no half turn (test)")
        return plan_for(problem)

    monkeypatch.setattr(plans, "plan_for", no_plan_above)
    monkeypatch.setattr(plans, "_families", {})
    family = family_for(DEFAULT)
    assert family.scales == [0.85, 0.9, 0.95, 1.0, 1.05, 1.1]
    assert family.at(1.3) is family.trackers[1.1]
    with pytest.raises(PlanNotFound, match="no half turn"):
        family_for(DEFAULT.replace(b2=DEFAULT.b2 * 1.2))


def _lab_run(seed: int) -> dict:
    """The revolve preset through LabCore on SimRig (full sensor model) until it ends."""
    core = LabCore(find_preset("revolve"), seed=seed, params=DEFAULT)
    out = {"done": False, "turn": [], "liftoff": [], "switch": math.nan}
    try:
        for k in range(round(core.preset.length / core.period)):
            sample = core.tick(k * core.period)
            if sample["phase"] == "turn":
                out["turn"].append(sample)
            for e in core.drain_events():
                if e["message"].startswith("balance -> revolve"):
                    out["switch"] = e["t"]
                if e["message"].startswith("liftoff"):
                    out["liftoff"].append(e["t"])
                out["done"] |= e.get("finished") == "revolve"
            if out["done"] or not core.safety["ok"] or sample["mode"] == "hold":
                break
    finally:
        core.close()
    return out


def test_revolve_through_the_lab_on_the_default_parameters(tracker):
    """The hand-over from the lab's LQR balance (which swings the beam by +-0.03 rad)
    neither throws the ball nor overshoots the start point; the turn then completes."""
    runs = [_lab_run(seed) for seed in range(3)]
    start_d = 0.5 * DEFAULT.d1 - CORNER_GAP
    for run in runs:
        assert run["switch"] == pytest.approx(2.0, abs=0.01)
        turn_start = run["turn"][0]
        assert abs(turn_start["d"] - start_d) < 0.002  # parked at rest by the corner
        assert not [t for t in run["liftoff"] if t < turn_start["t"]]
    done = [run for run in runs if run["done"]]
    assert len(done) >= 2
    for run in done:
        assert min(s["normal_force"] for s in run["turn"]) > N_MARGIN - 0.005


def _benchmark():
    return load_benchmark("revolve_success")


def test_revolve_through_the_lab_on_perturbed_plants():
    """A small version of benchmarks/revolve_success.py (its default set: the dynamics
    5 % off, the geometry 1 %): seeds 0-5, where all 50 of the benchmark complete."""
    bench = _benchmark()
    preset, keys = find_preset("revolve"), bench.PERTURBED["measured"]
    results = [bench.trial(preset, DEFAULT, seed, keys) for seed in range(6)]
    assert sum(done for done, *_ in results) >= 5
    assert max(abs(err) for *_, err in results) < 0.04  # the friction fit, every run


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="n_min"):
        TurnProblem(DEFAULT, n_min=0.5)
    with pytest.raises(ValueError, match="max_duration"):
        TurnProblem(DEFAULT, max_duration=0.1)
    with pytest.raises(ValueError, match="final_d"):
        RevolveBehaviour(DEFAULT, family_for(DEFAULT), final_d=0.2)
    with pytest.raises(ValueError, match="end_gap"):
        TurnProblem(DEFAULT, end_gap=(0.02, 0.01))


def _no_planning(monkeypatch):
    """A fresh loop process that must not plan or build a tracker."""

    def build(*_):
        raise AssertionError("the loop built a tracker or planned")

    monkeypatch.setattr(plans, "_families", {})
    monkeypatch.setattr(plans, "family_for", build)
    monkeypatch.setattr(TurnTracker, "__init__", build)


def test_the_loop_adopts_the_trackers_the_web_side_sent_with_the_preset(monkeypatch):
    """The web side's prepare() builds the revolve's trackers at preset load and sends
    them through the queue (a pickle); the loop process uses them: it builds none
    between two ticks, and the tick that starts the revolve finds them ready."""
    cmd = pickle.loads(
        pickle.dumps(
            prepare({"type": "preset", "preset": find_preset("revolve").to_dict()}, DEFAULT)
        )
    )
    sent = cmd["revolve"]
    assert sent.trackers[1.0].plan is None  # pickled without the plan's model functions
    core = LabCore(find_preset("thesis-pid"), params=DEFAULT)
    _no_planning(monkeypatch)
    core.apply(cmd)
    core.apply({"type": "mode", "mode": "revolve", "target": 0.05})
    assert core.supervisor.behaviour.family is sent
    core.close()


def test_the_loop_process_starts_with_the_trackers_planned_by_the_web_side(monkeypatch):
    """``flyingball serve --preset revolve``: the web side plans before it spawns the loop
    process (whose start has a timeout), which gets the family with its factory."""
    from server.runtime import make_lab_core

    sent = pickle.loads(pickle.dumps(family_for(DEFAULT)))
    _no_planning(monkeypatch)
    core = make_lab_core(find_preset("revolve").to_dict(), "sim", 0, 200.0, revolve=sent)
    assert core.revolve is sent
    core.close()


def test_a_fitted_friction_beyond_the_plans_stops_the_revolve_before_the_turn():
    """40 % more ball friction than the model: no plan holds it, so the revolve fails on
    its approach with the fitted value (the supervisor then levels the beam) instead of
    turning and throwing the ball; a restart forgets the fit."""
    run = _run(DEFAULT.replace(b2=DEFAULT.b2 * 1.4), 0)
    behaviour = run.behaviour
    assert "beyond the plans for 0.85-1.15" in run.failed
    assert "turn" not in run["phase"]
    assert behaviour.friction_scale == pytest.approx(1.4, abs=0.05)
    behaviour.start(Estimate(0.0, 0.0, 0.0))
    assert behaviour.friction_scale is None and behaviour.phase == "wait"
    assert behaviour.tracker is behaviour.family.at(1.0)


def test_without_the_web_side_the_loop_builds_the_trackers_at_configure():
    core = LabCore(find_preset("thesis-pid"), params=DEFAULT)
    core.configure(find_preset("revolve"), plans={})  # a headless run: no web side
    assert core.revolve is family_for(DEFAULT)
    core.close()


def test_a_revolve_with_no_plan_is_disabled_and_says_why(monkeypatch):
    """The preset still runs (balance, hold, stop); requesting the revolve is refused with
    the planner's reason, and the event log said it at activation."""

    def none(*_):
        raise PlanNotFound("revolve: no half turn for b2=9 (test)")

    monkeypatch.setattr(plans, "_families", {})
    monkeypatch.setattr(plans, "plan_for", none)
    core = LabCore(find_preset("revolve"), params=DEFAULT)
    events = [e["message"] for e in core.drain_events()]
    assert any("no half turn for b2=9 (test): the revolve is disabled" in m for m in events)
    with pytest.raises(ValueError, match="no half turn for b2=9"):
        core.apply({"type": "mode", "mode": "revolve", "target": 0.05})
    assert core.apply({"type": "mode", "mode": "hold"})["mode"] == "hold"
    core.close()
