"""The moteus driver: SI <-> moteus translation, and the real moteus library talking to the
emulated controller over python-can's virtual bus."""

from __future__ import annotations

import math
import time
import uuid

import moteus
import numpy as np
import pytest

from server.rig.base import RigFault
from server.rig.moteus_emu import REPLY_TIMEOUT, EmulatedMoteus, lost_beam_plant
from server.rig.motor import (
    MoteusMotor,
    MotorConfig,
    MotorFault,
    MotorState,
    SyncMoteusMotor,
    calibrate_zero,
    fault_name,
    mode_name,
)
from server.rig_io import MotorCommand
from server.tomlio import read_table

R = moteus.Register
DT = 0.005


@pytest.fixture
def pair(request):
    """(emulator, driver) on a fresh virtual channel; ``request.param`` = (config, emu kw)."""
    cfg, emu_kw = getattr(request, "param", (MotorConfig(reply_timeout=REPLY_TIMEOUT), {}))
    emu = EmulatedMoteus(f"emu-{uuid.uuid4().hex}", lost_beam_plant(), **emu_kw)
    motor = SyncMoteusMotor(cfg, emu.make_transport)
    yield emu, motor
    motor.close()
    emu.close()


FREE_SPIN = MotorConfig(angle_min=-1e4, angle_max=1e4, reply_timeout=REPLY_TIMEOUT)


@pytest.mark.parametrize("pair", [(FREE_SPIN, {})], indirect=True)
def test_torque_mode_moves_the_beam_as_the_plant_does(pair):
    emu, motor = pair
    ref = lost_beam_plant()
    torques = 0.04 * np.sign(np.sin(np.arange(300) * DT * 2 * math.pi / 0.5))
    for tau in torques:
        state = motor.cycle(MotorCommand(torque=float(tau)))
        assert state.theta == pytest.approx(ref.th, abs=1e-5)  # float32 on the wire
        assert state.theta_dot == pytest.approx(ref.thd, abs=1e-5)
        emu.advance(DT)
        ref.step(float(np.float32(tau)), DT)  # the frame carries the torque as float32
    assert abs(ref.thd) > 1.0  # the beam really moved
    assert emu.plant.th == pytest.approx(ref.th, abs=1e-9)
    assert emu.plant.thd == pytest.approx(ref.thd, abs=1e-9)


def test_torque_mode_frame_decodes_to_the_command():
    cfg = MotorConfig(
        watchdog_timeout=0.04, torque_limit=0.3, direction=-1, reply_timeout=REPLY_TIMEOUT
    )
    emu = EmulatedMoteus(f"emu-{uuid.uuid4().hex}")
    motor = SyncMoteusMotor(cfg, emu.make_transport)
    try:
        motor.cycle(MotorCommand(torque=0.02))
        frame = emu.received[-1]
        parsed = moteus.parse_registers(bytes(frame.data))
        c = parsed.command
        assert frame.arbitration_id == 0x8000 | 1  # reply wanted, from host 0 to id 1
        assert c[R.MODE] == moteus.Mode.POSITION
        assert math.isnan(c[R.COMMAND_POSITION])
        assert c[R.COMMAND_KP_SCALE] == 0.0 and c[R.COMMAND_KD_SCALE] == 0.0
        assert c[R.COMMAND_FEEDFORWARD_TORQUE] == pytest.approx(-0.02, rel=1e-6)  # direction
        assert c[R.COMMAND_POSITION_MAX_TORQUE] == pytest.approx(0.3, rel=1e-6)
        assert c[R.COMMAND_TIMEOUT] == pytest.approx(0.04, rel=1e-6)
        queried = {reg for reg, _ in parsed.query}
        assert {R.MODE, R.POSITION, R.VELOCITY, R.TORQUE, R.FAULT, R.TEMPERATURE} <= queried
        # an over-limit torque is clipped to the configured limit
        motor.cycle(MotorCommand(torque=2.0))
        c = moteus.parse_registers(bytes(emu.received[-1].data)).command
        assert c[R.COMMAND_FEEDFORWARD_TORQUE] == pytest.approx(-0.3, rel=1e-6)
    finally:
        motor.close()
        emu.close()


