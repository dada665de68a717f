"""The rig commands: identify, calibrate, check-rig, and the rig config they share."""

from __future__ import annotations

import ast
import math
import re
import time as time_module
import tomllib
from pathlib import Path

import numpy as np
import pytest

import server.rig.check as check_module
from server.cli import main
from server.rig.config import RigConfig, build_hardware_rig
from server.tomlio import read_table
from sim import Params
from sim.camera import CameraModel

REPO = Path(__file__).resolve().parents[1]
MOTOR = "[motor]\ncontroller_id = 1\nzero_offset = 0.25\n"


def _figure(pattern: str, text: str) -> float:
    match = re.search(pattern, text)
    assert match, f"{pattern!r} not in:\n{text}"
    return float(match.group(1))


# -- identify ----------------------------------------------------------------------------
def test_identify_emulated_recovers_i1_b1_writes_plot_and_saves(tmp_path, capsys):
    config = tmp_path / "rig.toml"
    config.write_text(MOTOR)
    argv = ["identify", "--rig", "emulated", "--hold", "0.2", "--out", str(tmp_path / "out")]
    assert main([*argv, "--save", str(config), "--yes"]) == 0
    out = capsys.readouterr().out
    truth = Params.thesis()
    assert _figure(r"I1 = ([\d.e+-]+) kg m\^2, b1", out) == pytest.approx(truth.I1, rel=0.02)
    assert _figure(r"b1 = ([\d.e+-]+) N m s/rad,", out) == pytest.approx(truth.b1, rel=0.02)
    assert _figure(r"R\^2 = ([\d.]+)", out) > 0.999
    assert _figure(r"check on a second waveform: .*R\^2 = ([\d.]+)", out) > 0.999
    assert "passed (R^2 >= 0.98)" in out
    png = tmp_path / "out" / "identification.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    stored = RigConfig.load(config)
    assert stored.identification["I1"] == pytest.approx(truth.I1, rel=0.02)
    assert stored.identification["source"] == "emulated"
    assert stored.motor.zero_offset == 0.25  # the other tables are kept
    assert stored.params().b1 == pytest.approx(truth.b1, rel=0.02)


def test_identify_sim_uses_the_params_file_and_asks_before_saving(tmp_path, capsys):
    params = Params.identified()
    params.to_toml(tmp_path / "p.toml")
    config = tmp_path / "rig.toml"
    config.write_text(MOTOR)
    argv = ["identify", "--params", str(tmp_path / "p.toml"), "--hold", "0.5"]
    assert main([*argv, "--save", str(config)]) == 0  # no terminal and no --yes
    out = capsys.readouterr().out
    assert _figure(r"b1 = ([\d.e+-]+) N m s/rad,", out) == pytest.approx(params.b1, rel=0.02)
    assert "not saved" in out
    assert read_table(config, "identification") == {}


def test_identify_on_the_real_rig_needs_confirmation(tmp_path, capsys):
    config = tmp_path / "rig.toml"
    config.write_text(MOTOR)
    assert main(["identify", "--rig", str(config)]) == 1  # the motor is never opened
    assert "not confirmed" in capsys.readouterr().out


# -- calibrate ---------------------------------------------------------------------------
def test_calibrate_on_the_simulated_camera_stores_the_homography(tmp_path, capsys, monkeypatch):
    config = tmp_path / "rig.toml"
    config.write_text(MOTOR + "\n[limits]\ntorque = 0.5\n")
    prompts = []
    monkeypatch.setattr("builtins.input", lambda p: prompts.append(p) or "")
    argv = ["calibrate", "--config", str(config), "--camera", "sim", "--samples", "5"]
    assert main(argv) == 0
    assert len(prompts) == 12 and "Step 12/12" in prompts[-1]
    rig = RigConfig.load(config)
    cal = rig.calibration
    assert cal.rms_mm < 0.05 and len(cal.points) == 12
    # The recovered H maps pixels back onto the simulated camera's world points.
    cam, truth = cal.camera(), CameraModel.default()
    u, v = truth.world_to_pixel(np.array([0.1, -0.08, 0.0]), np.array([0.02, -0.05, 0.1]))
    x, y = cam.pixel_to_world(u, v)
    assert np.max(np.hypot(x - [0.1, -0.08, 0.0], y - [0.02, -0.05, 0.1])) < 3e-4
    assert rig.motor.zero_offset == 0.25 and rig.motor.torque_limit == 0.5
    assert f"saved [camera] (homography of {cal.date})" in capsys.readouterr().out


