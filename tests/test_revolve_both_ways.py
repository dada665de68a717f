"""Issue 16: the revolve over either end from either face, and the modes on the turned beam.

The controllers are written for the top face and the right end; :class:`FaceFrame` takes
the beam's symmetries (the mirror x -> -x, and the half turn) to run them on any face
over either end. The first tests check those symmetries on the simulated plant itself;
the journeys run LabCore on SimRig on the virtual clock: revolve, balance on the turned
face at a reference, hold, revolve back over either end, balance on the original face.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from server.commands import CommandError
from server.control.behaviour import Action, Estimate
from server.control.face_frame import FaceFrame
from server.control.modes import Mode
from server.headless import find_preset
from server.lab import ANGLE_LIMIT, LabCore
from server.plans import family_for
from server.rig.emulated import build_emulated_rig
from server.rig.simrig import SimRig
from server.rigs import initial_state
from sim import Params, Plant, State
from sim.sensors import SensorSettings

DEFAULT = Params.thesis()


def _roll(x0: State, torque: float, t: float = 0.4) -> State:
    plant = Plant(DEFAULT, x0=x0)
    for _ in range(round(t / 0.001)):
        plant.step(torque, 0.001)
    return plant.state


@pytest.mark.parametrize(
    ("frame", "theta0", "face", "d0"),
    [
        (FaceFrame(0.0, -1.0), -0.05, "top", -0.06),  # mirror: the left end, top face
        (FaceFrame(math.pi, 1.0), math.pi + 0.05, "bottom", -0.06),  # the half turn
        (FaceFrame(math.pi, -1.0), math.pi - 0.05, "bottom", 0.06),  # both
    ],
)
def test_the_plant_is_the_same_in_the_frame_of_each_face_and_end(frame, theta0, face, d0):
    """The plant started at the frame's image of a top-face state and driven with the
    image of its torque stays that state's image (x -> sign x, theta -> the frame's)."""
    tau = 0.02
    ref = _roll(State("flat", 0.05, 0.0, d=0.06, d_dot=0.0), tau)
    img = _roll(State("flat", theta0, 0.0, d=d0, d_dot=0.0, face=face), frame.sign * tau)
    assert img.contact == ref.contact == "flat" and img.face == face
    assert frame.theta(img.theta) == pytest.approx(ref.theta, abs=1e-9)
    assert frame.reference(img.d) == pytest.approx(ref.d, abs=1e-9)
    assert frame.sign * img.x == pytest.approx(ref.x, abs=1e-9)
    assert img.y == pytest.approx(ref.y, abs=1e-9)


def test_a_frame_maps_an_estimate_in_and_its_action_out():
    frame = FaceFrame.at(math.pi - 0.01, "left")
    assert (frame.level, frame.sign, frame.face, frame.d_sign) == (math.pi, -1.0, "bottom", 1.0)
    x, y = -0.08, DEFAULT.R  # a ball on the turned beam at beam-frame d = 0.08
    est = Estimate(1.0, math.pi - 0.01, 0.2, x=x, y=y, ball_found=True, d_measured=0.08)
    view = frame.estimate(est, math.pi)
    assert (view.theta, view.theta_dot, view.x) == pytest.approx((0.01, -0.2, 0.08))
    assert view.d_measured == pytest.approx(0.08)  # mirrored and turned: the same d
    act = frame.action(Action(theta_ref=0.1, torque=0.2, torque_ff=0.01, d_ref=0.05))
    assert (act.theta_ref, act.torque, act.torque_ff, act.d_ref) == pytest.approx(
        (math.pi - 0.1, -0.2, -0.01, 0.05)
    )
    with pytest.raises(ValueError, match="end: must be one of right, left"):
        FaceFrame.at(0.0, "up")


def _ticks(core, seconds: float, log: list) -> dict:
    """Run ``core`` for ``seconds`` of loop time; stop early on a safety trip."""
    sample = {}
    for _ in range(round(seconds / core.period)):
        sample = core.tick(core.t_next)
        log.extend(core.drain_events())
        if not core.safety["ok"]:
            break
    return sample


def _revolve(core, log: list, **command) -> dict:
    """Request the revolve and run until it has finished balancing on the other face."""
    core.apply({"type": "mode", "mode": "revolve", **command})
    for _ in range(round(12.0 / core.period)):
        sample = core.tick(core.t_next)
        events = core.drain_events()
        log.extend(events)
        assert core.safety["ok"], core.safety
        assert sample["mode"] == "revolve", [e["message"] for e in log[-5:]]
        if any(e.get("finished") == "revolve" for e in events):
            return sample
    raise AssertionError("the revolve did not finish in 12 s")


def _settled(core, log, d_ref: float, level: float, seconds: float = 6.0) -> dict:
    """Balance at ``d_ref`` (beam frame) for ``seconds``; the ball is there, on the face
    up at ``level``, the beam within the angle limit of it all the while."""
    core.apply({"type": "reference", "d": d_ref})
    samples = [_ticks(core, 0.01, log) for _ in range(round(seconds / 0.01))]
    assert core.safety["ok"], core.safety
    tilt = np.array([s["theta"] for s in samples]) - level
    assert np.abs(tilt).max() < ANGLE_LIMIT
    last = samples[-1]
    assert last["mode"] == "balance" and last["contact"] == "flat"
    assert abs(last["d"] - d_ref) < 0.01
    assert abs(last["theta"] - level) < 0.05
    return last


@pytest.fixture(scope="module")
def family():
    return family_for(DEFAULT)


def _core(family, seed: int = 0) -> LabCore:
    """The revolve preset (LQR balance at 70 mm) on SimRig, balanced for 1.9 s; the
    first command then stops its program (which would request the revolve at 2 s)."""
    core = LabCore(find_preset("revolve"), seed=seed, params=DEFAULT, revolve=family)
    _ticks(core, 1.9, [])
    assert core.safety["ok"] and core.supervisor.mode == Mode.BALANCE
    return core


@pytest.mark.parametrize("command", [{"end": "left"}, {}], ids=["left", "default-right"])
def test_the_revolve_s_mode_event_names_the_end_chosen(family, command):
    """Every page shows the events: an observer sees which way the beam will turn."""
    core, log = _core(family), []
    try:
        core.apply({"type": "mode", "mode": "revolve", **command})
        _ticks(core, 0.01, log)
        messages = [e["message"] for e in log + core.drain_events() if e["kind"] == "mode"]
        end = command.get("end", "right")
        assert f"balance -> revolve: user request over the {end} end" in messages, messages
    finally:
        core.close()


@pytest.mark.parametrize(("back", "level_back"), [("left", 0.0), ("right", 2 * math.pi)])
def test_revolve_there_and_back_with_balance_and_hold_between(family, back, level_back):
    """Right from the top face; balance on the turned face at a reference (beam frame);
    hold keeps it up; revolve back over ``back``; balance on the original face."""
    core, log = _core(family), []
    try:
        end = _revolve(core, log)  # the default: over the right end
        assert end["contact"] == "flat" and abs(end["theta"] - math.pi) < 0.05
        core.apply({"type": "mode", "mode": "balance"})
        assert core.status()["allowed_modes"].count("revolve") == 1
        turned = _settled(core, log, -0.03, math.pi)
        assert turned["ball_x"] == pytest.approx(0.03, abs=0.01)  # d on the turned beam
        core.apply({"type": "mode", "mode": "hold"})
        held = _ticks(core, 1.0, log)
        assert held["contact"] == "flat" and abs(held["theta"] - math.pi) < 0.02
        core.apply({"type": "mode", "mode": "balance"})
        _settled(core, log, 0.0, math.pi, 3.0)
        back_end = _revolve(core, log, end=back)
        assert abs(back_end["theta"] - level_back) < 0.05
        core.apply({"type": "mode", "mode": "balance"})
        _settled(core, log, 0.04, level_back)
    finally:
        core.close()
    assert not [e for e in log if e["kind"] == "safety"]


def test_revolve_over_the_left_end_from_the_top_face(family):
    """The mirror image of the default: the beam turns clockwise to -pi, the ball over
    the end on the viewer's left, and it ends at the mirror image of the default target."""
    core, log = _core(family), []
    try:
        end = _revolve(core, log, end="left")
        assert abs(end["theta"] + math.pi) < 0.05 and end["contact"] == "flat"
        assert end["d_ref"] == pytest.approx(-0.05)
        assert end["ball_x"] == pytest.approx(0.05, abs=0.005)  # mirror of the right's -0.05
    finally:
        core.close()


