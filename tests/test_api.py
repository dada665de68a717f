"""The REST API against a real server running the sim: roles, validation, control, files."""

from __future__ import annotations

import csv
import io
import itertools
import math
import time

from server.telemetry import COLUMNS
from tests.conftest import TEACHER_PASSWORD


def _drive(http) -> dict:
    token = http.post("/api/driver").json()["token"]
    return {"Authorization": f"Bearer {token}"}


def test_health_and_state_report_the_running_sim(lab_server):
    with lab_server.client() as http:
        health = http.get("/healthz").json()
        state = http.get("/api/state").json()
    assert health["ok"] is True
    assert state["preset"] == "test-balance"
    assert state["rig"] == "sim"
    assert state["mode"] == "balance"
    assert state["driver"] is None
    assert set(COLUMNS) <= set(state["sample"])
    assert state["limits"]["d_min"] == -0.06 and state["limits"]["d_max"] == 0.06
    assert any("broken.toml" in e for e in state["preset_errors"])  # reported, skipped


def test_roles_lease_and_validation(lab_server):
    with lab_server.client() as http:
        assert http.put("/api/reference", json={"d": 0.01}).status_code == 401
        bad = {"Authorization": "Bearer not-a-token"}
        r = http.put("/api/reference", json={"d": 0.01}, headers=bad)
        assert r.status_code == 403 and "observing" in r.json()["detail"]
        auth = _drive(http)
        assert http.post("/api/driver").status_code == 409  # one driver at a time
        r = http.put("/api/reference", json={"d": 0.2}, headers=auth)
        assert r.status_code == 422
        assert r.json()["field"] == "d" and "[-0.06, 0.06]" in r.json()["message"]
        r = http.put("/api/gains", json={"kp": 0.5}, headers=auth)
        assert r.status_code == 422 and r.json()["field"] == "gains.kp"
        assert "0.01" in r.json()["message"]
        r = http.put("/api/gains", json={"ki": 0.001}, headers=auth)
        assert r.status_code == 422 and "locked" in r.json()["message"]
        r = http.put("/api/gains", json={"nope": 1.0}, headers=auth)
        assert r.status_code == 422 and r.json()["field"] == "gains.nope"
        r = http.post("/api/mode", json={"mode": "revolve"}, headers=auth)
        assert r.status_code == 422 and r.json()["field"] == "mode"
        r = http.post("/api/mode", json={"mode": "fly"}, headers=auth)
        assert r.status_code == 422  # pydantic names the allowed literals
        r = http.post("/api/mode", json={"mode": "calibrate"}, headers=auth)
        assert r.status_code == 422 and r.json()["field"] == "mode"  # the calibration page's
        assert "'calibrate'" not in r.json()["message"]  # not among the modes it names
        r = http.put(
            "/api/reference",
            content=b'{"d": NaN}',
            headers={**auth, "content-type": "application/json"},
        )
        assert r.status_code == 422
        r = http.post("/api/sim/push", json={"velocity": 3.0}, headers=auth)
        assert r.status_code == 422 and "velocity" in str(r.json())
        r = http.put("/api/gains", json={"kp": 0.004}, headers=auth)
        assert r.status_code == 200 and r.json()["result"]["gains"]["kp"] == 0.004
        assert http.delete("/api/driver", headers=auth).json()["released"] is True
        assert http.put("/api/reference", json={"d": 0.0}, headers=auth).status_code == 403


def test_reference_moves_the_ball_there(lab_server):
    with lab_server.client() as http:
        auth = _drive(http)
        assert http.post("/api/sim/reset", json={"d": 0.0}, headers=auth).status_code == 200
        assert http.put("/api/reference", json={"d": 0.03}, headers=auth).status_code == 200
        state = lab_server.wait_for(
            lambda s: s["sample"]["d"] is not None and abs(s["sample"]["d"] - 0.03) < 0.003
            and abs(s["sample"]["theta_dot"]) < 0.2,
            timeout=8.0,
        )  # fmt: skip
        http.delete("/api/driver", headers=auth)
    assert state["reference"]["d"] == 0.03
    assert state["sample"]["d"] is not None and abs(state["sample"]["d"] - 0.03) < 0.003