def test_calibrate_abort_saves_nothing(tmp_path, capsys, monkeypatch):
    config = tmp_path / "rig.toml"
    config.write_text(MOTOR)
    monkeypatch.setattr("builtins.input", lambda p: "q")
    assert main(["calibrate", "--config", str(config), "--camera", "sim"]) == 1
    assert "aborted" in capsys.readouterr().err
    assert "camera" not in tomllib.loads(config.read_text())


# -- check-rig ---------------------------------------------------------------------------
def _lines(text: str) -> dict[str, str]:
    """Check name -> its report line."""
    return {m.group(2).strip(): m.group(0) for m in re.finditer(r"\[(PASS|FAIL)\] (.{18}).*", text)}


def test_check_rig_passes_on_the_emulated_rig(capsys):
    assert main(["check-rig", "--rig", "emulated", "--frames", "20"]) == 0
    out = capsys.readouterr().out
    lines = _lines(out)
    assert len(lines) == 7 and all("[PASS]" in line for line in lines.values())
    assert _figure(r"frame rate\s+([\d.]+) Hz", out) == pytest.approx(1 / 0.03, abs=0.05)
    # 30 ms from the exposure's start plus the emulated camera's arrival jitter (mean 2
    # ms), less half the 5 ms exposure (a measurement is stamped at its middle): 29.5
    assert 28.0 < _figure(r"latency\s+mean ([\d.]+) ms", out) < 31.5
    assert _figure(r"latency\s+mean [\d.]+ ms, max ([\d.]+) ms", out) > 30.5
    assert "found in 20 of 20 frames" in out
    assert _figure(r"followed (\d+) % of a \+2.9 deg step", out) >= 90
    assert out.rstrip().endswith("all checks passed")


def test_check_rig_reports_a_silent_motor(capsys, monkeypatch):
    build = check_module.build_emulated_rig

    def silent_rig(**kwargs):
        rig = build(**kwargs)
        rig.emulator.silent = True
        return rig

    monkeypatch.setattr(check_module, "build_emulated_rig", silent_rig)
    assert main(["check-rig", "--rig", "emulated", "--frames", "5"]) == 1
    out = capsys.readouterr().out
    lines = _lines(out)
    assert "[FAIL]" in lines["motor reachable"] and "CAN timeout" in lines["motor reachable"]
    assert "[FAIL]" in lines["encoder moves"] and "unreachable" in lines["encoder moves"]
    assert "[PASS]" in lines["detection rate"]  # the camera does not need the motor
    assert "FAILED: motor reachable, encoder moves" in out


def test_check_rig_reports_a_missing_homography(tmp_path, capsys):
    config = tmp_path / "rig.toml"
    config.write_text(MOTOR.replace("zero_offset = 0.25", "zero_offset = 0.0"))
    argv = ["check-rig", "--rig", "emulated", "--config", str(config), "--frames", "5"]
    assert main(argv) == 1
    out = capsys.readouterr().out
    lines = _lines(out)
    assert "[FAIL]" in lines["homography"] and "missing: no [camera] table" in lines["homography"]
    assert sum("[PASS]" in line for line in lines.values()) == 6, out
    assert out.rstrip().endswith("FAILED: homography")


