"""System identification (chapter 4): recover the simulation's own I1 and b1."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from server.rig.identify import (
    DEFAULT_LEVELS,
    MIN_MOVING_TORQUE,
    VALIDATION_LEVELS,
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
    assert np.max(np.abs(result.fit.torque)) <= 0.05
    # the second waveform, which the fit did not see, is explained as well
    assert result.check is not None and result.accepted
    assert result.check.r_squared > 0.999
    assert not np.array_equal(result.check.torque[:10], result.fit.torque[:10])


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
    assert result.check.rms_error < 1e-3 and result.check.r_squared > 0.9999
    png = result.plot(tmp_path / "fig4_2.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    config = tmp_path / "rig.toml"
    config.write_text("[motor]\ncontroller_id = 1\n")
    result.save(config, source="emulated")
    stored = read_table(config, "identification")
    assert stored["I1"] == result.I1 and stored["b1"] == result.b1
    assert stored["source"] == "emulated"
    assert stored["check_r_squared"] == result.check.r_squared
    assert stored["check_rms_velocity_error"] == result.check.rms_error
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


def test_torques_too_small_to_move_the_motor_are_left_out():
    """Section 4.2: 0.01 N m did not move the motor, so (4.2) cannot be fitted to it."""
    assert all(t == 0 or abs(t) >= MIN_MOVING_TORQUE for t in DEFAULT_LEVELS + VALIDATION_LEVELS)
    with pytest.raises(ValueError, match=r"levels: a torque must be 0 or at least 0.02 N m"):
        rectangular_waveform((0.03, 0.01))


class StickyBeamIO:
    """A beam with Coulomb friction and stiction: the torque is reduced by ``coulomb``
    against the motion, and a beam at rest stays at rest under a torque no larger than
    it (integrated in 0.5 ms steps). From call ``rub_from`` on, b1 is 3 times larger (a
    cable starts rubbing: what no fit to the first waveform can know)."""

    def __init__(self, params: Params, coulomb: float, rub_from: int | None = None) -> None:
        self.I1, self.b1, self.coulomb = params.I1, params.b1, coulomb
        self.rub_from = rub_from
        self.calls = 0
        self.t = self.w = 0.0

    def __call__(self, torque: float) -> tuple[float, float]:
        before = (self.t, self.w)
        self.calls += 1
        b1 = self.b1 * (3.0 if self.rub_from and self.calls > self.rub_from else 1.0)
        for _ in range(10):
            if self.w == 0.0 and abs(torque) <= self.coulomb:
                continue
            sign = np.sign(self.w) if self.w else np.sign(torque)
            w = self.w + DT / 10 * (torque - sign * self.coulomb - b1 * self.w) / self.I1
            self.w = 0.0 if self.w and np.sign(w) != np.sign(self.w) else w
        self.t += DT
        return before


@pytest.mark.parametrize("coulomb", [0.003, 0.012])
def test_coulomb_friction_and_stiction_are_identified_and_do_not_bias_b1(coulomb):
    """Fitted with (4.2) alone, a 0.006 N m friction moved b1 by +40 % and I1 by +5 %."""
    params = Params.identified()
    result = run_identification(StickyBeamIO(params, coulomb), hold=0.6, dt=DT)
    assert result.coulomb == pytest.approx(coulomb, rel=0.05)
    inertia = result.I1
    assert inertia == pytest.approx(params.I1, rel=0.01)
    assert result.b1 == pytest.approx(params.b1, rel=0.01)
    assert result.accepted and result.check.r_squared > 0.999
    assert f"Coulomb friction {coulomb:.4f} N m" in result.summary()


def test_the_check_on_a_second_waveform_rejects_a_model_that_does_not_explain_the_beam(
    tmp_path,
):
    params = Params.identified()
    fit_samples = len(DEFAULT_LEVELS) * round(0.6 / DT) + 1
    rubbing = StickyBeamIO(params, coulomb=0.005, rub_from=fit_samples)
    result = run_identification(rubbing, hold=0.6, dt=DT)
    assert result.r_squared > 0.999  # the fit itself looks perfect
    assert not result.accepted and result.check.r_squared < 0.98
    assert "FAILED" in result.summary()
    config = tmp_path / "rig.toml"
    config.write_text("[motor]\ncontroller_id = 1\n")
    with pytest.raises(
        ValueError, match=r"second waveform gave R\^2 = -?\d\.\d+ < 0.98; not stored"
    ):
        result.save(config, source="test")
    assert read_table(config, "identification") == {}
