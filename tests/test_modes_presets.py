"""The mode state machine and preset validation: errors name the field and the range."""

import tomllib

import pytest

from server.control.modes import Mode, ModeError, ModeMachine
from server.presets import Preset, PresetError, load_presets, shipped_presets_dir


def test_transitions_and_log():
    m = ModeMachine()
    m.request("balance", 0.1, "student")
    m.request("throw", 0.2, "student")
    assert m.mode == Mode.THROW
    with pytest.raises(ModeError) as err:
        m.request("revolve", 0.3, "student")
    msg = str(err.value)
    assert "'throw'" in msg and "'revolve'" in msg and "balance, hold, stop" in msg
    m.request("stop", 0.4, "button")
    with pytest.raises(ModeError, match="allowed from 'stop': hold, stop"):
        m.request("balance", 0.5, "student")
    assert [(tr.t, tr.after.value, tr.reason) for tr in m.log] == [
        (0.1, "balance", "student"),
        (0.2, "throw", "student"),
        (0.4, "stop", "button"),
    ]


def test_unknown_mode_and_disabled_mode():
    m = ModeMachine(enabled={Mode.BALANCE})
    with pytest.raises(ModeError, match="'fly'"):
        m.request("fly", 0.0, "x")
    with pytest.raises(ModeError, match="allowed from 'hold': balance, hold, stop"):
        m.request("balance_round", 0.0, "x")


def test_calibrate_is_the_labs_own_mode_never_a_mode_request():
    """Calibrate is entered by the lab (the calibration page) from hold only, is never
    offered as a user's mode, and leaves to hold or stop."""
    m = ModeMachine(enabled={Mode.BALANCE})
    assert "calibrate" not in m.allowed()
    with pytest.raises(ModeError, match="cannot go from 'hold' to 'calibrate'") as err:
        m.request("calibrate", 0.0, "student")
    assert err.value.field == "mode"
    m.request("balance", 0.1, "student")
    with pytest.raises(ModeError, match="'balance' to 'calibrate'"):
        m.request(Mode.CALIBRATE, 0.2, "calibration page", by_lab=True)
    m.request("hold", 0.3, "student")
    m.request(Mode.CALIBRATE, 0.4, "calibration page", by_lab=True)
    assert m.mode == Mode.CALIBRATE and m.allowed() == ["hold", "stop"]
    with pytest.raises(ModeError, match="allowed from 'calibrate': hold, stop"):
        m.request("balance", 0.5, "student")
    m.request("stop", 0.6, "button")
    with pytest.raises(ModeError, match="'stop' to 'calibrate'"):
        m.request(Mode.CALIBRATE, 0.7, "calibration page", by_lab=True)
    with pytest.raises(PresetError, match="unknown mode 'calibrate'"):
        Preset.from_dict({"name": "x", "modes": ["hold", "calibrate"]})


def test_shipped_presets_load_and_round_trip():
    presets, errors = load_presets(shipped_presets_dir())
    assert errors == []
    assert {"thesis-pid", "lqr"} <= set(presets)
    for p in presets.values():
        again = Preset.from_dict(tomllib.loads(p.to_toml()), source=p.source)
        assert again == p
    assert presets["thesis-pid"].length == 30.0


@pytest.mark.parametrize(
    ("change", "field", "text"),
    [
        ({"pipeline": "pid2"}, "pipeline", "thesis, lqr"),
        ({"modes": ["fly"]}, "modes", "unknown mode 'fly'"),
        ({"gains": {"kp": {"value": 0.9}}}, "gains.kp.value", "within [0, 0.05]"),
        ({"gains": {"kq": 1}}, "gains.kq", "unknown key"),
        ({"gains": {"kp": {"value": float("nan")}}}, "gains.kp.value", "within"),
        ({"reference": {"d": 0.5}}, "reference.d", "within [-0.07, 0.07]"),
        ({"sensor": {"latency": -1}}, "sensor.latency", "within [0, 0.3] s"),
        ({"criteria": {"fast": 1}}, "criteria.fast", "unknown key"),
        ({"program": {"steps": [0.0, 0.2]}}, "program.steps[1]", "within"),
        ({"handout": "../../etc/passwd"}, "handout", "Markdown file name"),
    ],
)
def test_bad_presets_name_the_field(change, field, text):
    with pytest.raises(PresetError) as err:
        Preset.from_dict({"name": "x", **change})
    assert err.value.field == field
    assert text in str(err.value)


def test_broken_file_is_reported_and_skipped(tmp_path):
    (tmp_path / "good.toml").write_text('name = "good"\n')
    (tmp_path / "bad.toml").write_text("name = \n")
    (tmp_path / "worse.toml").write_text('name = "worse"\n[gains.kp]\nvalue = "high"\n')
    presets, errors = load_presets(tmp_path)
    assert list(presets) == ["good"]
    assert len(errors) == 2 and any("gains.kp.value" in e for e in errors)