# -- the rig config ----------------------------------------------------------------------
def test_the_shipped_example_config_is_valid():
    rig = RigConfig.load(REPO / "deploy" / "rig.example.toml")
    assert rig.transport.kind == "fdcanusb" and rig.transport.path == "/dev/fdcanusb"
    assert (rig.motor.torque_limit, rig.motor.velocity_limit) == (1.0, 50.0)
    assert rig.camera_source.kind == "picamera2" and rig.calibration is None
    assert rig.model == {"d1": 0.1705, "r1": 0.0173, "r2": 0.010, "m2": 0.0327}
    assert rig.params() == Params.thesis()  # Table 2.1's values, I2 = 2/5 m2 r2^2 included
    with pytest.raises(ValueError, match=r"camera: .* no \[camera\] calibration"):
        build_hardware_rig(rig)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[limits]\ntorque = 7.0\n", r"limits\.torque: must be > 0 and <= 5 N m, got 7\.0"),
        ("[limits]\nangle_min = 1.0\nangle_max = 0.5\n", r"limits\.angle_min: must be below"),
        ("[limits]\nspeed = 1.0\n", r"limits: unknown key\(s\) \['speed'\]"),
        ("[motor]\ntorque_limit = 1.0\n[limits]\ntorque = 2.0\n", r"limits\.torque: 2\.0 differs"),
        ("[motor]\ncontroller_id = 0\n", r"motor\.controller_id: must be >= 1 and <= 126"),
        ("[motor]\nzero = 0.1\n", r"motor: unknown field\(s\) \['zero'\]"),
        ("[detector]\nthreshold = -1.0\n", r"detector\.threshold: must be > 0 and <= 2550"),
        ("[detector]\ngain = 1.0\n", r"detector: unknown key\(s\) \['gain'\]"),
        ("[transport]\nkind = 'usb'\n", r"transport\.kind: must be 'fdcanusb' or 'pythoncan'"),
        ("[camera_source]\nkind = 'usb'\n", r"camera_source\.kind: must be one of picamera2"),
        ("[camera_source]\nfps = 500.0\n", r"camera_source\.fps: must be a number in 1\.\.200"),
        ("[camera_source]\nkind = 'video'\n", r"camera_source\.path: a video source needs"),
        ("[camera]\ndate = '2026-01-01'\n", r"camera\.H: missing"),
        ("[identification]\nI1 = -1.0\nb1 = 0.001\n", r"identification\.I1: must be > 0"),
        ("[identification]\nb1 = 0.001\n", r"identification\.I1: missing"),
        ("[model]\nd1 = -1.0\n", r"model\.d1: must be > 0 and <= inf, got -1\.0"),
        ("[model]\nrestitution = 1.5\n", r"model\.restitution: must be >= 0 and <= 1, got 1\.5"),
        ("[model]\nr2 = '10 mm'\n", r"model\.r2: expected a number, got '10 mm'"),
        ("[model]\nr2 = 1e300\n", r"model\.I2: must be finite, got inf \(I2 = 2/5 m2 r2\^2"),
        ("[model]\nI1 = 0.001\n", r"model\.I1: set by \[identification\] \(flyingball identify"),
        ("[model]\nb1 = 0.001\n", r"model\.b1: set by \[identification\]"),
        ("[model]\ntorque_limit = 0.5\n", r"model\.torque_limit: set by \[limits\] \(torque\)"),
        ("[motr]\nx = 1\n", r"unknown table\(s\) \['motr'\]"),
        ("limits = 3\n", r"limits: must be a table"),
        ("[motor\n", r"not valid TOML"),
    ],
)
def test_bad_config_values_name_the_table_field_and_range(tmp_path, text, message):
    config = tmp_path / "rig.toml"
    config.write_text(text)
    with pytest.raises(ValueError, match=message):
        RigConfig.load(config)


MODEL = "[model]\nd1 = 0.172\nr1 = 0.0171\nr2 = 0.0095\nm2 = 0.0301\nb2 = 8.0e-5\n"


def test_the_model_table_is_applied_then_identification_and_the_torque_limit(tmp_path):
    config = tmp_path / "rig.toml"
    ident = "[identification]\nI1 = 9.1e-4\nb1 = 4.2e-4\n"
    config.write_text(MODEL + ident + "[limits]\ntorque = 0.5\n")
    rig = RigConfig.load(config)
    assert rig.model == {"d1": 0.172, "r1": 0.0171, "r2": 0.0095, "m2": 0.0301, "b2": 8.0e-5}
    params, thesis = rig.params(), Params.thesis()
    assert (params.d1, params.r1, params.r2, params.m2, params.b2) == (
        0.172, 0.0171, 0.0095, 0.0301, 8.0e-5,
    )  # fmt: skip
    assert math.isclose(params.I2, 0.4 * 0.0301 * 0.0095**2, rel_tol=1e-12)  # this ball's
    assert (params.I1, params.b1, params.torque_limit) == (9.1e-4, 4.2e-4, 0.5)
    assert (params.l1, params.h12) == (thesis.l1, thesis.h12)  # the rest: Table 2.1's
    config.write_text(MODEL + "I2 = 1.0e-6\n")  # a hollow ball: its own I2
    assert RigConfig.load(config).params().I2 == 1.0e-6
    config.write_text("[model]\nd1 = 0.172\n")  # no ball measured: the thesis's I2 stays
    assert RigConfig.load(config).params().I2 == thesis.I2
    config.write_text(MOTOR)
    assert RigConfig.load(config).model == {}


def test_an_unknown_model_key_lists_the_valid_ones(tmp_path):
    config = tmp_path / "rig.toml"
    config.write_text("[model]\nd2 = 0.17\nradius = 0.01\n")
    with pytest.raises(ValueError) as exc:
        RigConfig.load(config)
    message = str(exc.value)
    assert "model: unknown key(s) ['d2', 'radius']; known: [" in message
    known = ast.literal_eval(message[message.index("known: ") + 7 :])  # the printed list
    assert set(known) == set(Params.thesis().to_dict()) - {"I1", "b1", "torque_limit"}


