"""The calibration page's API against a real server on the emulated rig (real moteus
driver over the virtual bus, rendered camera, real detector): roles, input checks, the
full 12-step flow to a saved homography, and the sim rig's "no camera" answer."""

from __future__ import annotations

import time
import tomllib
from datetime import UTC, datetime

import cv2
import numpy as np
import pytest

from server.commands import CommandError
from server.lab import LabCore
from server.presets import Preset
from server.rig.calibration import load_calibration
from sim.camera import CameraModel
from tests.conftest import TEACHER_PASSWORD

ENDPOINTS = [
    ("GET", "/api/calibration", None),
    ("POST", "/api/calibration/start", None),
    ("GET", "/api/calibration/frame.jpg", None),
    ("PUT", "/api/calibration/settings", {"threshold": 60}),
    ("POST", "/api/calibration/move", {"step": 1}),
    ("POST", "/api/calibration/capture", {"step": 1}),
    ("POST", "/api/calibration/fit", None),
    ("POST", "/api/calibration/save", None),
    ("POST", "/api/calibration/finish", None),
]


def _auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def _teacher(http) -> dict:
    return _auth(http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"])


def test_observers_get_401_and_drivers_403(emulated_server):
    with emulated_server.client() as http:
        driver = _auth(http.post("/api/driver").json()["token"])
        try:
            for method, path, body in ENDPOINTS:
                anon = http.request(method, path, json=body)
                assert anon.status_code == 401, (path, anon.text)
                assert "teacher login" in anon.json()["detail"]
                as_driver = http.request(method, path, json=body, headers=driver)
                assert as_driver.status_code == 403, (path, as_driver.text)
        finally:
            http.delete("/api/driver", headers=driver)
        assert http.get("/calibration").status_code == 200  # the page itself is public


@pytest.mark.parametrize(
    ("path", "body", "field", "words"),
    [
        ("/api/calibration/settings", {"threshold": 300}, "threshold", "255"),
        ("/api/calibration/settings", {"threshold": 0}, "threshold", "1"),
        ("/api/calibration/settings", {"red_gain": 0.1}, "red_gain", "0.25"),
        ("/api/calibration/settings", {"blue_gain": 9}, "blue_gain", "4"),
        ("/api/calibration/settings", {"gamma": 1}, "gamma", "unknown field"),
        ("/api/calibration/move", {"step": 0}, "step", "1"),
        ("/api/calibration/move", {"step": 13}, "step", "12"),
        ("/api/calibration/capture", {"step": "3"}, "step", "whole number"),
        ("/api/calibration/capture", {"step": 2.5}, "step", "whole number"),
        ("/api/calibration/move", {}, "step", "required"),
    ],
)
def test_bad_input_is_a_422_naming_the_field(emulated_server, path, body, field, words):
    with emulated_server.client() as http:
        method = "PUT" if path.endswith("settings") else "POST"
        r = http.request(method, path, json=body, headers=_teacher(http))
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field
    assert words in r.json()["message"]


def test_the_twelve_steps_give_a_saved_homography(emulated_server):
    with emulated_server.client() as http:
        teacher = _teacher(http)
        assert not http.get("/api/calibration", headers=teacher).json()["active"]
        # balance is not a safe mode to start from: the teacher puts the lab in hold first
        # (hold first here too: it re-arms a lab that a slow start-up tripped into stop)
        assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
        assert http.post("/api/mode", json={"mode": "balance"}, headers=teacher).status_code == 200
        r = http.post("/api/calibration/start", headers=teacher)
        assert r.status_code == 409 and r.json()["detail"].startswith("mode: ")
        assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
        status = http.post("/api/calibration/start", headers=teacher).json()
        assert status["active"] and status["settings"]["threshold"] == 50.0

        frame = http.get("/api/calibration/frame.jpg", headers=teacher)
        assert frame.headers["content-type"] == "image/jpeg"
        image = cv2.imdecode(np.frombuffer(frame.content, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (240, 240, 3)
        r = http.put("/api/calibration/settings", json={"threshold": 60.0, "red_gain": 1.1},
                     headers=teacher)  # fmt: skip
        assert r.json()["settings"] == {"threshold": 60.0, "red_gain": 1.1, "blue_gain": 1.0}

        # the beam moves only in hold, only for a step the teacher asked for
        r = http.post("/api/calibration/capture", json={"step": 3}, headers=teacher)
        assert r.status_code == 422 and "move the beam to step 3 first" in r.json()["message"]
        r = http.post("/api/calibration/fit", headers=teacher)
        assert r.status_code == 409 and "12 of 12 steps not captured" in r.json()["detail"]
        driver = _auth(http.post("/api/driver").json()["token"])
        r = http.post("/api/mode", json={"mode": "balance"}, headers=driver)
        assert r.status_code == 422 and "calibration is in progress" in r.json()["message"]
        http.delete("/api/driver", headers=driver)

        for step in range(1, 13):
            assert http.post("/api/calibration/move", json={"step": step},
                             headers=teacher).status_code == 200  # fmt: skip
            r = http.post("/api/calibration/capture", json={"step": step}, headers=teacher)
            assert r.status_code == 200, (r.text, http.get("/api/events").json()[-5:])
            captured = r.json()["steps"][step - 1]
            assert captured["u"] is not None
            # the measured beam angle is the step's (the world point uses the measured one)
            assert (captured["theta_deg"] - captured["angle_deg"] + 180) % 360 - 180 == (
                pytest.approx(0.0, abs=1.0)
            )
        result = http.post("/api/calibration/fit", headers=teacher).json()
        path = emulated_server.data_dir / "emulated-rig.toml"
        path.mkdir()  # the config cannot be written: 507, and nothing is half-written
        r = http.post("/api/calibration/save", headers=teacher)
        assert r.status_code == 507 and str(path) in r.json()["detail"]
        path.rmdir()
        saved = http.post("/api/calibration/save", headers=teacher).json()["saved"]
        finish = http.post("/api/calibration/finish", headers=teacher)
        assert finish.status_code == 200
        end = time.monotonic() + 15
        while http.get("/api/calibration", headers=teacher).json()["active"]:
            assert time.monotonic() < end, "the beam did not return to level"
            time.sleep(0.1)
    state = emulated_server.wait_for(
        lambda s: not s.get("calibrating") and s["sample"].get("contact") == "flat"
    )

    fit = result["result"]
    # the emulated camera's shake (0.25 mm per frame) through the median of 15 detections:
    # measured 0.09 mm RMS, 0.14 mm max, 0.12 mm over the markers' circle
    assert fit["rms_mm"] < 0.15 and fit["max_mm"] < 0.3
    assert all(s["error_mm"] < 0.3 for s in result["steps"])
    fitted, truth = CameraModel(H=np.array(fit["H"])), CameraModel.default()
    u, v = np.meshgrid(np.linspace(150, 330, 7), np.linspace(150, 330, 7))
    x, y = fitted.pixel_to_world(u.ravel(), v.ravel())
    tx, ty = truth.pixel_to_world(u.ravel(), v.ravel())
    assert 1000 * np.max(np.hypot(x - tx, y - ty)) < 0.3  # mm, over the markers' circle

    assert saved["path"] == str(path)
    stored = load_calibration(path)
    assert stored.rms_mm == pytest.approx(fit["rms_mm"]) and len(stored.points) == 12
    date = datetime.fromisoformat(stored.date)
    assert abs((datetime.now(UTC) - date).total_seconds()) < 600
    detector = tomllib.loads(path.read_text())["detector"]
    assert detector["threshold"] == 60.0 and detector["weights"] == [1.1, -0.5, -0.5]

    # the ball is back on the level beam, the lab holds it: no safety trip
    assert state["mode"] == "hold" and state["safety"] == {"ok": True, "reason": ""}
    assert not state["calibrating"] and state["sample"]["contact"] == "flat"
    assert abs(state["sample"]["theta"]) < 0.02


def test_the_sim_rig_has_no_camera_images(lab_server):
    with lab_server.client() as http:
        r = http.post("/api/calibration/start", headers=_teacher(http))
    assert r.status_code == 409
    assert "no camera images" in r.json()["detail"] and "--rig emulated" in r.json()["detail"]


def test_the_beam_moves_only_in_calibrate_mode_on_a_teachers_step():
    """LabCore on the emulated rig, on the virtual clock: calibration is the supervisor's
    calibrate mode (no mode request enters it, the ball-not-seen rule does not fire with
    the ball removed); a stop cancels the step and the beam stays put; finishing levels
    the beam, puts the ball back and ends in hold (no safety trip)."""
    core = LabCore(Preset.from_dict({"name": "x", "modes": ["hold", "balance"],
                                     "initial_mode": "hold"}), rig="emulated")  # fmt: skip
    ticks = iter(range(100_000))
    modes = set()

    def run(seconds: float) -> None:
        for _ in range(round(seconds / core.period)):
            modes.add(core.tick(next(ticks) * core.period)["mode"])

    def cal(action: str, **kw) -> dict:
        return core.apply({"type": "calibration", "action": action, **kw})

    try:
        run(0.1)
        with pytest.raises(CommandError, match="mode: ") as exc:
            core.apply({"type": "mode", "mode": "calibrate"})
        assert exc.value.field == "mode" and core.supervisor.mode.value == "hold"
        cal("start")
        modes.clear()
        run(1.0)
        assert abs(core.rig.truth().theta) < 1e-3  # started: nothing moves by itself
        assert modes == {"calibrate"}  # the ball is off the beam: no "ball not seen" hold
        with pytest.raises(CommandError, match="mode: ") as exc:
            core.apply({"type": "mode", "mode": "calibrate"})
        assert exc.value.field == "mode"
        cal("move", step=3)  # 60 deg, at 2 rad/s
        run(0.25)
        theta = core.rig.truth().theta
        assert 0.3 < theta < 0.7  # turning
        assert core.supervisor.mode.value == "calibrate" and modes == {"calibrate"}
        core.apply({"type": "mode", "mode": "stop"})
        run(0.05)
        status = cal("status")
        assert core.supervisor.mode.value == "stop"
        assert status["step"] is None and "step 3" in status["failure"]
        assert "cancelled" in status["failure"]  # the stop cancelled the step
        with pytest.raises(CommandError, match="mode: the beam moves only from hold"):
            cal("move", step=4)
        with pytest.raises(CommandError, match="mode: finish in hold"):
            cal("finish")
        with pytest.raises(CommandError, match="calibration is in progress"):
            core.apply({"type": "mode", "mode": "balance"})
        core.apply({"type": "mode", "mode": "hold"})  # re-arm: hold levels the beam
        run(2.0)
        assert abs(core.rig.truth().theta) < 0.02 and core.supervisor.mode.value == "hold"
        cal("move", step=3)
        run(2.0)
        assert core.rig.truth().theta == pytest.approx(np.pi / 3, abs=np.radians(1.0))
        assert core.supervisor.mode.value == "calibrate"
        cal("finish")
        run(2.0)
        assert not cal("status")["active"]
        truth = core.rig.truth()
        assert truth.contact == "flat" and abs(truth.theta) < 0.02
        assert core.safety["ok"] and core.supervisor.mode.value == "hold"
    finally:
        core.close()


def test_a_slider_out_of_range_is_refused_in_the_sessions_words(emulated_server):
    """The REST model and the calibration session (the loop) say the same range alike."""
    with emulated_server.client() as http:
        r = http.put("/api/calibration/settings", json={"threshold": 300}, headers=_teacher(http))
    assert r.status_code == 422
    assert r.json()["message"] == "threshold: must be within [1, 255], got 300"
    assert r.json()["range"] == {"min": 1.0, "max": 255.0, "unit": ""}
