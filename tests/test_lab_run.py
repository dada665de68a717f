"""LabCore commands and the headless ``flyingball run`` (outputs and errors)."""

import csv
import json
import math

import numpy as np
import pytest

from server.cli import main
from server.commands import CommandError
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset
from server.telemetry import COLUMNS

REQUIRED = "t mode contact theta theta_ref ball_x ball_y d d_ref d_measured alpha tau normal_force"


def core(**extra) -> LabCore:
    return LabCore(Preset.from_dict({"name": "x", "modes": ["balance"], **extra}))


def test_commands_are_validated_and_refusals_name_the_field():
    lab = core()
    run_virtual(lab, 0.1)
    assert lab.apply({"type": "reference", "d": 0.02}) == {"ok": True, "d": 0.02}
    assert lab.supervisor.d_ref == 0.02
    for cmd, field, text in [
        ({"type": "reference", "d": 0.5}, "d", "within [-0.07, 0.07] m"),
        ({"type": "reference", "d": "far"}, "d", "number"),
        ({"type": "gains", "values": {"kp": -1}}, "gains.kp", "within [0, 0.05]"),
        ({"type": "mode", "mode": "throw"}, "mode", "balance, hold, stop"),
        ({"type": "sensor", "latency": 5}, "latency", "within [0, 0.3] s"),
        ({"type": "sim_push", "velocity": float("inf")}, "velocity", "within [-0.5, 0.5]"),
        ({"type": "warp"}, "type", "unknown command 'warp'"),
    ]:
        with pytest.raises(CommandError) as err:
            lab.apply(cmd)
        assert err.value.field == field, cmd
        assert text in str(err.value), cmd
    assert lab.supervisor.d_ref == 0.02  # nothing invalid reached the loop


def test_stop_then_rearm_through_hold():
    lab = core()
    run_virtual(lab, 0.05)
    lab.apply({"type": "stop", "reason": "button"})
    sample = lab.tick(0.05)
    assert sample["mode"] == "stop" and sample["tau"] == 0.0
    with pytest.raises(CommandError, match="hold"):
        lab.apply({"type": "mode", "mode": "balance"})
    lab.apply({"type": "mode", "mode": "hold"})
    lab.apply({"type": "mode", "mode": "balance"})
    kinds = [(e["kind"], e.get("mode")) for e in lab.drain_events()]
    assert ("mode", "stop") in kinds and kinds[-1] == ("mode", "balance")


def test_ball_falling_off_trips_stop_with_reason():
    lab = core(initial_mode="hold", reference={"ball": 0.08})
    lab.apply({"type": "mode", "mode": "stop"})  # motor off: the beam tips, the ball rolls off
    run_virtual(lab, 2.0)
    assert lab.safety == {"ok": False, "reason": "the ball fell off the beam"}
    assert any(e["kind"] == "safety" for e in lab.drain_events())


def test_sim_reset_and_sensor_change():
    lab = core()
    run_virtual(lab, 0.05)
    lab.apply({"type": "sim_reset", "d": -0.03})
    assert lab.rig.truth().d == pytest.approx(-0.03)
    out = lab.apply({"type": "sensor", "latency": 0.09, "frame_period": 0.02})
    assert out["latency"] == 0.09 and lab.rig.settings.frame_period == 0.02


def test_run_writes_csv_summary_and_plot(tmp_path, capsys):
    code = main(
        [
            "run",
            "--preset",
            "thesis-pid",
            "--duration",
            "1.0",
            "--out",
            str(tmp_path),
            "--seed",
            "3",
            "--quiet",
            "--set",
            "kp=0.004",
            "--set",
            "sensor.latency=0.02",
        ]
    )
    assert code in (0, 1)  # criteria decide; a 1 s run cannot settle the program
    with (tmp_path / "run.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 200
    assert set(REQUIRED.split()) <= set(rows[0]) and list(rows[0]) == list(COLUMNS)
    assert float(rows[-1]["t"]) == pytest.approx(0.995)
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "settling_time",
        "overshoot",
        "steady_state_error",
        "rms_error",
        "peak_torque",
        "ball_lost",
        "throw_caught",
        "revolve_completed",
        "events",
        "criteria",
    ):
        assert key in summary
    assert summary["params"]["m2"] == 0.0327
    assert (tmp_path / "plot.png").stat().st_size > 10_000
    assert "preset thesis-pid" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["--preset", "nope"], "valid: "),
        (["--preset", "thesis-pid", "--set", "kq=1"], "valid: angle_kd"),
        (["--preset", "thesis-pid", "--set", "kp=nan"], "finite"),
        (["--preset", "thesis-pid", "--set", "kp=inf"], "finite"),
        (["--preset", "thesis-pid", "--set", "params.m9=1"], "unknown key"),
        (["--preset", "thesis-pid", "--duration", "-1"], "duration"),
    ],
)
def test_run_rejects_bad_input_with_the_valid_names(args, text, capsys):
    assert main(["run", "--quiet", *args]) == 2
    assert text in capsys.readouterr().err


def test_deterministic_for_a_seed():
    def trace(seed):
        lab = LabCore(Preset.from_dict({"name": "x"}), seed=seed)
        rows = []
        run_virtual(lab, 0.5, rows.append)
        return np.array([r["d_measured"] for r in rows])

    a, b, c = trace(1), trace(1), trace(2)
    assert np.array_equal(a, b, equal_nan=True)
    assert not np.array_equal(a, c, equal_nan=True)


