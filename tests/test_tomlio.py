"""The TOML writer and the rig config tables: round trips, escaping, bad values, updates
that keep what a teacher wrote."""

import datetime as dt
import math
import os
import stat
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from server import tomlio
from server.rig.calibration import (
    calibrate,
    load_calibration,
    marker_world_points,
    save_calibration,
)
from server.rig.identify import IdentificationResult, ModelCheck
from server.rig.motor import MotorConfig
from server.tomlio import dumps, read_table, update_table
from sim.camera import CameraModel

#: Every value type our files use, at every place the presets and the rig config put them.
DOCUMENT = {
    "name": "rig-1",
    "count": -3,
    "big": 2**63 - 1,
    "small": -(2**63),
    "ratio": -2.5e-7,
    "huge": 1.5e300,
    "zero": -0.0,
    "on": True,
    "off": False,
    "when": dt.datetime(2026, 5, 1, 10, 0, 0, tzinfo=dt.UTC),
    "local": dt.datetime(2026, 5, 1, 10, 0, 0, 123456),
    "day": dt.date(2026, 1, 2),
    "clock": dt.time(7, 8, 9),
    "modes": ["hold", "balance", "stop"],
    "empty_list": [],
    "mixed": [1, "two", 3.5, [4, 5], {"six": 6}],
    "quoted key": 1,
    "x.y": {"k": "v"},
    "camera": {
        "date": "2026-05-01T10:00:00+00:00",
        "H": [[-1480.0, 25.0, 242.0], [12.0, 1510.0, 236.0], [0.15, -0.1, 1.0]],
        "points": [[0.03, 0.0, 197.6, 236.4], [0.06, 0.0, 153.2, 236.8]],
    },
    "gains": {  # tables holding only tables: no [gains] header needed
        "kp": {"value": 2.0, "min": 0.0, "max": 10.0, "unit": "N m/rad", "locked": False},
        "use_ff": {"value": True, "help": 'say "hi"'},
    },
    "empty_table": {},
    "program": {"events": [{"t": 0.0, "d": 0.02}, {"t": 6.0, "mode": "throw", "target": 0.5}]},
    "runs": [
        {"n": 1, "limits": {"v": 3.0}, "steps": [{"k": 1}, {"k": 2}]},
        {"n": 2, "inline": [{"a": 1}, 2]},
        {},
    ],
}


def test_every_value_type_round_trips_exactly():
    text = dumps(DOCUMENT)
    assert tomllib.loads(text) == DOCUMENT
    assert math.copysign(1.0, tomllib.loads(text)["zero"]) == -1.0  # the sign of -0.0 survives


def test_layout_as_the_presets_and_rig_config_use_it():
    lines = dumps(DOCUMENT).splitlines()
    assert "H = [[-1480.0, 25.0, 242.0], [12.0, 1510.0, 236.0], [0.15, -0.1, 1.0]]" in lines
    assert lines.count("[[program.events]]") == 2
    assert lines.count("[[runs]]") == 3 and lines.count("[[runs.steps]]") == 2
    assert "[runs.limits]" in lines  # a sub-table of an array element, under its full name
    assert "[gains]" not in lines and "[gains.kp]" in lines
    assert "[empty_table]" in lines and '["x.y"]' in lines
    assert 'mixed = [1, "two", 3.5, [4, 5], {six = 6}]' in lines  # inline where needed
    assert lines[0] == 'name = "rig-1"'  # root keys come before every header


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_finite_floats_read_back_bit_for_bit(x):
    assert tomllib.loads(dumps({"x": x}))["x"] == x


@pytest.mark.parametrize(
    ("text", "written"),
    [
        ('say "hi"', r'"say \"hi\""'),
        ("C:\\rig\\new", r'"C:\\rig\\new"'),
        ("two\nlines\r\n", r'"two\nlines\r\n"'),
        ("tab\tbell\x07del\x7fnul\x00", r'"tab\tbell\u0007del\u007fnul\u0000"'),
        ("ü 😀 °", '"ü 😀 °"'),
        ('"""', r'"\"\"\""'),
    ],
)
def test_strings_are_escaped(text, written):
    out = dumps({"s": text, text: 1})
    assert out.splitlines()[0] == f"s = {written}"  # one line: newlines are escaped
    assert tomllib.loads(out) == {"s": text, text: 1}  # in values and in keys


@given(st.text(), st.text())
def test_any_text_round_trips_as_value_and_key(value, key):
    data = {"v": value, "t": {key: value}}
    assert tomllib.loads(dumps(data)) == data


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"ratio": math.nan}, r"^ratio: must be a finite number, got nan$"),
        ({"camera": {"H": [[1.0, 0.0], [0.0, math.inf]]}}, r"^camera\.H\[1\]\[1\]: .*got inf$"),
        ({"program": {"events": [{"t": 0.0}, {"t": -math.inf}]}}, r"^program\.events\[1\]\.t:"),
        ({"mixed": [1, {"a": math.nan}]}, r"^mixed\[1\]\.a: must be a finite number"),
        ({"identification": {"I1": None}}, r"^identification\.I1: TOML cannot hold a NoneType"),
        ({"n": 2**63}, r"^n: TOML integers are 64-bit"),
        ({"s": "a\ud800"}, r"^s: lone surrogate"),
        ({"t": dt.time(1, 2, tzinfo=dt.UTC)}, r"^t: TOML times have no time zone"),
    ],
)
def test_values_toml_cannot_hold_raise_naming_the_key(data, message):
    with pytest.raises(ValueError, match=message):
        dumps(data)


