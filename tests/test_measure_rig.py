"""Issue 16: measuring what the model needs on the emulated rig, closed loop on its
virtual clock: the ball's friction b2 from camera tracks, the torque constant from the
ball's static moment, and the lab refusing torque-commanding modes when it is off."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from server.cli import main
from server.commands import CommandError
from server.control.modes import Mode
from server.control.turn_plan import PlanNotFound
from server.headless import find_preset
from server.lab import LabCore
from server.presets import Preset
from server.rig.ball_friction import BallRun, fit_ball_friction
from server.rig.config import RigConfig
from server.rig.emulated import build_emulated_rig
from server.rig.measure import BallReleases, EmulatedHands, StaticMoments, run_procedure
from server.rig.moteus_emu import EmulatedMoteus
from server.rig.torque_constant import TorqueCheck, commands_torque, fit_torque_ratio
from server.rigs import rig_torque_check
from server.tomlio import read_table
from sim.params import IDENTIFIED_B2, Params

TILTS = (0.08, -0.08)  # rad: two releases, both signs (fast on the virtual clock)


def _releases(closer, params: Params, seed: int = 3):
    rig = build_emulated_rig(params, seed=seed)  # the realistic camera: noise, blur, jitter
    closer.append(rig.close)
    procedure = BallReleases(params.d1, TILTS, EmulatedHands(rig), params.torque_limit)
    run_procedure(rig, procedure, realtime=False, say=lambda _: None)
    return procedure.runs


@pytest.mark.parametrize(
    "b2",
    [Params.thesis().b2, IDENTIFIED_B2, 1.3 * Params.thesis().b2],
    ids=["thesis-tuned", "identified", "30-percent-off"],
)
def test_the_ball_friction_is_measured_within_10_percent(closer, b2):
    """The rig's b2 is the truth; the fit knows only the thesis's model (its b2 is
    where the fit starts) and the camera's track with its noise and latency."""
    runs = _releases(closer, Params.thesis().replace(b2=b2))
    assert len(runs) == len(TILTS)
    for run in runs:  # camera frames, some possibly without the ball
        assert len(run.t_camera) >= 20
    result = fit_ball_friction(runs, Params.thesis())
    print(f"true b2 {b2:.4e}: {result.summary()}")
    assert result.b2 == pytest.approx(b2, rel=0.10)
    assert 0 < result.b2_ci < 0.5 * result.b2
    assert result.rms_residual < 1e-3  # m: the camera's noise, not a model error
    assert abs(result.level_offset) < 2e-3


def test_the_fit_ignores_frames_without_the_ball_and_a_wrong_detection(closer):
    b2 = Params.thesis().b2
    runs = _releases(closer, Params.thesis().replace(b2=b2), seed=5)
    spoiled = []
    for run in runs:
        d = run.d.copy()
        d[5::4] = np.nan  # every fourth frame lost
        d[12] += 0.03  # one detection 30 mm off
        spoiled.append(BallRun(run.t_beam, run.theta, run.t_camera, d))
    result = fit_ball_friction(spoiled, Params.thesis())
    assert result.b2 == pytest.approx(b2, rel=0.10)


def test_the_fit_refuses_a_record_where_the_ball_did_not_roll():
    t = np.arange(0.0, 2.0, 0.005)
    tc = np.arange(0.0, 2.0, 0.03)
    run = BallRun(t, np.full_like(t, 0.05), tc, np.full_like(tc, 0.07))
    with pytest.raises(ValueError, match="moved < 20 mm"):
        fit_ball_friction([run], Params.thesis())


class Teacher:
    """Does what the prompts of the real rig's procedure ask, on the emulated rig."""

    def __init__(self, rig) -> None:
        self.rig, self.prompts = rig, []

    def __call__(self, prompt: str) -> None:
        self.prompts.append(prompt)
        where = re.search(r"d = ([+-]\d+) mm", prompt)
        if prompt.startswith("Take the ball off"):
            self.rig.remove_ball()
        elif where:
            self.rig.place_ball(1e-3 * float(where.group(1)))