def test_the_model_table_survives_the_tools_rewrites(tmp_path, monkeypatch):
    """calibrate, identify --save and MotorConfig.save rewrite the file from its content."""
    from server.rig.identify import IdentificationResult, ModelCheck

    config = tmp_path / "rig.toml"
    config.write_text(MOTOR + MODEL)
    before = RigConfig.load(config).params()
    monkeypatch.setattr("builtins.input", lambda p: "")
    argv = ["calibrate", "--config", str(config), "--camera", "sim", "--samples", "5"]
    assert main(argv) == 0
    RigConfig.load(config).motor.replace(zero_offset=0.5).save(config)
    t = np.array([0.0, 1.0])
    IdentificationResult(9.1e-4, 4.2e-4, ModelCheck(0.01, 0.999, t, t, t, t)).save(config, "test")
    rig = RigConfig.load(config)
    assert rig.calibration is not None and rig.motor.zero_offset == 0.5
    assert rig.model == tomllib.loads(MODEL)["model"]
    assert rig.params() == before.replace(I1=9.1e-4, b1=4.2e-4)


def test_cli_reports_a_bad_or_missing_config(tmp_path, capsys):
    config = tmp_path / "rig.toml"
    config.write_text("[limits]\nvelocity = 0.0\n")
    assert main(["check-rig", "--rig", str(config)]) == 2
    assert "limits.velocity: must be > 0" in capsys.readouterr().err
    assert main(["check-rig", "--rig", str(tmp_path / "none.toml")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_build_hardware_rig_wires_motor_camera_detector_and_homography(tmp_path, monkeypatch):
    """The configured rig against the emulated controller and a replayed video of the ball."""
    import uuid

    import cv2

    from server.rig import config as config_module
    from server.rig.calibration import calibrate, marker_world_points, save_calibration
    from server.rig.moteus_emu import EmulatedMoteus
    from sim.plant import Plant
    from sim.render import camera_frame

    ball = (0.031, 0.0)
    video = tmp_path / "ball.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (480, 480))
    for _ in range(10):
        writer.write(cv2.cvtColor(camera_frame(0.0, ball), cv2.COLOR_RGB2BGR))
    writer.release()
    config = tmp_path / "rig.toml"
    config.write_text(
        f"[motor]\nzero_offset = 0.5\nreply_timeout = 0.5\n\n"
        f"[camera_source]\nkind = 'video'\npath = '{video}'\nspeed = 1.0\n"
    )
    u, v = CameraModel.default().world_to_pixel(*marker_world_points().T)
    save_calibration(config, calibrate(np.column_stack((u, v))))
    plant = Plant(x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.031, "d_dot": 0.0})
    emu = EmulatedMoteus(f"emu-{uuid.uuid4().hex}", plant, zero_offset=0.5)
    monkeypatch.setattr(config_module, "make_transport", lambda kind, **kw: emu.make_transport())
    rig = build_hardware_rig(config)
    try:
        reading = rig.read(0.0)
        for _ in range(200):  # until the camera thread has delivered a frame
            if reading.camera is not None:
                break
            time_module.sleep(0.01)
            reading = rig.read(0.0)
    finally:
        rig.close()
        emu.close()
    assert reading.motor_ok and abs(reading.theta) < 1e-6  # zero_offset applied
    cam = reading.camera
    assert cam.found
    assert math.hypot(cam.x - ball[0], cam.y - ball[1]) < 5e-4  # through JPEG and H
    assert rig.motor.fault == "closed"  # close() released the driver too


def test_check_rig_on_a_config_without_hardware_names_every_missing_part(tmp_path, capsys):
    config = tmp_path / "rig.toml"
    config.write_text(
        f"[transport]\npath = '{tmp_path / 'no-fdcanusb'}'\n\n"
        f"[camera_source]\nkind = 'video'\npath = '{tmp_path / 'none.avi'}'\n"
    )
    assert main(["check-rig", "--rig", str(config), "--frames", "5"]) == 1
    lines = _lines(capsys.readouterr().out)
    assert len(lines) == 7 and all("[FAIL]" in line for line in lines.values())
    assert "not run: the motor is unreachable" in lines["loop delay"]
    assert "cannot open the fdcanusb transport" in lines["motor reachable"]
    assert "no-fdcanusb" in lines["motor reachable"]
    assert "VideoFileSource path: no such file" in lines["detection rate"]
    assert "not run: the motor is unreachable" in lines["encoder moves"]
    assert main(["identify", "--rig", str(config), "--yes"]) == 1
    assert "cannot open the fdcanusb transport" in capsys.readouterr().out
