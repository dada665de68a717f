"""One range for each number, whichever path it comes by (issue 13, defect 6).

The OpenAPI schema, the REST and WebSocket commands, a preset file's import and the
loop's own check refuse the same values with the same words and the same range; the
page reads the fixed ranges from ``/api/state``; the mode names are the mode machine's.
"""

from __future__ import annotations

import asyncio
import json
import re

import httpx
import pytest
import websockets

from server.commands import CommandError
from server.control.modes import USER_MODES
from server.lab import LabCore
from server.presets import Preset, PresetError, shipped_presets_dir
from sim import Params
from tests.conftest import TEACHER_PASSWORD

#: Between the ranges the API models allowed (0.5 s) and the preset check (0.3, 0.2 s).
BETWEEN = {"latency": 0.4, "frame_period": 0.3}


def _schema_range(schema: dict, model: str, field: str) -> tuple[float, float]:
    prop = schema["components"]["schemas"][model]["properties"][field]
    number = next((s for s in prop.get("anyOf", [prop]) if s.get("type") == "number"), prop)
    return number.get("minimum"), number.get("maximum")


def _preset_refusal(section: str, key: str, value: float) -> PresetError:
    data = Preset.load(shipped_presets_dir() / "thesis-pid.toml").to_dict()
    data[section][key] = value
    with pytest.raises(PresetError) as exc:
        Preset.from_dict(data)
    return exc.value


async def _reply(ws, msg_id: str) -> dict:
    """The ack or error that answers ``msg_id`` (telemetry and state messages skipped)."""
    for _ in range(400):
        msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
        if msg["type"] in ("ack", "error") and msg.get("id") == msg_id:
            return msg
    raise AssertionError(f"no reply to {msg_id}")


def _headers(http: httpx.Client, teacher: bool = False) -> dict[str, str]:
    if teacher:
        token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
    else:
        token = http.post("/api/driver").json()["token"]
    return {"Authorization": f"Bearer {token}"}


def test_the_schema_advertises_the_ranges_the_preset_check_and_the_loop_enforce(lab_server):
    schema = httpx.get(f"{lab_server.url}/openapi.json").json()
    core = LabCore(Preset.load(shipped_presets_dir() / "thesis-pid.toml"))
    try:
        for key in ("latency", "noise", "frame_period"):
            lo, hi = _schema_range(schema, "SensorCommand", key)
            refused = _preset_refusal("sensor", key, hi * 1.01)
            assert refused.bounds[:2] == (lo, hi), key
            with pytest.raises(CommandError, match=re.escape(f"[{lo:g}, {hi:g}]")):
                core.apply({"type": "sensor", key: hi * 1.01})  # the loop's own check
            assert core.apply({"type": "sensor", key: hi})[key] == hi
        half = Params.thesis().d1 / 2
        assert _schema_range(schema, "SimResetCommand", "d") == (-half, half)
        assert _preset_refusal("reference", "ball", half * 1.01).bounds[:2] == (-half, half)
        with pytest.raises(CommandError, match=re.escape(f"[{-half:g}, {half:g}] m")):
            core.apply({"type": "sim_reset", "d": half * 1.01})
        d_lo, d_hi = _schema_range(schema, "ReferenceCommand", "d")
        assert _preset_refusal("reference", "max", d_hi * 1.01).bounds[:2] == (0.0, d_hi)
        assert _preset_refusal("reference", "min", d_lo * 1.01).bounds[:2] == (d_lo, 0.0)
    finally:
        core.close()
    body = schema["paths"]["/api/gains"]["put"]["requestBody"]["content"]["application/json"]
    gains = body["schema"]["properties"]
    preset = Preset.load(shipped_presets_dir() / "thesis-pid.toml")
    for name, spec in gains.items():
        if name not in preset.gains or spec["type"] == "boolean":
            continue
        data = preset.to_dict()
        data["gains"][name]["max"] = spec["maximum"] * 1.01 + 1.0
        with pytest.raises(PresetError) as exc:
            Preset.from_dict(data)
        assert exc.value.bounds[1] == spec["maximum"], name  # the widest range a preset has
    assert {"kp", "angle_kp", "q_d"} <= set(gains)  # both pipelines' gains
    state = httpx.get(f"{lab_server.url}/api/state").json()["limits"]
    for key in ("latency", "noise", "frame_period"):
        fixed = state["sensor"][key]
        assert (fixed["min"], fixed["max"]) == _schema_range(schema, "SensorCommand", key)
    assert (state["ball"]["min"], state["ball"]["max"]) == (-half, half)
    push = _schema_range(schema, "SimPushCommand", "velocity")
    assert (state["push"]["min"], state["push"]["max"]) == push


