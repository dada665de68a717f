"""Issue 16: the ball's friction b2 measured from the teacher's calibration page.

The measurement runs inside the lab's tick (LabCore on the virtual clock here), then
through the real server on a real port: on the simulated rig with a b2 the test set
(the lab's model keeps the thesis's, where the fit starts), and on the emulated rig
(real moteus library over the virtual CAN bus, rendered camera) to the rig config."""

from __future__ import annotations

import itertools

import pytest

from server.commands import CommandError
from server.lab import LabCore
from server.presets import Preset
from server.rig.ball_friction import fit_ball_friction
from server.rig.ball_friction_session import runs_from_lists
from server.rigs import make_rig
from sim.params import Params

TRUE_B2 = 1.3 * Params.thesis().b2  # the simulated rig's; the lab's model has the thesis's
TILTS = [0.08, -0.08]  # rad: two releases, both signs (the fastest the fit takes)
PRESET = {"name": "b2", "modes": ["hold", "balance"], "initial_mode": "hold"}


def sim_core(preset: dict, b2: float = TRUE_B2) -> LabCore:
    """The lab on a simulated rig whose ball has friction ``b2`` (a picklable factory)."""
    config = Preset.from_dict(preset)
    rig = make_rig("sim", config, Params.thesis().replace(b2=b2), compiled=False)
    return LabCore(config, rig=rig)


class Ticker:
    """LabCore ticked on the virtual clock."""

    def __init__(self, core: LabCore) -> None:
        self.core, self.k, self.samples = core, itertools.count(), []

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / self.core.period)):
            self.samples.append(self.core.tick(next(self.k) * self.core.period))

    def until(self, done, limit: float = 30.0) -> None:
        end = self.core.t + limit
        while not done() and self.core.t < end:
            self.run(0.1)
        assert done(), self.core.apply({"type": "ball_friction", "action": "status"})

    def b2(self, **command) -> dict:
        return self.core.apply({"type": "ball_friction", **command})


def test_the_lab_measures_b2_in_its_tick_and_refuses_other_commands_meanwhile():
    core = sim_core(PRESET)
    lab = Ticker(core)
    lab.run(0.1)
    status = lab.b2(action="start", tilts=TILTS)
    assert status["active"] and status["hands"] == "lab" and status["tilts"] == TILTS
    assert core.status()["measuring"] and core.supervisor.mode.value == "calibrate"
    for command in ({"type": "mode", "mode": "balance"}, {"type": "gains", "values": {}},
                    {"type": "reference", "d": 0.01}):  # fmt: skip
        with pytest.raises(CommandError, match="ball-friction measurement is in progress"):
            core.apply(command)
    with pytest.raises(CommandError, match="in progress"):
        core.apply({"type": "calibration", "action": "start"})
    lab.run(0.5)
    assert abs(core.rig.truth().theta - TILTS[0]) < 0.01  # the procedure holds the tilt
    lab.until(lambda: not core.status()["measuring"])
    status = lab.b2(action="status")
    assert status["done"] and status["recorded"] == 2 and status["ended"] == ""
    assert core.supervisor.mode.value == "hold" and core.safety["ok"]
    assert core.rig.truth().contact == "flat"  # the ball back where the exercise starts
    runs = lab.b2(action="runs")
    result = fit_ball_friction(runs_from_lists(runs["runs"]), core.params)
    print(f"true b2 {TRUE_B2:.4e}: {result.summary()}")
    assert result.b2 == pytest.approx(TRUE_B2, rel=0.10)
    assert result.r_squared > 0.999
    assert [k for k, _, _ in result.release_fits] == [0, 1]
    assert not lab.b2(action="cancel")["active"]  # a finished one is forgotten
    assert lab.b2(action="status") == {"ok": True, "active": False}


def test_stop_cancels_the_measurement_and_the_motor_goes_off():
    core = sim_core(PRESET)
    lab = Ticker(core)
    lab.run(0.1)
    lab.b2(action="start", tilts=TILTS)
    lab.run(1.0)
    core.safe_stop("STOP pressed")
    lab.run(0.1)
    status = lab.b2(action="status")
    assert not status["active"] and "cancelled (stop)" in status["ended"]
    assert core.supervisor.mode.value == "stop" and lab.samples[-1]["mode"] == "stop"
    assert core.rig.actuator.active.stop  # the motor is off, not held at the tilt
    with pytest.raises(CommandError, match="has not recorded"):
        lab.b2(action="runs")
    core.apply({"type": "mode", "mode": "hold"})  # re-armed as after any stop
    core.apply({"type": "mode", "mode": "balance"})


def test_the_loop_refuses_bad_tilts_naming_the_field():
    core = sim_core(PRESET)
    Ticker(core).run(0.05)
    for tilts, words in (([0.2], "0.01..0.15 rad"), ([0.005], "0.01..0.15 rad"),
                         (["x"], "list of numbers"), ([0.05] * 9, "need 1 to 8")):  # fmt: skip
        with pytest.raises(CommandError, match=words) as exc:
            core.apply({"type": "ball_friction", "action": "start", "tilts": tilts})
        assert exc.value.field == "tilts"
    assert not core.status()["measuring"] and core.supervisor.mode.value == "hold"