def test_reply_frame_format_follows_the_firmware():
    emu = EmulatedMoteus(f"emu-{uuid.uuid4().hex}", temperature=40.5)
    try:
        emu.plant.reset({"contact": "lost", "theta": 0.25, "theta_dot": -1.5})
        ctrl = moteus.Controller(id=1, transport=None)
        cmd = ctrl.make_query()
        import can

        msg = can.Message(arbitration_id=0x8001, data=cmd.data, is_extended_id=True, is_fd=True)
        reply = emu.handle(msg)
        assert reply.arbitration_id == 0x0100  # source 1 << 8 | destination 0
        assert len(reply.data) in (12, 16, 20, 24, 32, 48, 64)
        parsed = moteus.parse_registers(bytes(reply.data))
        used = sum(1 for _ in bytes(reply.data).rstrip(b"\x50"))
        assert set(bytes(reply.data)[used:]) <= {0x50}  # padding
        r = parsed.response
        assert r[R.POSITION] == pytest.approx(0.25 / (2 * math.pi), rel=1e-6)
        assert r[R.VELOCITY] == pytest.approx(-1.5 / (2 * math.pi), rel=1e-6)
        assert r[R.MODE] == moteus.Mode.STOPPED and r[R.FAULT] == 0
        assert r[R.TEMPERATURE] == pytest.approx(40.0)  # default query: int8, 1 deg C
    finally:
        emu.close()


POSITION_CFG = MotorConfig(direction=-1, zero_offset=1.0, reply_timeout=REPLY_TIMEOUT)


@pytest.mark.parametrize(
    "pair", [(POSITION_CFG, {"direction": -1, "zero_offset": 1.0})], indirect=True
)
def test_position_mode_holds_a_target_angle(pair):
    emu, motor = pair
    cmd = MotorCommand(position=0.5, kp=1.0, kd=0.05, max_torque=0.5)
    for _ in range(400):  # 2 s
        state = motor.cycle(cmd)
        emu.advance(DT)
    assert state.theta == pytest.approx(0.5, abs=1e-3)
    assert abs(state.theta_dot) < 1e-2
    assert emu.plant.th == pytest.approx(0.5, abs=1e-3)  # the plant's own beam angle
    c = moteus.parse_registers(bytes(emu.received[-1].data)).command
    kp_max, kd_max = POSITION_CFG.kp_max, POSITION_CFG.kd_max
    assert c[R.COMMAND_POSITION] == pytest.approx((1.0 - 0.5) / (2 * math.pi), rel=1e-6)
    assert c[R.COMMAND_KP_SCALE] == pytest.approx(1.0 / kp_max, rel=1e-6)
    assert c[R.COMMAND_KD_SCALE] == pytest.approx(0.05 / kd_max, rel=1e-6)


def test_injected_fault_stops_and_names_the_fault(pair):
    emu, motor = pair
    motor.cycle(MotorCommand(torque=0.01))
    emu.inject_fault(33)
    with pytest.raises(RigFault, match="fault 33: motor driver fault") as info:
        motor.cycle(MotorCommand(torque=0.01))
    assert isinstance(info.value, MotorFault)
    assert info.value.state.fault == 33 and info.value.state.mode == moteus.Mode.FAULT
    assert emu.mode == moteus.Mode.STOPPED  # the driver sent a stop
    with pytest.raises(MotorFault, match="motor stopped: fault 33"):
        motor.cycle(MotorCommand(torque=0.01))  # latched until the operator clears it
    motor.clear_fault()
    assert motor.cycle(MotorCommand(torque=0.01)).ok
    assert fault_name(40) == "under voltage"


def test_watchdog_timeout_latches_and_is_reported(pair):
    emu, motor = pair
    for _ in range(20):
        motor.cycle(MotorCommand(torque=0.03))
        emu.advance(DT)
    speed = abs(emu.plant.thd)
    emu.advance(motor.config.watchdog_timeout + 0.1)  # the loop went quiet
    assert emu.mode == moteus.Mode.TIMEOUT
    assert abs(emu.plant.thd) < speed  # timeout mode damps the beam
    with pytest.raises(MotorFault, match=r"timeout \(mode 11\)"):
        motor.cycle(MotorCommand(torque=0.03))
    assert emu.mode == moteus.Mode.STOPPED


@pytest.mark.parametrize("pair", [(MotorConfig(reply_timeout=0.02), {})], indirect=True)
def test_can_timeout_raises_a_clear_error(pair):
    emu, motor = pair
    motor.cycle(MotorCommand(torque=0.0))
    emu.drop_replies(1)
    with pytest.raises(MotorFault, match="CAN timeout: no reply from moteus id 1 within 20 ms"):
        motor.cycle(MotorCommand(torque=0.01))
    for _ in range(200):  # the stop needs no reply; let the emulator thread take it
        if emu.mode == moteus.Mode.STOPPED:
            break
        time.sleep(0.005)
    assert emu.mode == moteus.Mode.STOPPED  # the best-effort stop still reached it
    motor.clear_fault()
    assert motor.cycle(MotorCommand(torque=0.0)).ok
    emu.silent = True
    with pytest.raises(MotorFault, match="CAN timeout"):
        motor.cycle(MotorCommand(torque=0.0))


