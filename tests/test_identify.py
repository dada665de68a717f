"""System identification (chapter 4): recover the simulation's own I1 and b1."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from server.rig.identify import (
    MoteusIO,
    PlantIO,
    fit_motor_model,
    rectangular_waveform,
    run_identification,
    simulate_velocity,
)
from server.rig.moteus_emu import REPLY_TIMEOUT, EmulatedMoteus, lost_beam_plant
from server.rig.motor import MotorConfig, SyncMoteusMotor
from server.tomlio import read_table
from sim import Params

DT = 0.005


@pytest.mark.parametrize("params", [Params.thesis(), Params.identified()])
def test_recovers_the_simulation_parameters(params):
    result = run_identification(PlantIO(lost_beam_plant(params), DT), dt=DT)
    inertia = result.I1
    assert inertia == pytest.approx(params.I1, rel=0.02)
    assert result.b1 == pytest.approx(params.b1, rel=0.02)
    assert result.r_squared > 0.999
    assert np.max(np.abs(result.torque)) <= 0.05


def test_recovers_the_parameters_through_moteus_and_the_emulator(tmp_path):
    params = Params.identified()
    emu = EmulatedMoteus(f"emu-{uuid.uuid4().hex}", lost_beam_plant(params))
    free_spin = MotorConfig(
        angle_min=-1e4, angle_max=1e4, velocity_limit=500.0, reply_timeout=REPLY_TIMEOUT
    )
    motor = SyncMoteusMotor(free_spin, emu.make_transport)
    try:
        result = run_identification(MoteusIO(motor, DT, emu.advance), hold=0.6, dt=DT)
    finally:
        motor.close()
        emu.close()
    inertia = result.I1
    assert inertia == pytest.approx(params.I1, rel=0.02)
    assert result.b1 == pytest.approx(params.b1, rel=0.02)
    assert result.rms_error < 1e-3  # float32 on the wire, nothing else
    png = result.plot(tmp_path / "fig4_2.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    config = tmp_path / "rig.toml"
    config.write_text("[motor]\ncontroller_id = 1\n")
    result.save(config, source="emulated")
    stored = read_table(config, "identification")
    assert stored["I1"] == result.I1 and stored["b1"] == result.b1
    assert stored["source"] == "emulated"
    assert read_table(config, "motor") == {"controller_id": 1}


def test_fit_tolerates_velocity_noise():
    rng = np.random.default_rng(4)
    torque = np.append(rectangular_waveform(dt=DT), 0.0)
    t = np.arange(len(torque)) * DT
    clean = simulate_velocity(t, torque, 0.0, 8.86e-4, 15.893e-4)
    result = fit_motor_model(t, torque, clean + rng.normal(0.0, 0.2, len(t)))
    inertia = result.I1
    assert inertia == pytest.approx(8.86e-4, rel=0.02)
    assert result.b1 == pytest.approx(15.893e-4, rel=0.02)
    assert result.rms_error == pytest.approx(0.2, rel=0.1)


def test_waveform_respects_section_4_1_bounds():
    tau = rectangular_waveform((0.05, -0.05), hold=0.1, dt=0.01)
    assert tau.tolist() == [0.05] * 10 + [-0.05] * 10
    with pytest.raises(ValueError, match=r"levels: torques must be within \[-0.05, 0.05\] N m"):
        rectangular_waveform((0.06,))
    with pytest.raises(ValueError, match="hold: must be >= dt"):
        rectangular_waveform(hold=0.001, dt=0.01)


def test_plant_with_the_ball_is_refused():
    with pytest.raises(ValueError, match="without the ball"):
        PlantIO(lost_beam_plant().__class__(), DT)