def test_the_angle_limit_on_the_turned_beam_is_measured_from_its_level(family):
    """Balance on the turned face trips 1.2 rad from pi, as on the top face from 0."""
    core, log = _core(family), []
    try:
        _revolve(core, log)
        core.apply({"type": "mode", "mode": "balance"})
        _ticks(core, 0.5, log)
        assert core.safety["ok"]
        core.rig.plant.reset(State("flat", math.pi + ANGLE_LIMIT + 0.01, 0.0, d=0.0,
                                   d_dot=0.0, face="bottom"), core.t)  # fmt: skip
        _ticks(core, 0.05, log)
        assert not core.safety["ok"] and "beyond the limit" in core.safety["reason"]
        assert core.supervisor.mode.value == "stop"
    finally:
        core.close()


def test_balance_is_refused_half_way_through_the_turn(family):
    """The beam beyond the angle limit from either level (the revolve turning it): a
    balance press would stop the rig at once, so it is refused naming ``mode`` and the
    limit, and the turn goes on to balance on the other face."""
    core, log = _core(family), []
    try:
        core.apply({"type": "mode", "mode": "revolve"})
        sample = _ticks(core, 0.005, log)
        while abs(sample["theta"] - math.pi / 2) > 0.2:
            sample = _ticks(core, 0.005, log)
        with pytest.raises(CommandError, match=r"within 69 deg of level and it is [+-]\d+ deg"):
            core.apply({"type": "mode", "mode": "balance"})
        assert core.supervisor.mode == Mode.REVOLVE and core.safety["ok"]
        sample = _ticks(core, 8.0, log)
        assert core.safety["ok"] and abs(sample["theta"] - math.pi) < 0.05
        core.apply({"type": "mode", "mode": "balance"})  # on the turned face: it balances
        assert core.supervisor.mode == Mode.BALANCE
    finally:
        core.close()