RIG = """name = "rig-1"

[motor]
zero_offset = 0.125
direction = -1

[motor.limits]
v = 3.0

[camera]
date = 2026-05-01T10:00:00Z
H = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]

[[runs]]
n = 1
"""


def test_update_one_table_keeps_the_others(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(RIG)
    before = tomllib.loads(RIG)
    update_table(path, "identification", {"I1": 1.2345e-3, "b1": 6.7e-4, "source": "emulated"})
    after = tomllib.loads(path.read_text())
    assert after == {
        **before,
        "identification": {"I1": 1.2345e-3, "b1": 6.7e-4, "source": "emulated"},
    }
    update_table(path, "motor", {"zero_offset": -0.5, "direction": 1})  # replaces the whole table
    assert read_table(path, "motor") == {"zero_offset": -0.5, "direction": 1}
    assert read_table(path, "camera") == before["camera"]
    assert tomllib.loads(path.read_text())["runs"] == [{"n": 1}]
    assert sorted(os.listdir(tmp_path)) == ["rig.toml"]  # no temporary file left behind


def test_update_creates_the_file_and_keeps_its_mode(tmp_path):
    path = tmp_path / "new.toml"
    update_table(path, "motor", {"controller_id": 1})
    assert tomllib.loads(path.read_text()) == {"motor": {"controller_id": 1}}
    path.chmod(0o640)
    update_table(path, "camera", {"exposure_us": 5000})
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert read_table(path, "motor") == {"controller_id": 1}


def test_failed_update_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "rig.toml"
    path.write_text(RIG)
    with pytest.raises(ValueError, match=r"^identification\.I1: must be a finite number"):
        update_table(path, "identification", {"I1": math.nan})

    def no_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(tomlio.os, "replace", no_replace)
    with pytest.raises(OSError, match="disk full"):
        update_table(path, "motor", {"direction": 1})
    assert path.read_text() == RIG
    assert sorted(os.listdir(tmp_path)) == ["rig.toml"]


def test_read_table_missing_broken_and_wrong_kind(tmp_path):
    path = tmp_path / "rig.toml"
    assert read_table(path, "motor") == {}  # no file yet
    path.write_text(RIG)
    assert read_table(path, "identification") == {}
    assert read_table(path, "motor") == {
        "zero_offset": 0.125,
        "direction": -1,
        "limits": {"v": 3.0},
    }
    with pytest.raises(ValueError, match=r"\[name\] must be a table, got str"):
        read_table(path, "name")
    path.write_text(RIG[: len(RIG) // 2])
    with pytest.raises(ValueError, match="not valid TOML"):
        read_table(path, "motor")
    with pytest.raises(ValueError, match="not valid TOML"):
        update_table(path, "camera", {"exposure_us": 5000})  # a broken file is not overwritten
    assert path.read_text() == RIG[: len(RIG) // 2]


#: A rig config as a teacher edits it: comments, aligned values, a spelling (0.010) of theirs.
EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "rig.example.toml"


def test_the_calibration_saves_keep_a_teachers_comments_and_values(tmp_path):
    """Camera calibration, motor zero/direction and identification change their values only."""
    path = tmp_path / "rig.toml"
    before = EXAMPLE.read_text()
    path.write_text(before)
    u, v = CameraModel.default().world_to_pixel(*marker_world_points().T)
    calibration = calibrate(np.column_stack((u, v)), date="2026-05-01T10:00:00+00:00")
    save_calibration(path, calibration)
    MotorConfig.load(path).replace(zero_offset=0.25, direction=-1).save(path)
    t = np.array([0.0, 1.0])
    IdentificationResult(9.1e-4, 4.2e-4, ModelCheck(0.01, 0.999, t, t, t, t)).save(path, "test")
    after = path.read_text()
    lines = after.splitlines()
    # every line nobody changed is still there, byte for byte and in its order
    kept = [line for line in before.splitlines() if not line.startswith(("direction", "zero_"))]
    rest = iter(lines)
    assert all(line in rest for line in kept), "a line of the teacher's file changed or moved"
    assert after.startswith(before[: before.index("direction = 1")])  # the header comments
    assert "r2 = 0.010               # m, ball radius" in lines  # their spelling of 0.01
    # the changed values are rewritten where they were, their comments after them
    comment = "# from the zero/direction calibration (docs/motor.md)"
    assert f"direction = -1            {comment}" in lines
    assert "zero_offset = 0.25        # rad" in lines
    data = tomllib.loads(after)
    assert load_calibration(path) == calibration
    assert data["motor"]["zero_offset"] == 0.25 and data["identification"]["I1"] == 9.1e-4
    MotorConfig.load(path).save(path)  # saving the same values again changes nothing
    assert path.read_text() == after