def test_on_the_real_rig_the_prompts_guide_the_teacher(closer):
    """Without hands the procedures wait for the camera to see what they asked for."""
    params = Params.thesis()
    rig = build_emulated_rig(params, seed=4)
    closer.append(rig.close)
    teacher = Teacher(rig)
    releases = BallReleases(params.d1, TILTS)
    run_procedure(rig, releases, realtime=False, say=teacher)
    assert teacher.prompts[0] == "Take the ball off the beam."
    assert "Hold the ball still at the high end (d = +70 mm)" in teacher.prompts[1]
    assert fit_ball_friction(releases.runs, params).b2 == pytest.approx(params.b2, rel=0.10)
    teacher.prompts.clear()
    moments = StaticMoments()
    run_procedure(rig, moments, realtime=False, say=teacher)
    assert [m.position for m in moments.moments] == [None, -0.06, 0.0, 0.06]
    assert "Put the ball on the beam at d = -60 mm and let it rest there." in teacher.prompts
    ratio = fit_torque_ratio(moments.moments, params.m2, params.g).ratio
    assert ratio == pytest.approx(1.0, rel=0.03)


# -- the torque constant -------------------------------------------------------------------
@pytest.fixture(scope="module")
def ratios(closer):
    """The measured ratio on the emulated rig per torque_scale (measured once)."""
    out = {}
    for scale in (1.0, 1.15):
        rig = build_emulated_rig(seed=2, torque_scale=scale)
        closer.append(rig.close)
        procedure = StaticMoments(hands=EmulatedHands(rig))
        run_procedure(rig, procedure, realtime=False, say=lambda _: None)
        p = rig.plant.params
        out[scale] = fit_torque_ratio(procedure.moments, p.m2, p.g)
    return out


@pytest.mark.parametrize("scale", [1.0, 1.15])
def test_the_torque_ratio_is_measured_within_3_percent(ratios, scale):
    result = ratios[scale]
    print(f"torque_scale {scale}: {result.summary()}")
    assert result.ratio == pytest.approx(1.0 / scale, rel=0.03)
    assert result.uncertainty < 0.01
    assert [m.position for m in result.moments] == [None, -0.06, 0.0, 0.06]
    for m in result.moments[1:]:  # the camera saw the ball where it was put
        assert m.x == pytest.approx(m.position, abs=0.003)
        assert m.frames >= 20


def test_the_emulated_controller_validates_its_torque_scale():
    for bad in (0.0, -1.0, 3.0, math.nan, True, "1"):
        with pytest.raises(ValueError, match=r"torque_scale: must be within \[0.5, 2\]"):
            EmulatedMoteus("emu-bad-scale", torque_scale=bad)


REFUSED = r"torque\.ratio: torque constant off by \+15 % \(tolerance 10 %"
#: throw and revolve on the thesis's cascade balance (its feedback runs with the error)
MANOEUVRES = Preset.from_dict({"name": "manoeuvres", "modes": ["hold", "balance", "throw",
                                                              "revolve"]})  # fmt: skip
NO_PLAN = PlanNotFound("revolve: not planned in this test")


def _lab(preset: Preset, check: TorqueCheck) -> LabCore:
    core = LabCore(preset, torque=check, revolve=NO_PLAN)
    for k in range(3):
        core.tick(k * core.period)
    return core


@pytest.mark.parametrize(
    ("preset", "mode", "start"),
    [(MANOEUVRES, "throw", "balance"), (MANOEUVRES, "revolve", "balance"),
     ("lqr", "balance", "hold"), ("balance-round", "balance_round", "hold")],
)  # fmt: skip
def test_a_torque_constant_off_by_15_percent_refuses_the_torque_modes(ratios, preset, mode, start):
    """As at another loop rate: the exercise runs, the event log says which modes are
    disabled and why (naming the field and the figures), requesting one is refused; an
    exercise that starts in a refused mode starts in hold."""
    preset = find_preset(preset) if isinstance(preset, str) else preset
    core = _lab(preset, TorqueCheck(ratios[1.15].ratio, 0.10, "rig.toml"))
    try:
        events = [e["message"] for e in core.drain_events() if e["kind"] == "error"]
        how = r"run flyingball identify-torque --rig rig\.toml --save rig\.toml"
        assert any(re.match(rf"{REFUSED}.*{how}.*: .*{mode}.* disabled", m) for m in events), events
        assert core.supervisor.mode == Mode(start)
        with pytest.raises(CommandError, match=REFUSED):
            core.apply({"type": "mode", "mode": mode})
        assert core.supervisor.mode == Mode(start)
    finally:
        core.close()


