"""Access control on a real server: roles, teacher login, sessions, origins, data-dir names.

Observers cannot command (REST and WebSocket) and nothing they send changes the lab;
teacher endpoints need a teacher session; failed logins are limited per address;
sessions expire (``Auth`` takes ``now``, so expiry is tested on its own clock); the
password is only ever stored hashed; a WebSocket from another origin is refused; no
recording or preset name reaches outside the data directory.
"""

from __future__ import annotations

import asyncio
import json
import os
import stat
from pathlib import Path

import httpx
import pytest
import websockets

from server.api.auth import (
    PASSWORD_FILE,
    Auth,
    AuthError,
    hash_password,
    load_password_hash,
    verify_password,
    write_password_file,
)
from tests.conftest import TEACHER_PASSWORD

#: Every command endpoint with a body the active preset accepts.
COMMANDS = [
    ("PUT", "/api/reference", {"d": 0.02}),
    ("PUT", "/api/gains", {"kp": 0.005}),
    ("POST", "/api/mode", {"mode": "hold"}),
    ("POST", "/api/sim/reset", {"d": 0.03}),
    ("POST", "/api/sim/push", {"velocity": 0.3}),
    ("PUT", "/api/sim/sensor", {"noise": 0.005}),
    ("POST", "/api/recordings", {"name": "sneaky"}),
    ("POST", "/api/recordings/stop", None),
]


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _login(http: httpx.Client) -> dict[str, str]:
    r = http.post("/api/login", json={"password": TEACHER_PASSWORD})
    assert r.status_code == 200, r.text
    return _bearer(r.json()["token"])


def _ws_url(lab_server) -> str:
    return lab_server.url.replace("http", "ws") + "/ws"


@pytest.mark.parametrize(("method", "path", "body"), COMMANDS)
@pytest.mark.parametrize("token", [None, "d-guessed", "t-guessed", "x" * 500])
def test_observers_cannot_command_over_rest(lab_server, method, path, body, token):
    with lab_server.client() as http:
        before = http.get("/api/state").json()
        headers = _bearer(token) if token is not None else {}
        r = http.request(method, path, json=body, headers=headers)
        after = http.get("/api/state").json()
        recordings = http.get("/api/recordings").json()
    assert r.status_code == (401 if not token else 403), r.text
    assert "driver" in r.json()["detail"]  # says how to get the right to command
    assert after["reference"] == before["reference"] and after["gains"] == before["gains"]
    assert after["mode"] == before["mode"] and after["recording"] is None
    assert not any("sneaky" in rec["id"] for rec in recordings)


def test_observers_cannot_command_over_the_websocket(lab_server):
    commands = [
        {"type": "reference", "d": 0.02},
        {"type": "gains", "values": {"kp": 0.005}},
        {"type": "mode", "mode": "hold"},
        {"type": "sim_push", "velocity": 0.3},
        {"type": "sensor", "noise": 0.005},
    ]

    async def run():
        async with websockets.connect(_ws_url(lab_server)) as ws:
            await ws.send(json.dumps({"type": "auth", "id": "a", "token": "d-forged"}))
            replies = []
            for i, cmd in enumerate(commands):
                await ws.send(json.dumps({"type": "command", "id": i, "command": cmd}))
            while len(replies) < len(commands) + 1:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if msg["type"] in ("ack", "error"):
                    replies.append(msg)
            return replies

    before = lab_server.state()
    auth, *refused = asyncio.run(run())
    after = lab_server.state()
    assert auth["result"] == {"role": "observer"}  # a forged token earns nothing
    assert [r["status"] for r in refused] == [403] * len(commands)
    assert all("observing" in r["message"] for r in refused)
    assert after["reference"] == before["reference"] and after["gains"] == before["gains"]


def test_teacher_endpoints_need_a_teacher_session(lab_server):
    with lab_server.client() as http:
        preset = http.get("/api/presets/test-balance").json()
        driver = _bearer(http.post("/api/driver").json()["token"])
        for headers, status in (({}, 401), (_bearer("t-forged"), 403), (driver, 403)):
            r = http.put("/api/presets/test-balance", json=preset, headers=headers)
            assert r.status_code == status, r.text
            r = http.post("/api/presets/thesis-pid/activate", headers=headers)
            assert r.status_code == status, r.text
        r = http.put("/api/gains", json={"ki": 0.001}, headers=driver)
        assert r.status_code == 422 and "locked" in r.json()["message"]  # teacher only
        teacher = _login(http)
        assert http.put("/api/gains", json={"ki": 0.0}, headers=teacher).status_code == 200
        assert http.delete("/api/driver", headers=teacher).json()["released"] is True  # revoke
        assert http.put("/api/reference", json={"d": 0.0}, headers=driver).status_code == 403
        assert http.delete("/api/login", headers=teacher).json() == {"ok": True}
        r = http.post("/api/presets/test-balance/activate", headers=teacher)
        assert r.status_code == 403  # logged out
        assert http.get("/api/state").json()["preset"] == "test-balance"


