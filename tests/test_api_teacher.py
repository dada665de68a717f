"""Teacher API against a real server: preset export/import and a recording's criteria."""

from __future__ import annotations

import csv
import io
import math
import time
import tomllib

from server.presets import Preset
from server.telemetry import COLUMNS
from tests.conftest import TEACHER_PASSWORD

CRITERIA_TOML = """
[criteria]
peak_torque = 0.0
ball_lost = false
rms_error = 0.05
"""


def _teacher(http) -> dict:
    token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
    return {"Authorization": f"Bearer {token}"}


def _toml(headers: dict) -> dict:
    return {**headers, "content-type": "application/toml"}


def test_export_gives_the_preset_as_a_toml_file(lab_server):
    with lab_server.client() as http:
        r = http.get("/api/presets/test-balance.toml")
        shown = http.get("/api/presets/test-balance").json()
        missing = http.get("/api/presets/no-such.toml")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("application/toml")
    assert 'filename="test-balance.toml"' in r.headers["content-disposition"]
    exported = Preset.from_dict(tomllib.loads(r.text))
    assert exported.to_dict() == shown
    assert exported.d_max == 0.06 and exported.gains["ki"].locked is True
    assert missing.status_code == 404


def test_import_validates_and_stores_the_file(lab_server):
    with lab_server.client() as http:
        teacher = _teacher(http)
        text = http.get("/api/presets/test-balance.toml").text
        text = text.replace('name = "test-balance"', 'name = "imported"') + CRITERIA_TOML
        assert http.post("/api/presets/import", content=text).status_code == 401
        driver = {"Authorization": f"Bearer {http.post('/api/driver').json()['token']}"}
        r = http.post("/api/presets/import", content=text, headers=_toml(driver))
        assert r.status_code == 403
        http.delete("/api/driver", headers=driver)

        r = http.post("/api/presets/import", content=text, headers=_toml(teacher))
        assert r.status_code == 200, r.text
        assert r.json()["preset"]["criteria"] == {
            "peak_torque": 0.0,
            "ball_lost": False,
            "rms_error": 0.05,
        }
        listed = http.get("/api/presets").json()
        assert "imported" in listed["presets"]
        assert listed["criteria_kinds"]["settling_time"] == {"unit": "s", "compare": "max"}
        stored = Preset.load(lab_server.data_dir / "presets" / "imported.toml")
        assert stored.criteria["rms_error"] == 0.05 and stored.d_max == 0.06

        r = http.post("/api/presets/import?name=renamed", content=text, headers=_toml(teacher))
        assert r.status_code == 200 and r.json()["preset"]["name"] == "renamed"

        bad = {
            "name = [": "toml",  # not TOML at all
            text.replace("max = 0.06", "max = 0.2", 1): "reference.max",
            text.replace("[criteria]", "[criteria]\nwobble = 1.0"): "criteria.wobble",
            text.replace('name = "imported"', ""): "name",
            text.replace('name = "imported"', 'name = "../evil"'): "name",
        }
        for body, field in bad.items():
            r = http.post("/api/presets/import", content=body, headers=_toml(teacher))
            assert r.status_code == 422, (field, r.text)
            assert r.json()["field"] == field
        r = http.post(
            "/api/presets/import",
            content=text.replace("max = 0.06", "max = 0.2", 1),
            headers=_toml(teacher),
        )
        assert "[0, 0.08]" in r.json()["message"]  # the allowed range is named
        r = http.post("/api/presets/import", content=b"x" * 70000, headers=_toml(teacher))
        assert r.status_code == 413 and r.json()["max_bytes"] == 64 * 1024  # a file is kBs
    assert not (lab_server.data_dir / "presets" / "evil.toml").exists()


def test_a_recording_stores_and_lists_its_criteria_results(lab_server):
    with lab_server.client() as http:
        teacher = _teacher(http)
        preset = http.get("/api/presets/test-balance").json()
        preset.update(name="graded", criteria={"peak_torque": 0.0, "ball_lost": False,
                                               "rms_error": 0.05})  # fmt: skip
        assert http.put("/api/presets/graded", json=preset, headers=teacher).status_code == 200
        r = http.post("/api/presets/graded/activate", headers=teacher)
        assert r.status_code == 200
        rec_id = http.post("/api/recordings", json={"name": "graded"}, headers=teacher).json()["id"]
        r = http.put("/api/reference", json={"d": 0.03}, headers=teacher)  # a step to follow
        assert r.status_code == 200
        end = time.monotonic() + 20
        while time.monotonic() < end:  # until at least 1 s of samples is recorded
            listed = {r["id"]: r for r in http.get("/api/recordings").json()}
            if (listed[rec_id]["samples"] or 0) >= 200:
                break
            time.sleep(0.2)
        assert http.post("/api/recordings/stop", headers=teacher).json()["id"] == rec_id
        listed = {r["id"]: r for r in http.get("/api/recordings").json()}
        meta = http.get(f"/api/recordings/{rec_id}.json").json()
        text = http.get(f"/api/recordings/{rec_id}.csv").text
        http.post("/api/presets/test-balance/activate", headers=teacher)

    entry = listed[rec_id]
    results = {c["name"]: c for c in entry["criteria"]}
    assert set(results) == {"peak_torque", "ball_lost", "rms_error"}
    assert results["peak_torque"]["pass"] is False  # the step needs torque
    assert results["peak_torque"]["value"] > 0.0 and results["peak_torque"]["unit"] == "N m"
    assert results["ball_lost"] == {
        "name": "ball_lost", "limit": False, "value": False, "unit": "bool", "pass": True
    }  # fmt: skip
    assert entry["passed"] is False

    rows = list(csv.DictReader(io.StringIO(text)))
    assert list(rows[0]) == list(COLUMNS)  # the CSV keeps exactly the run.csv columns
    summary = meta["summary"]
    assert summary["criteria"] == entry["criteria"]
    assert meta["samples"] == len(rows) >= 200
    assert math.isclose(summary["duration"], len(rows) * 0.005, rel_tol=0.02)
    balancing = [r for r in rows if r["mode"] == "balance" and r["d"] != ""]
    rms = math.sqrt(
        sum((float(r["d"]) - float(r["d_ref"])) ** 2 for r in balancing) / len(balancing)
    )
    assert math.isclose(summary["rms_error"], rms, rel_tol=1e-3, abs_tol=1e-6)
    peak = max(abs(float(r["tau"])) for r in rows)
    assert math.isclose(results["peak_torque"]["value"], peak, rel_tol=1e-4)
    assert results["rms_error"]["pass"] is (rms <= 0.05)