@pytest.mark.parametrize(
    "pair", [(MotorConfig(angle_max=0.2, reply_timeout=REPLY_TIMEOUT), {})], indirect=True
)
def test_angle_limit_trips_a_stop(pair):
    emu, motor = pair
    with pytest.raises(MotorFault, match=r"beam angle 0\.\d+ rad outside the limits"):
        for _ in range(400):
            motor.cycle(MotorCommand(torque=0.05))
            emu.advance(DT)
    assert emu.mode == moteus.Mode.STOPPED


def test_zero_and_direction_calibration_through_the_emulator(tmp_path):
    emu = EmulatedMoteus(f"emu-{uuid.uuid4().hex}", direction=-1, zero_offset=1.234)
    motor = SyncMoteusMotor(MotorConfig(reply_timeout=REPLY_TIMEOUT), emu.make_transport)
    try:
        level = [motor.stop().raw_position for _ in range(3)]
        emu.plant.reset({"contact": "lost", "theta": 0.6, "theta_dot": 0.0})
        turned = [motor.stop().raw_position for _ in range(3)]
    finally:
        motor.close()
        emu.close()
    zero, direction = calibrate_zero(level, turned)
    assert zero == pytest.approx(1.234, abs=1e-5) and direction == -1
    path = tmp_path / "rig.toml"
    path.write_text("[camera]\nexposure_us = 5000\n\n[motor]\nzero_offset = 9.0\n")
    MotorConfig().replace(zero_offset=zero, direction=direction).save(path)
    loaded = MotorConfig.load(path)
    assert loaded.zero_offset == zero and loaded.direction == -1
    assert read_table(path, "camera") == {"exposure_us": 5000}  # other tables kept
    with pytest.raises(ValueError, match=r"turned by at least 0\.2 rad"):
        calibrate_zero(level, level)


# -- configuration and command translation (no bus) --


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("controller_id", 0, r"controller_id: must be >= 1 and <= 126"),
        ("direction", 0, r"direction: must be \+1 or -1"),
        ("torque_limit", -0.1, r"torque_limit: must be > 0 and <= 5 N m"),
        ("watchdog_timeout", math.nan, r"watchdog_timeout: must be > 0 and <= 10 s"),
        ("moteus_kp", 0.0, r"moteus_kp: must be > 0"),
        ("angle_min", 5.0, r"angle_min: must be below angle_max"),
    ],
)
def test_bad_config_names_the_field_and_range(field, value, message):
    with pytest.raises(ValueError, match=message):
        MotorConfig().replace(**{field: value})


def test_unknown_config_key_is_rejected():
    with pytest.raises(ValueError, match="unknown field"):
        MotorConfig.from_dict({"torque_lim": 1.0})


class _NoBus:
    """Stands in for a transport: make_command does no I/O."""


def test_si_gains_become_kp_kd_scales():
    cfg = MotorConfig(moteus_kp=10.0, moteus_kd=1.0, zero_offset=0.5, direction=1)
    motor = MoteusMotor(_NoBus(), cfg)
    cmd = motor.make_command(MotorCommand(position=0.25, velocity=1.0, kp=0.8, kd=0.05))
    c = moteus.parse_registers(cmd.data).command
    R = moteus.Register
    assert c[R.COMMAND_KP_SCALE] == pytest.approx(0.8 * 2 * math.pi / 10.0, rel=1e-6)
    assert c[R.COMMAND_KD_SCALE] == pytest.approx(0.05 * 2 * math.pi / 1.0, rel=1e-6)
    assert c[R.COMMAND_POSITION] == pytest.approx(0.75 / (2 * math.pi), rel=1e-6)
    assert c[R.COMMAND_VELOCITY] == pytest.approx(1.0 / (2 * math.pi), rel=1e-6)
    stop = moteus.parse_registers(motor.make_command(MotorCommand(stop=True)).data)
    assert stop.command == {R.MODE: moteus.Mode.STOPPED}


@pytest.mark.parametrize(
    ("cmd", "message"),
    [
        (MotorCommand(position=0.0, kp=7.0), r"kp: must be within \[0, 6.366\] N m/rad \(servo"),
        (MotorCommand(position=0.0, kp=0.1, kd=0.1), r"kd: moteus limits kd_scale to kp_scale"),
        (MotorCommand(position=4.0, kp=0.1), r"position: must be within \[-3.5, 3.5\]"),
        (MotorCommand(torque=math.inf), r"torque: must be finite"),
    ],
)
def test_bad_commands_raise_before_anything_is_sent(cmd, message):
    with pytest.raises(ValueError, match=message):
        MoteusMotor(_NoBus(), MotorConfig()).make_command(cmd)


def test_state_names_modes_and_faults():
    state = MotorState(0, 0, 0, mode=1, fault=40, temperature=30, voltage=9, raw_position=0)
    assert not state.ok and state.describe_fault() == "fault 40: under voltage"
    assert mode_name(11) == "timeout" and mode_name(10) == "position"