def test_failed_logins_are_limited_per_address(lab_server):
    lab = lab_server.app.state.lab
    try:
        with lab_server.client() as http:
            codes = [http.post("/api/login", json={"password": f"guess{i}"}).status_code
                     for i in range(5)]  # fmt: skip
            blocked = http.post("/api/login", json={"password": TEACHER_PASSWORD})
        assert codes == [401] * 5
        assert blocked.status_code == 429  # even the right password, for the window
        assert "try again in" in blocked.json()["detail"]
    finally:
        lab.auth.failures.clear()  # the other tests of this module log in from 127.0.0.1


def test_the_login_limit_window_and_other_addresses():
    auth = Auth(hash_password(TEACHER_PASSWORD))
    for i in range(5):
        with pytest.raises(AuthError) as exc:
            auth.login("wrong", "10.0.0.5", now=100.0 + i)
        assert exc.value.status == 401
    with pytest.raises(AuthError) as exc:
        auth.login(TEACHER_PASSWORD, "10.0.0.5", now=110.0)
    assert exc.value.status == 429 and "50 s" in exc.value.message
    assert auth.login(TEACHER_PASSWORD, "10.0.0.6", now=110.0).startswith("t-")  # per address
    assert auth.login(TEACHER_PASSWORD, "10.0.0.5", now=160.5).startswith("t-")  # window over


def test_teacher_sessions_expire_after_their_ttl():
    auth = Auth(hash_password(TEACHER_PASSWORD), session_ttl=4 * 3600.0)
    token = auth.login(TEACHER_PASSWORD, "10.0.0.7", now=1000.0)
    assert auth.is_teacher(token, now=1000.0 + 4 * 3600.0 - 1.0)
    assert auth.require_command(token, now=1000.0 + 3600.0) == "teacher"
    assert not auth.is_teacher(token, now=1000.0 + 4 * 3600.0 + 1.0)
    assert token not in auth.sessions  # dropped, not kept around
    with pytest.raises(AuthError) as exc:
        auth.require_teacher(token, now=1000.0 + 4 * 3600.0 + 2.0)
    assert exc.value.status == 403 and "expired" in exc.value.message


def test_an_expired_session_is_refused_by_the_running_server(lab_server):
    lab = lab_server.app.state.lab
    with lab_server.client() as http:
        teacher = _login(http)
        token = teacher["Authorization"][7:]
        assert http.post("/api/presets/test-balance/activate", headers=teacher).status_code == 200
        lab.auth.sessions[token] -= lab.auth.session_ttl + 1.0  # as if 4 h had passed
        r = http.post("/api/presets/test-balance/activate", headers=teacher)
    assert r.status_code == 403 and "expired" in r.json()["detail"]


def test_the_driver_lease_expires_after_inactivity():
    auth = Auth(None, lease_timeout=60.0)
    token = auth.acquire("driver at 10.0.0.8", now=0.0)
    assert auth.require_command(token, now=59.0) == "driver"  # a command renews it
    assert auth.expire(now=118.0) is None
    assert auth.expire(now=119.5) is not None and auth.lease is None
    with pytest.raises(AuthError) as exc:
        auth.require_command(token, now=120.0)
    assert exc.value.status == 403
    assert auth.acquire("driver at 10.0.0.9", now=120.0) != token


