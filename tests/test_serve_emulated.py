"""``flyingball serve --rig emulated [--config FILE]`` as a teacher starts it: the real
command on a free port (the moteus driver over the virtual CAN bus, rendered frames
through the detector), its state, a balance, STOP and a clean shutdown."""

from __future__ import annotations

import contextlib
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from server.rig.calibration import calibrate, marker_world_points, save_calibration
from sim.camera import CameraModel
from sim.params import Params
from tests.conftest import TEACHER_PASSWORD
from tests.test_faults_process import _free_port, _serve

#: A camera 1300 px/m away with a little perspective (not the emulator's default one).
TILTED = CameraModel(H=np.array([[-1300.0, 20.0, 250.0], [10.0, 1320.0, 230.0], [0.3, -0.2, 1.0]]))
CONFIG = """
[motor]
controller_id = 7

[limits]
torque = 0.8

[model]
r2 = 0.012
m2 = 0.0565
"""


@contextlib.contextmanager
def served(data: Path, *args: str) -> Iterator[tuple[httpx.Client, subprocess.Popen]]:
    """``flyingball serve --rig emulated ARGS`` as a child process with the test teacher
    password; stopped with SIGTERM (as systemd does) at the end."""
    port = _free_port()
    with pytest.MonkeyPatch.context() as env:
        env.setenv("FLYINGBALL_TEACHER_PASSWORD", TEACHER_PASSWORD)
        proc = _serve(data, port, "--rig", "emulated", *args, stdout=subprocess.PIPE)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as http:
            _wait(http, lambda state: not state["viser_note"])  # the 3D view follows /healthz
            yield http, proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        finally:
            proc.kill()


def _wait(http: httpx.Client, predicate, timeout: float = 30.0) -> dict:
    """Poll /api/state until ``predicate(state)``; the last state either way."""
    end = time.monotonic() + timeout
    state = http.get("/api/state").json()
    while not predicate(state) and time.monotonic() < end:
        time.sleep(0.1)
        state = http.get("/api/state").json()
    return state


def _settled_at(d_ref: float):
    """Balancing near ``d_ref`` with the beam level and still (the ball at rest: what the
    camera measured 30 ms ago is where the ball is now)."""

    def check(state: dict) -> bool:
        s = state["sample"]
        still = abs(s["theta"]) < 0.02 and abs(s["theta_dot"]) < 0.02
        return state["mode"] == "balance" and abs(s["d"] - d_ref) < 0.003 and still

    return check


def _balance_to(http: httpx.Client, d_ref: float) -> tuple[dict, dict[str, str]]:
    driver = {"Authorization": f"Bearer {http.post('/api/driver').json()['token']}"}
    assert http.put("/api/reference", json={"d": d_ref}, headers=driver).status_code == 200
    assert http.post("/api/mode", json={"mode": "balance"}, headers=driver).status_code == 200
    return _wait(http, _settled_at(d_ref)), driver


def test_serve_emulated_balances_and_stops(tmp_path):
    with served(tmp_path / "data") as (http, proc):
        state = http.get("/api/state").json()
        assert state["rig"] == "emulated" and state["rig_config"] is None
        assert state["loop_running"] and state["preset"] == "thesis-pid"
        state, driver = _balance_to(http, 0.03)
        s = state["sample"]
        assert abs(s["d"] - 0.03) < 0.003  # the true ball (the emulator's plant)
        assert abs(s["d_measured"] - s["d"]) < 0.002  # through rendering and detection
        assert s["ball_found"] and s["contact"] == "flat"
        # a sim-only command names the rig it needs
        r = http.post("/api/sim/push", json={"velocity": 0.1}, headers=driver)
        assert r.status_code == 409 and "only on the simulated rig" in r.json()["detail"]
        assert http.post("/api/stop", json={"reason": "test"}).status_code == 200
        state = _wait(http, lambda st: st["mode"] == "stop" and st["sample"]["tau"] == 0.0)
        assert state["mode"] == "stop"
        assert state["sample"]["tau"] == 0.0  # the emulated controller applies no torque
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0  # the loop, the CAN bus threads and viser stopped
        out = proc.stdout.read().decode()
    assert "lab ready: open http://127.0.0.1:" in out and "(emulated rig)" in out


