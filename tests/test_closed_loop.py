"""Issue 3's acceptance in simulation, with the default sensor model (30 ms frames,
30 ms latency, 0.25 mm noise): the shipped presets balance the ball on the steps of
Fig. 7.3, and the model-based pipeline beats the thesis pipeline."""

import pytest

from server.headless import find_preset, run_preset

PROGRAM_REFS = [0.0, 0.05, 0.0, -0.05, 0.0]


@pytest.fixture(scope="module")
def runs():
    return {name: run_preset(find_preset(name), seed=1) for name in ("thesis-pid", "lqr")}


@pytest.mark.parametrize("name", ["thesis-pid", "lqr"])
def test_every_step_settles_within_2mm_inside_4s(runs, name):
    s = runs[name]
    assert not s["ball_lost"]
    assert [st["reference"] for st in s["steps"]] == PROGRAM_REFS
    for st in s["steps"]:
        assert st["settling_time"] < 4.0, st
        assert st["steady_state_error"] < 0.002, st
    assert s["passed"], s["criteria"]


def test_lqr_settles_faster_and_overshoots_less_than_thesis_pid(runs):
    pid, lqr = runs["thesis-pid"], runs["lqr"]
    assert lqr["settling_time"] < pid["settling_time"]
    assert lqr["overshoot"] < pid["overshoot"]
    ratio = lqr["settling_time"] / pid["settling_time"]
    print(f"settling time lqr/thesis-pid = {ratio:.2f}")
    assert ratio < 0.9


def test_thesis_pid_settles_on_the_emulated_rig():
    """Issue 5's acceptance, shortened: the real moteus library over the virtual CAN bus,
    rendered camera frames and the real detector; steps of -50, 0, +50 mm."""
    from server.presets import Preset

    base = find_preset("thesis-pid").to_dict()
    base["program"] = {"steps": [0.0, 0.05, 0.0, -0.05], "step_duration": 2.5}
    s = run_preset(Preset.from_dict(base), seed=2, rig="emulated")
    assert not s["ball_lost"]
    assert [st["reference"] for st in s["steps"]] == [0.0, 0.05, 0.0, -0.05]
    for st in s["steps"]:
        assert st["settling_time"] < 2.0, st  # within +-2 mm (the issue asks +-3 mm)
        assert st["steady_state_error"] < 0.002, st


def test_moteus_position_mode_is_an_alternative_actuator_path():
    """The beam-angle loop closed inside the motor controller (kp, kd from the cascade)."""
    from server.presets import Preset

    base = find_preset("thesis-pid").to_dict()
    base["program"] = {"steps": [0.0, 0.05], "step_duration": 2.5}
    base["gains"]["position_mode"] = {"value": True}
    s = run_preset(Preset.from_dict(base), seed=4)
    assert not s["ball_lost"]
    assert s["steps"][1]["settling_time"] < 2.0
    assert s["steps"][1]["steady_state_error"] < 0.002