def _wait_stopped(http, rec_id: str) -> dict:
    end = time.monotonic() + 20
    listed = {}
    while time.monotonic() < end:
        listed = {r["id"]: r for r in http.get("/api/recordings").json()}
        if not listed[rec_id]["active"]:
            break
        time.sleep(0.2)
    return listed[rec_id]


def test_the_exercise_program_is_recorded_and_graded(lab_server):
    with lab_server.client() as http:
        teacher = _teacher(http)
        earlier = {r["id"] for r in http.get("/api/recordings").json()}  # other tests'

        def listed() -> list[str]:
            return [r["id"] for r in http.get("/api/recordings").json() if r["id"] not in earlier]

        preset = http.get("/api/presets/test-balance").json()
        preset.update(
            name="programmed",
            program={"steps": [0.0, 0.02], "step_duration": 1.0},  # 2 s: 1 s at 0, 1 s at 20 mm
            criteria={"ball_lost": False, "rms_error": 0.05},
        )
        assert http.put("/api/presets/programmed", json=preset, headers=teacher).status_code == 200
        assert http.post("/api/presets/programmed/activate", headers=teacher).status_code == 200
        rec_id = http.get("/api/state").json()["recording"]
        assert rec_id and rec_id.endswith("-program")
        entry = _wait_stopped(http, rec_id)
        summary = http.get(f"/api/recordings/{rec_id}.json").json()["summary"]

        assert http.post("/api/presets/programmed/activate", headers=teacher).status_code == 200
        second = http.get("/api/state").json()["recording"]
        assert second and second != rec_id
        http.put("/api/reference", json={"d": 0.01}, headers=teacher)  # a person takes over
        for _ in range(100):  # a run cut short is not kept: no half-run grade in the list
            if second not in listed():
                break
            time.sleep(0.1)
        assert listed() == [rec_id]
        assert http.get(f"/api/recordings/{second}.csv").status_code == 404
        assert http.post("/api/presets/programmed/activate", headers=teacher).status_code == 200
        third = http.get("/api/state").json()["recording"]
        http.post("/api/presets/test-balance/activate", headers=teacher)  # the teacher moves on
        assert http.get("/api/state").json()["recording"] is None
        assert listed() == [rec_id]
        events = [e["message"] for e in http.get("/api/events").json()]

    assert entry["preset_name"] == "programmed" and entry["passed"] is not None
    assert [c["name"] for c in entry["criteria"]] == ["ball_lost", "rms_error"]
    # ends with the first batch past the program's 2 s (batches are about 33 ms apart)
    assert 1.9 <= summary["duration"] <= 2.2
    assert [round(s["reference"], 3) for s in summary["steps"]][-1] == 0.02
    assert (
        f"the program's recording {second} was not kept: the program was stopped by a command"
        in events
    )
    assert f"the program's recording {third} was not kept: the exercise changed" in events
    assert f"recording {rec_id} stopped: the program finished" in events


def test_every_page_s_state_says_how_far_an_activation_s_planning_is(lab_server, monkeypatch):
    """A revolve's turns may take half a minute to plan for a new model: meanwhile the
    state's ``planning`` says how far it is (the pages show it), and null once done."""
    import threading

    import server.commands
    from server.plans import family_for

    release = threading.Event()

    def slow(params, progress=None):  # the planner as it reports, held at its first turn
        progress(1, 7, "revolve: planning the turn for 0.5 b2")
        assert release.wait(30)
        return family_for(params)

    monkeypatch.setattr(server.commands, "family_for", slow)
    with lab_server.client() as http:
        teacher = _teacher(http)
        preset = http.get("/api/presets/test-balance").json()
        preset.update(name="turning", modes=[*preset["modes"], "revolve"])
        assert http.put("/api/presets/turning", json=preset, headers=teacher).status_code == 200
        before = http.get("/api/state").json()["planning"]
        answer: list = []
        thread = threading.Thread(target=lambda: answer.append(
            http.post("/api/presets/turning/activate", headers=teacher, timeout=60)))  # fmt: skip
        thread.start()
        try:
            for _ in range(100):
                planning = http.get("/api/state").json()["planning"]
                if planning and planning["total"]:
                    break
                time.sleep(0.05)
        finally:
            release.set()
            thread.join(60)
        after = http.get("/api/state").json()
        http.post("/api/presets/test-balance/activate", headers=teacher)
    assert before is None
    assert planning == {"done": 1, "total": 7, "message": "revolve: planning the turn for 0.5 b2"}
    assert answer[0].status_code == 200, answer[0].text
    assert after["planning"] is None and after["preset"] == "turning"