def test_the_throw_is_refused_on_the_turned_beam(family):
    """Its plans are for the top face up: refused naming ``mode``, the beam balancing on;
    an ``end`` that is not one is refused naming ``end``."""
    core, log = _core(family), []
    try:
        _revolve(core, log)
        core.apply({"type": "mode", "mode": "balance"})
        core.preset = dataclasses.replace(core.preset, modes=(*core.preset.modes, "throw"))
        core.supervisor.machine.enabled |= {Mode.THROW}
        with pytest.raises(CommandError, match="the throw is planned for the top face") as exc:
            core.apply({"type": "mode", "mode": "throw"})
        assert exc.value.field == "mode"
        with pytest.raises(CommandError, match="one of right, left") as exc:
            core.apply({"type": "mode", "mode": "revolve", "end": "top"})
        assert exc.value.field == "end"
        assert core.supervisor.mode == Mode.BALANCE
    finally:
        core.close()


def test_there_and_back_on_the_emulated_rig(family):
    """The same journey on real moteus over a virtual CAN bus and the rendered camera
    (its noise, shake, blur and jitter): right, balance and hold on the turned face,
    back over the left end, balance on the original face."""
    preset = find_preset("revolve")
    rig = build_emulated_rig(DEFAULT, seed=1, x0=initial_state(preset))
    core, log = LabCore(preset, rig=rig, seed=1, params=DEFAULT, revolve=family), []
    try:
        _ticks(core, 1.9, log)
        end = _revolve(core, log)
        assert abs(end["theta"] - math.pi) < 0.05
        core.apply({"type": "mode", "mode": "balance"})
        _settled(core, log, -0.02, math.pi, 4.0)
        core.apply({"type": "mode", "mode": "hold"})
        held = _ticks(core, 1.0, log)
        assert held["contact"] == "flat" and abs(held["theta"] - math.pi) < 0.02
        core.apply({"type": "mode", "mode": "balance"})
        _settled(core, log, 0.0, math.pi, 3.0)
        back = _revolve(core, log, end="left")
        assert abs(back["theta"]) < 0.05
        core.apply({"type": "mode", "mode": "balance"})
        _settled(core, log, 0.03, 0.0, 4.0)
    finally:
        core.close()
    assert not [e for e in log if e["kind"] == "safety"]


