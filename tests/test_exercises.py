"""Every shipped preset's reference solution passes its own criteria (issue 6).

The solutions live in ``lab_exercises/solutions.toml``; ``flyingball run --solution``
applies them. A tuning exercise must also *need* its tuning: its start values fail.
Each run is the preset's own program on the simulated rig, seed 0; the step programs
longer than 24 s are cut to their first steps (up and down, the largest included) to
keep the file short; lab_exercises/README.md has seeds 0-4 of the full programs.
"""

from __future__ import annotations

import re
import tomllib

import pytest

from server.cli import main
from server.headless import apply_values, find_preset, load_solution, run_preset, solutions_path
from server.presets import PresetError, load_presets, shipped_presets_dir
from sim import Params

SHIPPED = sorted(load_presets(shipped_presets_dir())[0])

#: The exercises whose start values need tuning, and a criterion those values fail.
TUNING = {
    "ex03-motor-cascade": "settling_time",  # angle_kp = 8: too slow for the ball loop
    "ex04-ball-pid": "ball_lost",  # the printed gains (7.1) with a 24 1/s angle loop
    "ex06-state-feedback": "overshoot",  # Bryson's first guess of the weights
    "ex07-delay-and-the-rounded-end": "settling_time",  # (7.1) with 60 ms latency wobbles
}


#: Test durations, s: whole constant-reference segments of the long step programs.
DURATION = {
    "ex03-motor-cascade": 24.0,  # 0, +30, 0 mm of 0, +30, 0, -30, 0 (8 s each)
    "ex04-ball-pid": 24.0,  # 0, 40, -20, 50 mm of 0, 40, -20, 50, 0, -50, 0 (6 s each)
    "ex05-sensing": 24.0,
    "ex06-state-feedback": 24.0,
    "lqr": 18.0,  # 0, +50, 0 mm of 0, +50, 0, -50, 0 (6 s each)
    "thesis-pid": 18.0,
}


def _failed(summary: dict) -> dict[str, tuple]:
    return {c["name"]: (c["value"], c["limit"]) for c in summary["criteria"] if not c["pass"]}


def test_every_shipped_preset_has_a_reference_solution() -> None:
    tables = tomllib.loads(solutions_path().read_text())
    assert set(SHIPPED) <= set(tables)
    assert all(tables[name] for name in TUNING)


@pytest.mark.parametrize("name", SHIPPED)
def test_reference_solution_changes_only_what_the_student_may(name: str) -> None:
    """A gain in a solution is one the student can set on the page, within its range;
    ``sensor.`` and ``params.`` keys describe the rig, not the student's work."""
    preset = find_preset(name)
    for key, value in load_solution(name).items():
        if key.startswith(("sensor.", "params.")):
            continue
        gain = preset.gains[key]
        assert not gain.locked, key
        assert gain.min <= value <= gain.max, key


#: Presets whose manoeuvre does not yet reach its criteria (issue 3 stays open for them).
NOT_YET: dict[str, str] = {}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.xfail(reason=NOT_YET[n], strict=False))
        if n in NOT_YET
        else n
        for n in SHIPPED
    ],
)
def test_reference_solution_passes_its_criteria(name: str) -> None:
    preset, params = apply_values(find_preset(name), Params.thesis(), load_solution(name))
    assert preset.criteria
    summary = run_preset(preset, DURATION.get(name), seed=0, params=params)
    assert _failed(summary) == {}
    if preset.criteria.get("ball_lost") is False:  # and the supervisor never stepped in
        assert [e["message"] for e in summary["events"] if e["kind"] == "safety"] == []


@pytest.mark.parametrize("name", sorted(TUNING))
def test_start_values_of_a_tuning_exercise_fail(name: str) -> None:
    summary = run_preset(find_preset(name), DURATION.get(name), seed=0)
    assert TUNING[name] in _failed(summary)


def test_load_solution_flattens_tables_and_names_the_known_presets(tmp_path) -> None:
    path = tmp_path / "solutions.toml"
    path.write_text("[a]\nkp = 0.006\nsensor.latency = 0.06\n\n[b]\n")
    assert load_solution("a", path) == {"kp": 0.006, "sensor.latency": 0.06}
    assert load_solution("b", path) == {}
    with pytest.raises(PresetError, match=r"^--solution: no reference solution for 'c'.*: a, b$"):
        load_solution("c", path)


def test_cli_solution_flag_turns_a_failing_run_into_a_passing_one(capsys) -> None:
    # ex07's first two steps, 0 and +30 mm with 60 ms latency: the printed gains wobble
    argv = ["run", "--preset", "ex07-delay-and-the-rounded-end", "--duration", "16", "--quiet"]
    assert main(argv) == 1
    assert main([*argv, "--solution"]) == 0
    assert main([*argv, "--solution", "--set", "ki=0.0021"]) == 1  # --set wins
    assert "[PASS] settling_time" in capsys.readouterr().out


HANDOUTS = sorted(n for n in SHIPPED if find_preset(n).handout)
ROW = re.compile(r"^\| `(\w+)` \| (?:`(true|false)`|[≤≥] ([0-9.e+-]+)[^|]*) \|", re.MULTILINE)


@pytest.mark.parametrize("name", HANDOUTS)
def test_handout_criteria_table_matches_the_preset(name: str) -> None:
    preset = find_preset(name)
    text = (shipped_presets_dir() / preset.handout).read_text()
    table = text.split("## Success criteria", 1)[1].split("\n\n", 2)[1]
    rows = {
        key: (flag == "true") if flag else float(number) for key, flag, number in ROW.findall(table)
    }
    assert rows == preset.criteria
