"""Corrupt, truncated and hostile preset, rig-config and calibration files.

Each gets a clear error naming the field (``ValueError`` / ``PresetError``), never a crash
or a half-loaded value; a broken preset is reported and skipped, so the server still
starts, with the last good version of it where one exists (a teacher's broken copy of a
shipped preset falls back to the shipped one).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from server.api.app import Lab, ServerConfig
from server.api.preset_store import PresetStore
from server.presets import Preset, PresetError
from server.rig.calibration import Calibration, load_calibration
from server.rig.config import RigConfig
from tests.conftest import TEST_PRESET, _presets

ROOT = Path(__file__).resolve().parents[1]
RIG_EXAMPLE = (ROOT / "deploy" / "rig.example.toml").read_text()

#: (what, file text, the field the error must name)
HOSTILE_PRESETS = [
    ("binary garbage", b"\x00\xff\xfe\x89PNG\r\n\x1a\n".decode("latin-1"), "cannot read the file"),
    ("truncated", TEST_PRESET[: TEST_PRESET.index("balance without")], "not valid TOML"),
    ("empty", "", ""),  # valid: every key has a default, the name is the file name
    ("wrong type: modes", 'name = "x"\nmodes = "balance"\n', "modes"),
    ("wrong type: gains", 'name = "x"\ngains = 3\n', "gains"),
    ("wrong type: gain value", 'name = "x"\n[gains.kp]\nvalue = "0.1"\n', "gains.kp"),
    ("NaN gain", 'name = "x"\n[gains.kp]\nvalue = nan\n', "gains.kp"),
    ("inf reference", 'name = "x"\n[reference]\nmax = inf\n', "reference.max"),
    ("huge number", 'name = "x"\n[reference]\nmax = 1e308\n', "reference.max"),
    ("huge integer", f'name = "x"\nduration = {10**40}\n', "duration"),
    ("bool as number", 'name = "x"\n[sensor]\nlatency = true\n', "sensor.latency"),
    ("negative latency", 'name = "x"\n[sensor]\nlatency = -0.1\n', "sensor.latency"),
    ("unknown key", 'name = "x"\nexec = "rm -rf /"\n', "exec"),
    ("path in name", 'name = "../../etc/passwd"\n', "name"),
    ("path in handout", 'name = "x"\nhandout = "../../etc/passwd.md"\n', "handout"),
    ("absolute handout", 'name = "x"\nhandout = "/etc/passwd.md"\n', "handout"),
    ("handout not markdown", 'name = "x"\nhandout = "secrets.txt"\n', "handout"),
    ("program wrong type", 'name = "x"\nprogram = "go"\n', "program"),
    ("huge file", 'name = "x"\n' + "# padding\n" * 300_000 + "[gains.kp]\nvalue = nan\n",
     "gains.kp"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("what", "text", "field"), HOSTILE_PRESETS, ids=[h[0] for h in HOSTILE_PRESETS]
)
def test_a_hostile_preset_file_is_refused_naming_the_field(tmp_path, what, text, field):
    path = tmp_path / "hostile.toml"
    path.write_text(text, encoding="latin-1")
    if what == "empty":  # an empty file is a valid preset of defaults named after the file
        preset = Preset.load(path)
        assert preset.name == "hostile" and preset.pipeline == "thesis"
        return
    with pytest.raises(PresetError) as exc:
        Preset.load(path)
    assert field in str(exc.value), str(exc.value)
    assert len(str(exc.value)) < 1000  # names the problem, does not echo the file


def test_broken_presets_are_reported_and_the_server_starts_with_the_last_good_one(tmp_path):
    shipped = _presets(tmp_path / "shipped")  # test-balance (good) and broken.toml
    data = tmp_path / "data"
    (data / "presets").mkdir(parents=True)
    # the teacher's copy of test-balance got corrupted (a half-written file, a bad value)
    (data / "presets" / "test-balance.toml").write_text(TEST_PRESET.replace("0.006", "nan"))
    for what, text, _ in HOSTILE_PRESETS[:4] + HOSTILE_PRESETS[-2:]:
        name = what.replace(" ", "-").replace(":", "")
        (data / "presets" / f"{name}.toml").write_text(text, encoding="latin-1")
    (data / "presets" / "ok-teacher.toml").write_text(
        TEST_PRESET.replace("test-balance", "ok-teacher")
    )
    lab = Lab(ServerConfig(data_dir=data, presets_dir=shipped, preset="test-balance"))
    assert lab.preset.name == "test-balance"
    assert lab.preset.gains["kp"].value == 0.006  # the shipped, last good version
    assert "ok-teacher" in lab.store.presets  # the teacher's good preset still loads
    errors = "\n".join(lab.store.errors)
    assert "data dir: test-balance.toml: gains.kp" in errors
    assert "broken.toml: pipeline" in errors
    assert "data dir: binary-garbage.toml: binary-garbage.toml: cannot read the file" in errors
    assert "data dir: truncated.toml: truncated.toml: not valid TOML" in errors
    assert "data dir: huge-file.toml: gains.kp" in errors


def test_the_server_refuses_to_start_on_an_unknown_preset_naming_the_choices(tmp_path):
    with pytest.raises(
        ValueError, match=r"preset: no preset named 'nope'; available: .*test-balance"
    ):
        Lab(ServerConfig(data_dir=tmp_path / "d", presets_dir=_presets(tmp_path / "p"),
                         preset="nope"))  # fmt: skip


def test_a_teacher_save_is_atomic_and_a_bad_one_keeps_the_old_file(tmp_path):
    store = PresetStore(tmp_path, _presets(tmp_path / "shipped"))
    good = store.get("test-balance").to_dict()
    store.save("test-balance", good)
    path = tmp_path / "presets" / "test-balance.toml"
    before = path.read_text()
    for bad in ({**good, "reference": {"min": -0.06, "max": math.nan}},
                {**good, "pipeline": "evil"}, {**good, "handout": "../x.md"}):  # fmt: skip
        with pytest.raises(PresetError):
            store.save("test-balance", bad)
    assert path.read_text() == before
    assert not list((tmp_path / "presets").glob("*.tmp"))
    assert store.get("test-balance").d_max == 0.06


# -- rig config ------------------------------------------------------------------------------
def _rig(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(text, encoding="latin-1")
    return path


HOSTILE_RIG = [
    ("truncated", RIG_EXAMPLE[: len(RIG_EXAMPLE) // 3] + "\n[motor", "not valid TOML"),
    ("binary", "\x00\x01\x02 = \xff", "not valid TOML"),
    ("unknown table", "[shell]\ncmd = 'x'\n", "unknown table"),
    ("table as value", "motor = 5\n", "motor: must be a table"),
    ("wrong type", "[motor]\ncontroller_id = 'one'\n", "motor.controller_id"),
    ("NaN", "[limits]\ntorque = nan\n", "limits.torque"),
    ("huge number", "[limits]\ntorque = 1e308\n", "limits.torque"),
    ("negative velocity", "[limits]\nvelocity = -5.0\n", "limits.velocity"),
    ("unknown key", "[motor]\nboost = true\n", "motor"),
    ("camera kind", "[camera_source]\nkind = '../../dev/mem'\n", "camera_source.kind"),
    ("camera fps inf", "[camera_source]\nkind = 'picamera2'\nfps = inf\n", "camera_source.fps"),
    ("transport kind", "[transport]\nkind = 'telnet'\n", "transport.kind"),
    ("detector NaN", "[detector]\nthreshold = nan\n", "detector.threshold"),
]


@pytest.mark.parametrize(("what", "text", "field"), HOSTILE_RIG, ids=[h[0] for h in HOSTILE_RIG])
def test_a_hostile_rig_config_is_refused_naming_the_field(tmp_path, what, text, field):
    with pytest.raises(ValueError) as exc:
        RigConfig.load(_rig(tmp_path, text))
    assert field in str(exc.value), str(exc.value)
    assert "rig.toml" in str(exc.value) or "must be a table" in str(exc.value)


def test_the_example_rig_config_loads():
    config = RigConfig.load(ROOT / "deploy" / "rig.example.toml")
    assert config.motor.torque_limit == 1.0 and config.calibration is None


# -- calibration -----------------------------------------------------------------------------
GOOD_H = [[2000.0, 0.0, 320.0], [0.0, -2000.0, 240.0], [0.0, 0.0, 1.0]]
GOOD_POINTS = [[0.03, 0.0, 380.0, 240.0], [0.06, 0.0, 440.0, 240.0],
               [0.0, 0.03, 320.0, 180.0], [-0.03, -0.03, 260.0, 300.0]]  # fmt: skip
GOOD = {"H": GOOD_H, "date": "2026-01-01T00:00:00+00:00", "rms_mm": 0.4, "max_mm": 0.9,
        "points": GOOD_POINTS}  # fmt: skip

HOSTILE_CALIBRATIONS = [
    ("H NaN", {"H": [[math.nan, 0, 0], [0, 1, 0], [0, 0, 1]]}, "camera.H"),
    ("H inf", {"H": [[math.inf, 0, 0], [0, 1, 0], [0, 0, 1]]}, "camera.H"),
    ("H 2x2", {"H": [[1, 0], [0, 1]]}, "camera.H"),
    ("H strings", {"H": [["a", "b", "c"]] * 3}, "camera.H"),
    ("H singular", {"H": [[0, 0, 0]] * 3}, "camera.H"),
    ("H huge", {"H": [[1e308, 1e308, 1e308]] * 3}, "camera.H"),
    ("date garbage", {"date": "yesterday"}, "camera.date"),
    ("date number", {"date": 5}, "camera.date"),
    ("rms NaN", {"rms_mm": math.nan}, "camera.rms_mm"),
    ("max huge", {"max_mm": 1e300}, "camera.max_mm"),
    ("rms bool", {"rms_mm": True}, "camera.rms_mm"),
    ("points few", {"points": GOOD_POINTS[:2]}, "camera.points"),
    ("points NaN", {"points": [[math.nan, 0, 0, 0]] * 4}, "camera.points"),
    ("points ragged", {"points": [[1, 2]] * 4}, "camera.points"),
    ("points string", {"points": "everywhere"}, "camera.points"),
]


def test_a_good_calibration_loads():
    assert Calibration.from_table(GOOD).H[0][0] == 2000.0


@pytest.mark.parametrize(
    ("what", "change", "field"), HOSTILE_CALIBRATIONS, ids=[h[0] for h in HOSTILE_CALIBRATIONS]
)
def test_a_hostile_calibration_is_refused_naming_the_field(what, change, field):
    with pytest.raises(ValueError) as exc:
        Calibration.from_table({**GOOD, **change})
    assert str(exc.value).startswith(field), str(exc.value)


@pytest.mark.parametrize("missing", sorted(GOOD))
def test_a_calibration_missing_a_field_names_it(missing):
    with pytest.raises(ValueError, match=rf"camera\.{missing}: missing"):
        Calibration.from_table({k: v for k, v in GOOD.items() if k != missing})


def test_a_rig_config_with_a_broken_camera_table_names_it(tmp_path):
    text = RIG_EXAMPLE + '\n[camera]\ndate = "2026-01-01T00:00:00+00:00"\nrms_mm = nan\n'
    path = _rig(tmp_path, text)
    with pytest.raises(ValueError, match=r"camera\.H: missing"):
        RigConfig.load(path)
    with pytest.raises(ValueError, match=r"camera\.H: missing"):
        load_calibration(path)
    assert tomllib.loads(path.read_text())["camera"]["date"]  # the file was not touched