def test_stop_needs_no_token_and_rearms_through_hold(lab_server):
    with lab_server.client() as http:
        auth = _drive(http)
        assert http.post("/api/stop").status_code == 200  # anyone, always
        state = lab_server.wait_for(lambda s: s["mode"] == "stop")
        assert state["mode"] == "stop"
        r = http.post("/api/mode", json={"mode": "balance"}, headers=auth)
        assert r.status_code == 422 and "hold" in r.json()["message"]
        assert http.post("/api/mode", json={"mode": "hold"}, headers=auth).status_code == 200
        assert http.post("/api/sim/reset", json={"d": 0.0}, headers=auth).status_code == 200
        assert http.post("/api/mode", json={"mode": "balance"}, headers=auth).status_code == 200
        assert lab_server.wait_for(lambda s: s["mode"] == "balance")["mode"] == "balance"
        http.delete("/api/driver", headers=auth)


def test_recording_csv_and_sidecar(lab_server):
    with lab_server.client() as http:
        auth = _drive(http)
        rec = http.post("/api/recordings", json={"name": "step"}, headers=auth).json()
        assert http.post("/api/recordings", json={}, headers=auth).status_code == 409
        time.sleep(1.5)
        assert http.post("/api/recordings/stop", headers=auth).json()["id"] == rec["id"]
        http.delete("/api/driver", headers=auth)
        listed = {r["id"]: r for r in http.get("/api/recordings").json()}
        assert rec["id"] in listed and listed[rec["id"]]["samples"] > 100
        text = http.get(f"/api/recordings/{rec['id']}.csv").text
        meta = http.get(f"/api/recordings/{rec['id']}.json").json()
        assert http.get("/api/recordings/..%2F..%2Fetc%2Fpasswd.csv").status_code in (404, 422)
        assert http.get("/api/recordings/no-such.csv").status_code == 404
        assert http.get("/api/recordings/a.b.csv").status_code == 422
    rows = list(csv.reader(io.StringIO(text)))
    assert tuple(rows[0]) == COLUMNS
    assert len(rows) - 1 == meta["samples"]
    times = [float(r[0]) for r in rows[1:]]
    steps = [b - a for a, b in itertools.pairwise(times)]
    assert all(math.isclose(s, 0.005, abs_tol=1e-9) for s in steps)  # every loop sample, in order
    assert meta["preset_name"] == "test-balance" and meta["params"]["d1"] == 0.1705
    assert meta["gains"]["kp"] > 0 and meta["version"] and meta["stopped"]


def test_teacher_presets_and_handout(lab_server):
    with lab_server.client() as http:
        handout = http.get("/api/handout").json()
        assert "<strong>reference</strong>" in handout["html"]
        assert http.post("/api/login", json={"password": "wrong"}).status_code == 401
        token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
        teacher = {"Authorization": f"Bearer {token}"}
        preset = http.get("/api/presets/test-balance").json()
        preset["reference"]["max"] = 0.04
        preset["title"] = "Narrow range"
        assert http.put("/api/presets/test-balance", json=preset).status_code == 401
        r = http.put("/api/presets/test-balance", json=preset, headers=teacher)
        assert r.status_code == 200
        assert (lab_server.data_dir / "presets" / "test-balance.toml").is_file()
        state = http.get("/api/state").json()
        assert state["limits"]["d_max"] == 0.04 and state["preset_title"] == "Narrow range"
        r = http.put("/api/reference", json={"d": 0.05}, headers=teacher)
        assert r.status_code == 422 and "0.04" in r.json()["message"]
        r = http.put("/api/gains", json={"ki": 0.003}, headers=teacher)  # teacher may unlock
        assert r.status_code == 200
        bad = {**preset, "pipeline": "magic"}
        r = http.put("/api/presets/test-balance", json=bad, headers=teacher)
        assert r.status_code == 422 and r.json()["field"] == "pipeline"
        r = http.put("/api/presets/..evil", json=preset, headers=teacher)
        assert r.status_code in (404, 422)
        assert http.post("/api/presets/thesis-pid/activate").status_code == 401
        assert http.post("/api/presets/none/activate", headers=teacher).status_code == 404


