"""The Rig contract's command limits (issue 13, defect 2): what the motor refuses, the
simulation refuses too, in the same words, when the gains are applied or the preset is
activated, and a command that would still break a limit stops the beam instead of
ending the loop.

Before the limits joined the contract, position mode with gains the controller could
not hold ran on the simulated rig and, on the emulated one (the real moteus driver),
raised ``ValueError`` out of the tick at the first command.
"""

from __future__ import annotations

from pathlib import Path

import moteus
import pytest

from server.commands import CommandError
from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import load_presets
from server.rig.emulated import build_emulated_rig
from server.rig.moteus_emu import REPLY_TIMEOUT
from server.rig.motor_config import MotorConfig
from server.rig_io import MotorCommand
from sim.params import Params
from tests.conftest import TEACHER_PASSWORD

PARAMS = Params.thesis()
EXERCISES = Path(__file__).resolve().parents[1] / "lab_exercises"
#: angle_kp 100 1/s makes position mode's kp = 100 x 0.136 = 13.6 N m/rad, beyond the
#: 6.37 N m/rad of servo.pid_position.kp = 40 N m/rev (the config docs/motor.md sets)
STIFF = {"position_mode": True, "angle_kp": 100.0}
REFUSAL = (
    "gains.position_mode: this rig's motor cannot run these gains in position mode: kp "
    "must be within [0, 6.366] N m/rad (servo.pid_position.kp = 40 N m/rev), got 13.6"
)


@pytest.fixture(params=["sim", "emulated"])
def core(request):
    preset = find_preset("thesis-pid")
    if request.param == "sim":
        lab = LabCore(preset, rig="sim", params=PARAMS)
    else:
        rig = build_emulated_rig(
            PARAMS, motor_config=MotorConfig(torque_limit=PARAMS.torque_limit,
                                             reply_timeout=REPLY_TIMEOUT),
        )  # fmt: skip
        lab = LabCore(preset, rig=rig, params=PARAMS)
    yield lab
    lab.close()


def test_gains_the_motor_cannot_run_are_refused_on_every_rig_in_the_same_words(core):
    run_virtual(core, 0.5)
    with pytest.raises(CommandError) as refused:
        core.apply({"type": "gains", "values": STIFF, "teacher": True})
    assert refused.value.field == "gains.position_mode"
    assert str(refused.value).startswith(REFUSAL)
    assert "angle_kp x rate_kp" in str(refused.value)
    assert not core.supervisor.gains["position_mode"]  # nothing changed
    run_virtual(core, 0.5)  # the loop goes on balancing
    assert core.safety["ok"] and core.supervisor.mode.value == "balance"


def test_position_mode_with_the_default_gains_balances_on_every_rig(core):
    """The default cascade in position mode (kp 4.1 N m/rad) fits the documented
    controller config, and the motor's own position loop balances the ball."""
    core.apply({"type": "gains", "values": {"position_mode": True}, "teacher": True})
    samples = []
    run_virtual(core, 4.0, samples.append)
    assert core.safety["ok"] and samples[-1]["mode"] == "balance"
    assert abs(samples[-1]["d_measured"] - samples[-1]["d_ref"]) < 0.01


def test_a_preset_the_rig_cannot_run_is_refused_at_activation_naming_the_field(core):
    preset = find_preset("thesis-pid").to_dict()
    for name, value in STIFF.items():
        preset["gains"][name]["value"] = value
    before = core.supervisor
    with pytest.raises(CommandError) as refused:
        core.apply({"type": "preset", "preset": {**preset, "name": "stiff"}})
    assert refused.value.field == "gains.position_mode"
    assert str(refused.value).startswith(REFUSAL)
    assert core.preset.name == "thesis-pid" and core.supervisor is before


def test_a_controller_configured_softer_refuses_the_default_gains_with_its_own_limit():
    """A rig whose controller keeps moteus's servo.pid_position.kp = 10 N m/rev: the
    default position-mode kp is refused with that controller's 1.59 N m/rad."""
    config = MotorConfig(moteus_kp=10.0, moteus_kd=1.0, reply_timeout=REPLY_TIMEOUT)
    lab = LabCore(
        find_preset("thesis-pid"), rig=build_emulated_rig(PARAMS, motor_config=config),
        params=PARAMS,
    )  # fmt: skip
    try:
        limit = r"kp must be within \[0, 1\.592\] N m/rad \(servo\.pid_position\.kp = 10 N m/rev\)"
        with pytest.raises(CommandError, match=limit):
            lab.apply({"type": "gains", "values": {"position_mode": True}, "teacher": True})
    finally:
        lab.close()


def test_a_command_beyond_the_limits_stops_the_beam_and_the_loop_goes_on(core):
    """A behaviour's command the motor would refuse (a position target beyond the beam's
    angle limit): the tick trips a STOP that says why; it never raises."""
    run_virtual(core, 0.2)
    step = core.supervisor.step

    def beyond(r):
        tk = step(r)
        return type(tk)(MotorCommand(position=5.0, kp=1.0), tk.action, tk.estimate,
                        tk.theta_ref, tk.mode)  # fmt: skip

    core.supervisor.step = beyond
    sample = core.tick(0.2)
    assert not core.safety["ok"]
    assert "MotorCommand.position: must be within [-3.5, 3.5] rad, got 5.0" in core.safety["reason"]
    assert sample["mode"] == "balance" and core.supervisor.mode.value == "stop"
    core.supervisor.step = step
    run_virtual(core, 0.1)  # ticks go on, the motor off
    if core.rig.kind == "emulated":
        assert core.rig.emulator.mode == moteus.Mode.STOPPED


def test_through_the_api_the_refusal_is_a_422_naming_the_field_and_the_beam_keeps_balancing(
    emulated_server,
):
    """The page's Apply on ``flyingball serve --rig emulated``: the teacher's stiff
    position-mode gains are refused with the motor's limit; the loop never tripped."""
    with emulated_server.client() as http:
        token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
        teacher = {"Authorization": f"Bearer {token}"}
        r = http.put("/api/gains", json=STIFF, headers=teacher)
        assert r.status_code == 422 and r.json()["field"] == "gains.position_mode"
        assert REFUSAL in r.json()["message"]
        state = http.get("/api/state").json()
        assert state["loop_running"] and state["safety"]["ok"]
        assert not [e for e in http.get("/api/events").json() if e["kind"] == "safety"]


@pytest.mark.parametrize("name", sorted(load_presets(EXERCISES)[0]))
def test_every_shipped_preset_runs_in_position_mode_with_its_own_gains(name):
    """A student who turns the "Motor position mode" switch on in any exercise is not
    refused: the documented controller config (kp 40, kd 20 N m/rev) holds every shipped
    preset's cascade (moteus's kd_scale <= kp_scale included)."""
    preset = load_presets(EXERCISES)[0][name]
    if "position_mode" not in preset.gains:
        pytest.skip(f"{name}: its pipeline has no position mode")
    lab = LabCore(preset, rig="sim", params=PARAMS)
    try:
        lab.apply({"type": "gains", "values": {"position_mode": True}, "teacher": True})
        assert lab.supervisor.gains["position_mode"] is True
    finally:
        lab.close()