def test_command_checks():
    p = Preset.from_dict(
        {"name": "x", "gains": {"kd": {"value": 0.003, "locked": True}}, "modes": ["balance"]}
    )
    assert p.check_gains({"kp": 0.01}) == {"kp": 0.01}
    with pytest.raises(PresetError, match=r"gains.kp: must be within \[0, 0.05\]"):
        p.check_gains({"kp": 1.0})
    with pytest.raises(PresetError, match="locked"):
        p.check_gains({"kd": 0.001})
    assert p.check_gains({"kd": 0.001}, teacher=True) == {"kd": 0.001}
    with pytest.raises(PresetError, match="true or false"):
        p.check_gains({"estimator": 1})
    with pytest.raises(PresetError, match=r"d: must be within \[-0.07, 0.07\] m"):
        p.check_reference(0.08)
    with pytest.raises(PresetError, match="balance, hold, stop"):
        p.check_mode("throw")


def _sim_core(preset: Preset):
    from server.lab import LabCore
    from server.rigs import make_rig
    from sim.params import Params

    return LabCore(preset, make_rig("sim", preset, Params.thesis(), compiled=False))


def _run(core, seconds: float) -> None:
    for _ in range(round(seconds / core.period)):
        core.tick(core.t + core.period)


def test_hold_after_a_stop_on_the_sim_puts_the_fallen_ball_back():
    """After STOP the motor is off and the ball rolls away; hold (what the page says to
    press) re-arms and the simulator puts the ball back, instead of stopping again."""
    preset = Preset.from_dict({"name": "x", "modes": ["hold", "balance"],
                               "reference": {"ball": 0.03}})  # fmt: skip
    core = _sim_core(preset)
    _run(core, 0.5)
    core.apply({"type": "mode", "mode": "stop"})
    _run(core, 1.0)
    assert core.rig.truth().contact == "lost"
    core.apply({"type": "mode", "mode": "hold"})
    assert core.rig.truth().contact == "flat" and core.rig.truth().d == 0.03
    _run(core, 1.0)
    assert core.status()["mode"] == "hold" and core.safety["ok"] is True
    core.apply({"type": "mode", "mode": "balance"})
    _run(core, 2.0)
    assert core.status()["mode"] == "balance" and core.rig.truth().contact == "flat"
    assert any("put it back" in e["message"] for e in core.drain_events())


def test_the_teachers_edit_of_the_running_preset_does_not_restart_it():
    """A preset command with restart=False keeps the ball, the mode and the program, and
    applies the edited gain values, ranges and modes."""
    data = {"name": "x", "modes": ["hold", "balance"],
            "program": {"steps": [0.0, 0.02, 0.0], "step_duration": 2.0}}  # fmt: skip
    core = _sim_core(Preset.from_dict(data))
    _run(core, 3.0)  # the program moved the reference to 0.02
    d_before, t_before = core.rig.truth().d, core.t
    edited = {**data, "modes": ["hold", "balance", "balance_round"],
              "gains": {"kp": {"value": 0.005, "max": 0.02}}}  # fmt: skip
    reply = core.apply({"type": "preset", "preset": edited, "restart": False})
    assert reply["restarted"] is False
    status = core.status()
    assert status["gains"]["kp"] == 0.005  # the teacher's new value
    assert status["mode"] == "balance" and core.t == t_before
    assert status["reference"]["d"] == 0.02
    assert core.rig.truth().d == d_before  # the ball was not put back
    assert len(core.program) == 1  # the program plays on (one step left)
    assert "balance_round" in status["allowed_modes"]
    core.apply({"type": "reference", "d": 0.05})
    narrower = {**edited, "program": {}, "reference": {"min": -0.03, "max": 0.03}}
    core.apply({"type": "preset", "preset": narrower, "restart": False})
    assert core.status()["reference"]["d"] == 0.03  # clipped into the new range
    reply = core.apply({"type": "preset", "preset": edited, "restart": True})
    assert reply["restarted"] is True and len(core.program) == 3


def test_every_shipped_preset_tells_a_first_time_student_what_to_do() -> None:
    """The page's goal line is the preset's description: none is empty, none is a copy
    of another preset's, and every exercise (ex01-ex08) has its handout."""
    presets, errors = load_presets(shipped_presets_dir())
    assert not errors and len(presets) >= 13
    goals = {name: p.description.strip() for name, p in presets.items()}
    assert all(len(goal) >= 30 for goal in goals.values()), goals
    assert len(set(goals.values())) == len(goals)
    for name, preset in presets.items():
        if name.startswith("ex"):
            assert preset.handout and (shipped_presets_dir() / preset.handout).is_file(), name