def test_serve_emulated_tries_a_rig_config(tmp_path):
    """The config's motor id, torque limit, ball and calibrated camera are the emulated
    ones: the controller answers at id 7, the ball sits r2 = 12 mm on the beam, and the
    ball is measured right through the config's homography."""
    config = tmp_path / "rig.toml"
    config.write_text(CONFIG)
    world = marker_world_points()
    save_calibration(config, calibrate(np.column_stack(TILTED.world_to_pixel(*world.T))))
    with served(tmp_path / "data", "--config", str(config)) as (http, _):
        state = http.get("/api/state").json()
        assert state["rig"] == "emulated" and state["rig_config"] == str(config)
        state, _ = _balance_to(http, 0.03)
        s = state["sample"]
        thesis = Params.thesis()
        above = s["ball_y"] * math.cos(s["theta"]) - s["ball_x"] * math.sin(s["theta"])
        assert above == pytest.approx(thesis.r1 + 0.012, abs=1e-4)  # Table 2.1's r2: 10 mm
        assert abs(s["d"] - 0.03) < 0.003
        # a wrong homography (the default 1500 px/m camera) would be off by 3.5 mm here
        assert abs(s["d_measured"] - s["d"]) < 0.002
        assert abs(s["tau"]) <= 0.8


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--config", "rig.toml"], "--config: only with --rig emulated"),
        (["--rig", "emulated", "--config", "missing.toml"], "missing.toml': no such file"),
        (["--rig", "nothing.toml"], "nothing.toml': no such file"),
    ],
)
def test_serve_refuses_bad_rig_flags(tmp_path, args, message):
    (tmp_path / "rig.toml").write_text(CONFIG)
    cmd = [sys.executable, "-m", "server.cli", "serve", "--data-dir", str(tmp_path / "d"), *args]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and message in done.stderr


def test_a_measured_ball_plans_its_revolve_in_a_worker_with_progress_and_keeps_it(
    tmp_path, monkeypatch
):
    """A rig config's ``[model]`` that differs from the shipped plans' parameters: the
    revolve preset's activation plans the seven turns in the worker, every page hears
    each step ("planning" events, as the page's status line shows them), and the plans
    are kept: the next server reads them from the cache without solving again."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    config = tmp_path / "rig.toml"
    config.write_text("[model]\nr2 = 0.0101  # m, a ball measured 0.1 mm larger\n")
    kept = {}
    for start in ("first", "second"):
        with served(tmp_path / "data", "--config", str(config)) as (http, _):
            token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
            teacher = {"Authorization": f"Bearer {token}"}
            r = http.post("/api/presets/revolve/activate", headers=teacher, timeout=300)
            assert r.status_code == 200 and r.json() == {"ok": True, "active": "revolve",
                                                         "warning": ""}  # fmt: skip
            planning = [e for e in http.get("/api/events").json() if e["kind"] == "planning"]
            assert [(e["done"], e["total"]) for e in planning] == [(k, 7) for k in range(8)]
            assert planning[0]["message"] == "revolve: planning the turn for 1 b2 (0/7)"
            assert "revolve" in http.get("/api/state").json()["allowed_modes"]
            if start == "first":  # a recording's sidecar keeps the rig's model, not the thesis's
                rec = http.get("/api/state").json()["recording"]  # the program's run
                assert rec and http.post("/api/recordings/stop", headers=teacher).is_success
                assert http.get(f"/api/recordings/{rec}.json").json()["params"]["r2"] == 0.0101
        files = sorted((tmp_path / "cache" / "flyingball").glob("revolve_plan_*.json"))
        if start == "first":
            assert len(files) == 7  # the whole family, solved here
            kept = {f: f.stat().st_mtime_ns for f in files}
        else:
            assert {f: f.stat().st_mtime_ns for f in files} == kept  # read, not solved again