def test_an_exercise_started_on_the_turned_beam_balances_it_and_revolves_back(family):
    """The revolve preset started with the bottom face up (a rig left turned): its
    initial balance holds the ball there, its program's revolve (over the right end as
    seen) turns the beam on to 2 pi, the top face up again."""
    preset = find_preset("revolve")
    x0 = State("flat", math.pi, 0.0, d=0.05, d_dot=0.0, face="bottom")
    rig = SimRig(DEFAULT, SensorSettings(**preset.sensor), seed=0, x0=x0)
    core, log = LabCore(preset, rig=rig, params=DEFAULT, revolve=family), []
    try:
        sample = _ticks(core, 1.9, log)
        assert core.safety["ok"] and sample["mode"] == "balance"
        assert sample["d"] == pytest.approx(0.07, abs=0.005)  # the preset's reference,
        assert sample["ball_x"] == pytest.approx(-0.07, abs=0.005)  # on the viewer's left
        for _ in range(round(8.0 / core.period)):
            sample = core.tick(core.t_next)
            log.extend(core.drain_events())
            assert core.safety["ok"], core.safety
            if any(e.get("finished") == "revolve" for e in log):
                break
        assert abs(sample["theta"] - 2 * math.pi) < 0.05 and sample["contact"] == "flat"
        assert sample["d"] == pytest.approx(0.05, abs=0.005)  # the program's target
    finally:
        core.close()


def test_a_throw_with_the_top_face_up_a_turn_on_runs_about_2_pi():
    """After two revolves the same way the top face is up at 2 pi: the throw runs about
    that level (it does not unwind the turn) and the ball lands and is balanced."""
    preset = find_preset("throw")
    x0 = State("flat", 2 * math.pi, 0.0, d=-0.05, d_dot=0.0)
    rig = SimRig(DEFAULT, SensorSettings(**preset.sensor), seed=0, x0=x0)
    core, log = LabCore(preset, rig=rig, params=DEFAULT), []
    try:
        samples = [_ticks(core, 0.01, log) for _ in range(round(preset.length / 0.01))]
    finally:
        core.close()
    assert not [e for e in log if e["kind"] == "safety"]
    assert any(e.get("finished") == "throw" for e in log)
    theta = np.array([s["theta"] for s in samples])
    assert np.abs(theta - 2 * math.pi).max() < 1.2
    assert samples[-1]["contact"] == "flat" and abs(samples[-1]["d"] - 0.05) < 0.01


def test_the_thesis_pipeline_balances_the_turned_beam_within_its_tilt_limit():
    """The thesis-pid exercise on a beam left turned: its PID's steps (0, then 50 mm at
    6 s) are followed on the bottom face, the beam-angle reference within the preset's
    tilt limit of pi, and d = 50 mm is 50 mm on the viewer's left."""
    preset = find_preset("thesis-pid")
    x0 = State("flat", math.pi, 0.0, d=0.0, d_dot=0.0, face="bottom")
    rig = SimRig(DEFAULT, SensorSettings(**preset.sensor), seed=0, x0=x0)
    core, log = LabCore(preset, rig=rig, params=DEFAULT), []
    try:
        samples = [_ticks(core, 0.01, log) for _ in range(1200)]
        tilt = core.supervisor.gains["tilt_limit"]
    finally:
        core.close()
    assert not [e for e in log if e["kind"] == "safety"]
    refs = np.array([s["theta_ref"] for s in samples])
    assert np.abs(refs - math.pi).max() <= tilt + 1e-9
    assert np.abs(refs - math.pi).max() > 0.5 * tilt  # the step did tilt the beam
    last = samples[-1]
    assert last["mode"] == "balance" and last["contact"] == "flat"
    assert last["d"] == pytest.approx(0.05, abs=0.003)
    assert last["ball_x"] == pytest.approx(-0.05, abs=0.003)