@pytest.mark.parametrize(("preset", "mode"), [(MANOEUVRES, "throw"), ("lqr", "balance")])
def test_an_exact_torque_constant_refuses_nothing(ratios, preset, mode):
    preset = find_preset(preset) if isinstance(preset, str) else preset
    core = _lab(preset, TorqueCheck(ratios[1.0].ratio, 0.10))
    try:
        assert not any("torque" in e["message"] for e in core.drain_events())
        if core.supervisor.mode != Mode(mode):
            core.apply({"type": "mode", "mode": mode})
        assert core.supervisor.mode == Mode(mode)
    finally:
        core.close()


def test_the_thesis_pipeline_and_round_pid_are_not_torque_modes():
    """The thesis's cascade balance runs with the torque constant off (its feedback
    absorbs it), as does the rounded end's PID."""
    assert not commands_torque("balance", "thesis", {})
    assert not commands_torque("balance_round", "thesis", {"controller": "pid"})
    assert commands_torque("balance_round", "thesis", {})
    assert commands_torque("balance", "lqr", {})


# -- the rig config and the CLI ------------------------------------------------------------
CONFIG = """# the rig in room 2
[motor]
controller_id = 1

[model]
m2 = 0.0327  # weighed
"""


def test_identify_torque_saves_the_ratio_and_the_config_refuses(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text(CONFIG)
    code = main(["identify-torque", "--torque-scale", "1.15", "--save", str(path), "--yes"])
    out = capsys.readouterr().out
    assert code == 1, out  # beyond the tolerance: saved (the lab refuses), and says so
    assert re.search(r"torque ratio \(reported / m2 g x\) = 0\.8[67]\d\d \+- ", out), out
    assert "torque constant off by +15 % (tolerance 10 %" in out
    table = read_table(path, "torque")
    assert table["ratio"] == pytest.approx(1 / 1.15, rel=0.03)
    assert table["tolerance"] == 0.10
    text = path.read_text()
    assert "# the rig in room 2" in text and "# weighed" in text
    config = RigConfig.load(path)
    assert config.torque.refusal().startswith("torque.ratio: torque constant off by +15 %")
    assert rig_torque_check(str(path)) == config.torque
    assert rig_torque_check("emulated", path) == config.torque
    assert rig_torque_check("sim") is None


def test_a_teachers_tolerance_is_kept_and_checked(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(CONFIG + "\n[torque]\nratio = 0.87\ntolerance = 0.2  # generous\n")
    config = RigConfig.load(path)
    assert config.torque == TorqueCheck(0.87, 0.2, str(path))
    assert config.torque.refusal() == ""
    path.write_text(CONFIG + "\n[torque]\nratio = 0.87\ntolerance = 2\n")
    with pytest.raises(ValueError, match=r"torque\.tolerance: must be > 0 and <= 1, got 2"):
        RigConfig.load(path)
    path.write_text(CONFIG + "\n[torque]\ntolerance = 0.1\n")
    with pytest.raises(ValueError, match=r"torque\.ratio: missing"):
        RigConfig.load(path)


def test_identify_ball_saves_b2_in_the_model_table(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text(CONFIG)
    truth = tmp_path / "truth.toml"
    truth.write_text(f"b2 = {IDENTIFIED_B2!r}\n")
    code = main(["identify-ball", "--params", str(truth), "--tilts", "0.08,-0.08",
                 "--save", str(path), "--yes"])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    match = re.search(r"b2 = (\S+) \+- (\S+) N m s/rad \(95 %\), RMS residual (\S+) mm", out)
    assert match, out
    assert float(match.group(1)) == pytest.approx(IDENTIFIED_B2, rel=0.10)
    model = read_table(path, "model")
    assert model["b2"] == pytest.approx(IDENTIFIED_B2, rel=0.10)
    assert model["m2"] == 0.0327
    assert "# weighed" in path.read_text()
    assert RigConfig.load(path).params().b2 == model["b2"]