def test_unplannable_throw_is_refused_and_the_mode_stays():
    lab = core(modes=["balance", "throw"], reference={"d": -0.05, "ball": -0.05})
    run_virtual(lab, 0.05)
    with pytest.raises(CommandError) as err:
        lab.apply({"type": "mode", "mode": "throw", "release": -0.05, "target": -0.06})
    assert "target" in str(err.value)
    assert lab.supervisor.mode.value == "balance"


def test_a_user_command_stops_the_program():
    lab = LabCore(Preset.from_dict({"name": "x", "program": {"steps": [0.0, 0.03]}}))
    run_virtual(lab, 0.1)
    lab.apply({"type": "reference", "d": -0.02})
    run_virtual(lab, 7.0)  # past the program's 6 s step
    assert lab.supervisor.d_ref == -0.02
    assert any(e["kind"] == "program" for e in lab.drain_events())


def test_hold_levels_the_beam_at_the_nearest_level_angle():
    from server.control.balance import Hold
    from server.control.behaviour import Estimate

    hold = Hold()
    hold.start(Estimate(0.0, theta=23.2, theta_dot=0.0))  # 3.7 turns after a free spin
    assert hold.update(Estimate(0.0, 23.2, 0.0), 0.005).theta_ref == pytest.approx(7 * math.pi)


def test_set_password_stores_a_hash_never_the_password(tmp_path, monkeypatch, capsys):
    import io

    from server.api.auth import load_password_hash, verify_password

    monkeypatch.delenv("FLYINGBALL_TEACHER_PASSWORD", raising=False)
    monkeypatch.setattr("sys.stdin", io.StringIO("a long teacher secret\n"))
    assert main(["set-password", "--data-dir", str(tmp_path), "--stdin"]) == 0
    stored = (tmp_path / "teacher.scrypt").read_text()
    assert "a long teacher secret" not in stored
    assert verify_password("a long teacher secret", load_password_hash(tmp_path))
    assert not verify_password("wrong", load_password_hash(tmp_path))
    monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
    assert main(["set-password", "--data-dir", str(tmp_path), "--stdin"]) == 2
    assert "at least" in capsys.readouterr().err


def test_a_prepared_throw_is_not_planned_again_in_the_loop(monkeypatch):
    from server.commands import prepare
    from server.control.throw import ThrowPlanner
    from sim import Params

    lab = core(modes=["balance", "throw"], reference={"d": -0.05, "ball": -0.05})
    run_virtual(lab, 0.5)
    cmd = prepare({"type": "mode", "mode": "throw", "release": -0.05, "target": 0.05}, lab.params)
    assert cmd["plan"].target_d == 0.05
    with pytest.raises(CommandError) as err:  # bad points are refused before the loop
        prepare({"type": "mode", "mode": "throw", "release": -0.05, "target": -0.06}, Params())
    assert err.value.field == "release"

    def no_planning(*_):
        raise AssertionError("the loop must not plan")

    monkeypatch.setattr(ThrowPlanner, "plan", no_planning)
    assert lab.apply(cmd)["mode"] == "throw"


def test_a_run_cut_short_by_a_safety_trip_fails_its_balance_criteria():
    from server.headless import find_preset, run_preset

    preset = find_preset("thesis-pid")
    data = preset.to_dict()
    # 9 frames in 10 lost: within the first second the ball goes unseen for 0.2 s (seven
    # lost in a row) and the supervisor levels the beam (a long latency alone no longer does)
    data["sensor"]["drop_rate"] = 0.9
    s = run_preset(Preset.from_dict(data), duration=1.0)
    rows = {c["name"]: c for c in s["criteria"]}
    assert not rows["settling_time"]["pass"]
    assert "ball not found" in rows["settling_time"]["note"]
    assert rows["ball_lost"]["pass"]


def test_a_refused_mode_names_the_field_once():
    lab = core()
    with pytest.raises(CommandError) as err:
        lab.apply({"type": "mode", "mode": "throw"})
    assert str(err.value).startswith("mode: ") and "mode: mode" not in str(err.value)


def test_switching_exercise_while_the_last_one_swings_starts_the_new_one_cleanly():
    """Issue 14: activating ex08 while ex04 (which loses the ball by design) still moved the
    beam stopped at 'beam angle 75 deg beyond the limit' and the program's throw was refused
    from stop: the new controller balanced on frames exposed before the reset."""
    from server.headless import find_preset

    lab = LabCore(find_preset("ex04-ball-pid"), rig="sim")
    run_virtual(lab, 6.0)
    lab.drain_events()
    lab.apply({"type": "preset", "preset": find_preset("ex08-the-throw").to_dict()})
    run_virtual(lab, 10.0)
    events = lab.drain_events()
    assert lab.safety["ok"], lab.safety
    assert any(e.get("finished") == "throw" for e in events), [e["message"] for e in events]


def test_a_mode_entered_between_ticks_shows_no_phase_of_the_mode_before():
    """The command's reply carries the status: right after a throw was entered (before its
    first tick) the observers' badge said 'throw / balancing', the balance's phase."""
    lab = core(modes=["balance", "throw"], reference={"d": -0.05, "ball": -0.05})
    run_virtual(lab, 0.5)
    assert lab.status()["phase"] == "balancing"
    lab.apply({"type": "mode", "mode": "throw", "release": -0.05, "target": 0.05})
    assert lab.status()["mode"] == "throw" and lab.status()["phase"] == ""
    run_virtual(lab, 0.01)
    assert lab.status()["phase"] == "approach"