def test_the_password_is_stored_hashed(tmp_path, monkeypatch):
    monkeypatch.delenv("FLYINGBALL_TEACHER_PASSWORD", raising=False)
    path = write_password_file(tmp_path, TEACHER_PASSWORD)
    text = path.read_text()
    assert path.name == PASSWORD_FILE and stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert TEACHER_PASSWORD not in text and TEACHER_PASSWORD.encode().hex() not in text
    kind, n, r, p, salt, digest = text.strip().split("$")
    assert (kind, int(n), int(r), int(p)) == ("scrypt", 2**14, 8, 1)
    assert len(bytes.fromhex(salt)) == 16 and len(bytes.fromhex(digest)) == 32
    assert verify_password(TEACHER_PASSWORD, text) and not verify_password("correct horse", text)
    assert hash_password(TEACHER_PASSWORD) != hash_password(TEACHER_PASSWORD)  # salted
    assert load_password_hash(tmp_path) == text.strip()
    with pytest.raises(ValueError, match="password: must have at least 8"):
        write_password_file(tmp_path, "short")
    for broken in ("", "plain-text", "scrypt$1$2$3$zz$zz", "md5$x$y$z$00$00"):
        assert not verify_password(TEACHER_PASSWORD, broken)  # never a crash, never a match


def test_the_env_password_is_held_only_as_a_hash(lab_server):
    lab = lab_server.app.state.lab
    assert lab.auth.password_hash.startswith("scrypt$")
    assert TEACHER_PASSWORD not in lab.auth.password_hash
    with lab_server.client() as http:
        everything = http.get("/api/state").text + http.get("/api/presets").text
    assert TEACHER_PASSWORD not in everything and "scrypt" not in everything


@pytest.mark.parametrize(
    "origin",
    ["http://evil.example", "http://127.0.0.1.evil.example", "null", "http://127.0.0.1:1",
     "http://localhost"],
)  # fmt: skip
def test_a_websocket_from_another_origin_is_refused(lab_server, origin):
    async def run():
        async with websockets.connect(_ws_url(lab_server), origin=origin):
            pass

    with pytest.raises(websockets.exceptions.InvalidStatus) as exc:
        asyncio.run(run())
    assert exc.value.response.status_code == 403
    assert lab_server.state()["loop_running"] is True


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize(
    "name",
    ["../escape", "..", "a/b", "a\\b", "/etc/passwd", "%2e%2e%2fx", "x" * 41, "", "a b",
     "nul\x00", "ünï"],
)  # fmt: skip
def test_recording_names_cannot_leave_the_recordings_folder(lab_server, name):
    outside = _files(lab_server.data_dir.parent)
    with lab_server.client() as http:
        driver = _bearer(http.post("/api/driver").json()["token"])
        r = http.post("/api/recordings", json={"name": name}, headers=driver)
        http.delete("/api/driver", headers=driver)
    assert r.status_code == 422 and r.json()["field"] == "name"
    assert _files(lab_server.data_dir.parent) == outside  # no file written anywhere


@pytest.mark.parametrize(
    "path",
    ["..%2F..%2Fetc%2Fpasswd.csv", "%2e%2e%2f%2e%2e%2fteacher.csv", "..%5Cx.json",
     "%00.csv", ".csv", "-x.json", "a%2Fb.csv"],
)  # fmt: skip
def test_recording_ids_cannot_read_outside_the_recordings_folder(lab_server, path):
    (lab_server.data_dir / "teacher.csv").write_text("secret\n")
    r = httpx.get(f"{lab_server.url}/api/recordings/{path}")
    assert r.status_code in (404, 422), r.text
    assert "secret" not in r.text


@pytest.mark.parametrize(
    "name", ["..evil", "..%2F..%2Fevil", "%2e%2e", "UPPER", "a.b", "x" * 65, "-lead"]
)
def test_preset_names_cannot_leave_the_presets_folder(lab_server, name):
    outside = _files(lab_server.data_dir.parent)
    with lab_server.client() as http:
        teacher = _login(http)
        preset = http.get("/api/presets/test-balance").json()
        r = http.put(f"/api/presets/{name}", json={**preset, "name": name}, headers=teacher)
        r2 = http.put(f"/api/presets/{name}", json={k: v for k, v in preset.items()
                                                    if k != "name"}, headers=teacher)  # fmt: skip
        r3 = http.put("/api/presets/ok-name", json={**preset, "name": "../x"}, headers=teacher)
        hostile = {**preset, "name": "ok-name", "handout": "../../x.md"}
        r4 = http.put("/api/presets/ok-name", json=hostile,
                      headers=teacher)  # fmt: skip
    assert r.status_code in (404, 422) and r2.status_code in (404, 422), (r.text, r2.text)
    assert r3.status_code == 422 and r3.json()["field"] == "name"
    assert r4.status_code == 422 and r4.json()["field"] == "handout"
    assert _files(lab_server.data_dir.parent) == outside
