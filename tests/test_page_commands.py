"""Every command the page's messages suggest works: each message is asked for on a real
server, the ``flyingball ...`` commands in it are run as the teacher would run them, and
what the message promised is then checked. The ``flyingball serve`` commands the docs
name inline start the lab too (tests/test_docs.py runs the fenced samples)."""

from __future__ import annotations

import re
import shlex
import signal
from pathlib import Path

import httpx
import pytest

from server.api.app import ServerConfig, create_app
from server.cli import main as flyingball
from tests.conftest import TEACHER_PASSWORD, serving
from tests.test_faults_process import _free_port, _serve

ROOT = Path(__file__).resolve().parents[1]
#: A command in a message: `flyingball ...` or 'flyingball ...'.
COMMAND = re.compile(r"[`'](flyingball [^`']+)[`']")


def _commands(message: str) -> list[list[str]]:
    found = [shlex.split(c)[1:] for c in COMMAND.findall(message)]
    assert found, f"no command in {message!r}"
    return found


def test_the_sim_rigs_calibration_message_names_a_serve_that_calibrates(lab_server, tmp_path):
    """The calibration page on the simulated rig: 'start the server with ...'."""
    with lab_server.client() as http:
        token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
        r = http.post("/api/calibration/start", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 409
    commands = _commands(r.json()["detail"])
    assert commands == [["serve", "--rig", "emulated"]]
    port = _free_port()
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setenv("FLYINGBALL_TEACHER_PASSWORD", TEACHER_PASSWORD)
    proc = _serve(tmp_path / "data", port, *commands[0][1:])  # the page's command, on a free port
    monkeypatch.undo()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as http:
            assert http.get("/api/state").json()["rig"] == "emulated"
            token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
            teacher = {"Authorization": f"Bearer {token}"}
            assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
            r = http.post("/api/calibration/start", headers=teacher)
            assert r.status_code == 200 and r.json()["active"]  # what the message promised
            assert http.post("/api/calibration/finish", headers=teacher).status_code == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0


def test_the_login_message_names_a_set_password_that_enables_the_teacher(
    tmp_path, monkeypatch, capsys
):
    """The login form of a server with no password: 'run flyingball set-password ...'."""
    monkeypatch.delenv("FLYINGBALL_TEACHER_PASSWORD", raising=False)
    data = tmp_path / "data"

    def lab() -> object:
        return create_app(ServerConfig(data_dir=data, viser_port=None))

    with serving(lab()) as port:
        r = httpx.post(f"http://127.0.0.1:{port}/api/login", json={"password": "x"}, timeout=10)
    assert r.status_code == 503
    commands = _commands(r.json()["detail"])
    assert commands == [["set-password", "--data-dir", "DATA_DIR"]]
    monkeypatch.setattr("getpass.getpass", lambda prompt="": TEACHER_PASSWORD)
    for argv in commands:  # DATA_DIR: the server's --data-dir
        assert flyingball([str(data) if a == "DATA_DIR" else a for a in argv]) == 0
    assert "stored the hashed teacher password" in capsys.readouterr().out
    with serving(lab()) as port:  # the server reads the password file when it starts
        r = httpx.post(
            f"http://127.0.0.1:{port}/api/login", json={"password": TEACHER_PASSWORD}, timeout=10
        )
    assert r.status_code == 200 and r.json()["token"].startswith("t-")


def _doc_serve_commands() -> list[str]:
    """The ``flyingball serve ...`` commands the docs name inline, without placeholders
    (CONFIG, FILE, [options]) or the Pi's paths (docs/raspberry-pi.md's service)."""
    docs = [*ROOT.glob("docs/*.md"), ROOT / "README.md", *ROOT.glob("lab_exercises/*.md")]
    found = {
        m.group(1).strip()
        for path in docs
        for m in re.finditer(r"`(?:\.venv/bin/)?(flyingball serve[^`]*)`", path.read_text())
    }
    return sorted(c for c in found if not re.search(r"\[|\b[A-Z]{3,}\b|/etc/", c))


@pytest.mark.parametrize("command", _doc_serve_commands())
def test_the_serve_commands_in_the_docs_start_the_lab(command, tmp_path):
    argv = shlex.split(command)[2:]
    port = _free_port()
    proc = _serve(tmp_path / "data", port, *argv)
    try:
        state = httpx.get(f"http://127.0.0.1:{port}/api/state", timeout=10).json()
        rig = argv[argv.index("--rig") + 1] if "--rig" in argv else "sim"
        assert state["rig"] == rig and state["loop_running"]
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0


def test_the_docs_name_serve_commands():
    assert {"flyingball serve", "flyingball serve --rig emulated"} <= set(_doc_serve_commands())