#: (raw JSON body, the field the 422 names) for PUT /api/gains and PUT /api/reference
STRICT_GAINS = [
    (b'{"kp": true}', "gains.kp"),  # a boolean is not a number
    (b'{"kp": false}', "gains.kp"),
    (b'{"kp": "0.004"}', "gains.kp"),  # nor is a string
    (b'{"kp": NaN}', "gains.kp"),
    (b'{"kp": Infinity}', "gains.kp"),
    (b'{"kp": -Infinity}', "gains.kp"),
    (b'{"kp": 1e309}', "gains.kp"),  # parses as infinity
    (b'{"dead_zone": 1.0}', "gains.dead_zone"),  # a number is not a switch
    (b'{"dead_zone": "false"}', "gains.dead_zone"),
    (b"[0.004]", "body"),
]
STRICT_REFERENCE = [b'{"d": false}', b'{"d": true}', b'{"d": "0.02"}', b'{"d": NaN}',
                    b'{"d": 1e309}', b'{"d": null}']  # fmt: skip


def test_strict_types_are_a_422_naming_the_field(lab_server):
    with lab_server.client() as http:
        auth = {**_drive(http), "content-type": "application/json"}
        before = http.get("/api/state").json()
        for body, field in STRICT_GAINS:
            r = http.put("/api/gains", content=body, headers=auth)
            assert r.status_code == 422, body
            assert r.json()["field"] == field, (body, r.json())
            message = r.json()["message"]
            assert message.startswith(f"{field}: ") and "Input should" not in message, message
        for body in STRICT_REFERENCE:
            r = http.put("/api/reference", content=body, headers=auth)
            assert r.status_code == 422 and r.json()["field"] == "d", (body, r.json())
        for body in (b'{"mode": "throw", "target": false}', b'{"mode": "throw", "target": "1"}'):
            r = http.post("/api/mode", content=body, headers=auth)
            assert r.status_code == 422 and r.json()["field"] == "target", (body, r.json())
        for body in (b'{"mode": "revolve", "end": "up"}', b'{"mode": "revolve", "end": 1}'):
            r = http.post("/api/mode", content=body, headers=auth)  # the end it goes over
            assert r.status_code == 422 and r.json()["field"] == "end", (body, r.json())
            assert "'right'" in r.json()["message"] and "'left'" in r.json()["message"]
        r = http.put("/api/reference", json={"d": 0.07}, headers=auth)  # out of range:
        limits = before["limits"]  # the range for the page to show in its units
        assert r.json()["range"] == {"min": limits["d_min"], "max": limits["d_max"], "unit": "m"}
        after = http.get("/api/state").json()
        assert after["gains"] == before["gains"]  # nothing was taken
        assert after["reference"] == before["reference"]
        r = http.put("/api/gains", json={"dead_zone": False, "kp": 0.004}, headers=auth)
        assert r.status_code == 200, r.json()
        assert r.json()["result"]["gains"]["dead_zone"] is False
        state = lab_server.wait_for(lambda s: s["gains"]["dead_zone"] is False)
        assert state["gains"]["dead_zone"] is False and state["gains"]["kp"] == 0.004
        r = http.put("/api/gains", json={"dead_zone": True, "kp": 0.006}, headers=auth)
        assert r.status_code == 200 and r.json()["result"]["gains"]["kp"] == 0.006
        http.delete("/api/driver", headers=auth)


def test_the_driver_is_named_as_they_ask_never_by_an_unchecked_string(lab_server):
    """Issue 14: the class saw the driver as an IP address. A name is optional, 1-40
    printable characters; anything else is a 422 naming ``name`` and changes nothing."""
    with lab_server.client() as http:
        for bad in ("", "   ", "x" * 41, "Anna\nBob", 42, True):
            r = http.post("/api/driver", json={"name": bad})
            assert r.status_code == 422 and r.json()["field"] == "name", (bad, r.text)
        assert http.get("/api/state").json()["driver"] is None
        token = http.post("/api/driver", json={"name": "  Anna  "}).json()["token"]
        assert http.get("/api/state").json()["driver"] == {"owner": "Anna"}
        r = http.post("/api/driver", json={"name": "Bob"})
        assert r.status_code == 409 and "Anna is driving" in r.json()["detail"]
        events = [e["message"] for e in http.get("/api/events").json()]
        assert "Anna drives" in events
        http.request("DELETE", "/api/driver", headers={"Authorization": f"Bearer {token}"})
        http.post("/api/driver")  # no name: the address stands in
        assert http.get("/api/state").json()["driver"]["owner"].startswith("a student at ")