def test_a_value_between_the_old_limits_is_refused_alike_on_every_path(lab_server):
    url = lab_server.url.replace("http", "ws") + "/ws"
    with lab_server.client() as http:
        driver = _headers(http)
        rest = {k: http.put("/api/sim/sensor", json={k: v}, headers=driver) for k, v in
                BETWEEN.items()}  # fmt: skip
        teacher = _headers(http, teacher=True)
        files = {}
        for key, value in BETWEEN.items():
            text = f'name = "between-{key.replace("_", "-")}"\n[sensor]\n{key} = {value}\n'
            files[key] = http.post("/api/presets/import", content=text, headers=teacher)

        async def over_ws() -> dict[str, dict]:
            out = {}
            async with websockets.connect(url) as ws:
                token = driver["Authorization"].removeprefix("Bearer ")
                await ws.send(json.dumps({"type": "auth", "id": "a", "token": token}))
                for key, value in BETWEEN.items():
                    cmd = {"type": "command", "id": key, "command": {"type": "sensor", key: value}}
                    await ws.send(json.dumps(cmd))
                    out[key] = await _reply(ws, key)
            return out

        ws = asyncio.run(over_ws())
        http.delete("/api/driver", headers=driver)
        http.delete("/api/login", headers=teacher)
    for key, value in BETWEEN.items():
        lo, hi = _preset_refusal("sensor", key, value).bounds[:2]
        words = f"must be within [{lo:g}, {hi:g}] s, got {value!r}"
        expected_range = {"min": lo, "max": hi, "unit": "s"}
        r, f = rest[key].json(), files[key].json()
        assert rest[key].status_code == 422 and files[key].status_code == 422
        assert (r["field"], r["message"], r["range"]) == (key, f"{key}: {words}", expected_range)
        assert (f["field"], f["message"], f["range"]) == (
            f"sensor.{key}",
            f"sensor.{key}: {words}",
            expected_range,
        )
        w = ws[key]
        assert (w["type"], w["status"], w["field"]) == ("error", 422, key)
        assert (w["message"], w["range"]) == (f"{key}: {words}", expected_range)


def test_a_push_out_of_range_says_its_range_for_the_page(lab_server):
    """The page shows the range in mm/s: it needs the range, not pydantic's '<= 0.5'."""
    with lab_server.client() as http:
        driver = _headers(http)
        r = http.post("/api/sim/push", json={"velocity": 0.6}, headers=driver)
        http.delete("/api/driver", headers=driver)
    body = r.json()
    assert r.status_code == 422 and body["field"] == "velocity"
    assert body["message"] == "velocity: must be within [-0.5, 0.5] m/s, got 0.6"
    assert body["range"] == {"min": -0.5, "max": 0.5, "unit": "m/s"}


def test_the_mode_names_are_the_mode_machines_on_every_path(lab_server):
    names = [m.value for m in USER_MODES]  # calibrate: the calibration page's, no user's
    assert "calibrate" not in names
    schema = httpx.get(f"{lab_server.url}/openapi.json").json()
    assert schema["components"]["schemas"]["ModeCommand"]["properties"]["mode"]["enum"] == names
    with lab_server.client() as http:
        driver = _headers(http)
        r = http.post("/api/mode", json={"mode": "fly"}, headers=driver)
        http.delete("/api/driver", headers=driver)
    assert r.status_code == 422 and r.json()["field"] == "mode"
    assert re.findall(r"'(\w+)'", r.json()["message"]) == names
    data = Preset.load(shipped_presets_dir() / "thesis-pid.toml").to_dict()
    data["modes"] = ["fly"]
    with pytest.raises(PresetError) as exc:
        Preset.from_dict(data)
    assert exc.value.message.endswith(f"valid: {', '.join(names)}")
    data["modes"] = names
    assert set(Preset.from_dict(data).modes) == set(names)
