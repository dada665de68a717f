"""The sensor model and SimRig's timing contract, on the virtual clock."""

import math

import numpy as np
import pytest

from server.rig.simrig import SimRig
from server.rig_io import MotorCommand
from sim.camera import CameraModel
from sim.sensors import Actuator, CameraSensor, SensorSettings


def test_frames_arrive_after_latency_with_capture_time():
    cam = CameraSensor(
        SensorSettings(frame_period=0.03, latency=0.05, noise=0.0), np.random.default_rng(0)
    )
    for k in range(10):
        t = k * 0.01
        if cam.due(t):
            cam.capture(t, (0.01 * k, 0.02))
    assert cam.read(0.049) is None
    f = cam.read(0.05)
    assert f.seq == 0 and f.t_capture == 0.0 and f.t_available == pytest.approx(0.05)
    f = cam.read(0.0899)
    assert f.seq == 1 and f.t_capture == pytest.approx(0.03)
    assert f.x == pytest.approx(0.03, abs=1e-4)  # quantized to 0.1 px = 0.067 mm


def test_noise_quantization_and_drops():
    s = SensorSettings(noise=0.0005, drop_rate=0.25, quantization=0.5)
    cam = CameraSensor(s, np.random.default_rng(1))
    xs, arrived = [], 0
    for k in range(4000):
        cam.capture(k * 0.03, (0.0, 0.02))
        f = cam.read(k * 0.03 + 0.03)
        if f is not None and f.seq == k:
            arrived += 1
            xs.append(f.x)
            assert (f.u / 0.5) == pytest.approx(round(f.u / 0.5), abs=1e-9)
    assert arrived / 4000 == pytest.approx(0.75, abs=0.03)
    assert np.std(xs) == pytest.approx(0.0005, rel=0.1)


def test_no_ball_and_out_of_view_are_not_found():
    cam = CameraSensor(SensorSettings(latency=0.0), np.random.default_rng(0), CameraModel.default())
    cam.capture(0.0, None)
    assert cam.read(0.0).found is False
    cam.capture(0.03, (1.0, 0.0))  # far outside the 480 px view
    f = cam.read(0.03)
    assert f.found is False and math.isnan(f.x)


def test_bad_settings_name_the_field():
    with pytest.raises(ValueError, match=r"sensor.latency: must be within \[0, 1\]"):
        SensorSettings(latency=2.0)
    with pytest.raises(ValueError, match=r"sensor\.noise"):
        SensorSettings(noise=float("nan"))


def test_position_mode_actuator_limits():
    act = Actuator(SensorSettings(command_latency=0.0, torque_limit=0.5))
    act.command(0.0, MotorCommand(position=0.1, kp=2.0, kd=0.1, torque=0.01))
    assert act.torque(0.0, 0.0, 0.0) == pytest.approx(0.21)
    assert act.torque(0.0, 0.0, -10.0) == 0.5
    act.command(0.0, MotorCommand(stop=True))
    assert act.torque(0.0, 0.0, 0.0) == 0.0


def test_command_at_tick_k_shows_in_encoder_at_tick_k_plus_1():
    """The timing contract of server.rig.base."""
    rig = SimRig(
        settings=SensorSettings(command_latency=0.0005),
        x0={"contact": "lost", "theta": 0.0, "theta_dot": 0.0},
    )
    dt = 0.005
    r0 = rig.read(0.0)
    rig.command(MotorCommand(torque=0.05))
    assert rig.read(0.0).theta_dot == r0.theta_dot == 0.0
    rig.advance(dt)
    r1 = rig.read(dt)
    inertia = rig.params.I1
    # the torque acts from the command latency on: about 0.05 / I1 * (dt - 0.5 ms)
    assert r1.theta_dot == pytest.approx(0.05 / inertia * (dt - 0.0005), rel=0.01)


def test_camera_frames_sample_the_ball_at_capture_time():
    rig = SimRig(
        settings=SensorSettings(noise=0.0, quantization=0.0, latency=0.03),
        seed=3,
        x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.03, "d_dot": 0.0},
    )
    truth = {}
    for k in range(40):
        t = k * 0.005
        truth[round(t, 6)] = rig.truth().x
        rig.command(MotorCommand(torque=0.0))
        rig.advance(t + 0.005)
    f = rig.read(0.2).camera
    assert f.t_available == pytest.approx(f.t_capture + 0.03)
    assert f.x == pytest.approx(truth[round(f.t_capture, 6)], abs=1e-12)


def test_the_rigs_physics_steps_agree_with_millisecond_steps_in_closed_loop():
    """SimRig's 2.5 ms RK4 steps (compiled) against 1 ms steps: a thesis-pid run from
    the lab (noise, latency, the 0 -> 50 mm step) stays within 1e-4 mm and 1e-6 rad."""
    from server.headless import find_preset
    from server.lab import LabCore
    from server.loop import run_virtual
    from server.rigs import initial_state

    preset = find_preset("thesis-pid")
    runs = []
    for step in (1e-3, 2.5e-3):
        rig = SimRig(seed=3, x0=initial_state(preset), physics_step=step)
        core = LabCore(preset, rig=rig)
        out: list[tuple[float, float]] = []
        run_virtual(core, 8.0, on_sample=lambda s, out=out: out.append((s["d"], s["theta"])))
        runs.append(np.array(out))
    d_error, theta_error = np.abs(runs[0] - runs[1]).max(axis=0)
    assert d_error < 1e-7 and theta_error < 1e-6
    assert np.ptp(runs[0][:, 0]) > 0.04  # the ball moved: the step to 50 mm was taken


def test_a_reset_discards_the_frames_of_the_world_before_it():
    """A reset teleports the simulated world: frames exposed before it (still in transit
    for the camera's latency) would show a ball that is no longer there, so the next frame
    read is one exposed after the reset."""
    rig = SimRig(seed=0)
    rig.reset({"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.06, "d_dot": 0.0})
    period = 0.005

    def tick(k: int):
        rig.command(MotorCommand(position=0.0, kp=2.0, kd=0.1))  # the beam held level
        rig.advance(k * period)
        return rig.read(k * period).camera

    for k in range(40):  # 0.2 s: frames of the ball at 60 mm arrive
        frame = tick(k)
    assert frame.x == pytest.approx(0.06, abs=2e-3)
    rig.reset({"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": -0.04, "d_dot": 0.0})
    t_reset, first = rig.t, None
    for k in range(40, 80):
        frame = tick(k)
        assert frame is None or frame.t_capture >= t_reset - 1e-12
        first = first or frame
    assert first is not None and first.x == pytest.approx(-0.04, abs=2e-3)
