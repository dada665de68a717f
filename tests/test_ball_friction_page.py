"""Issue 16: the ball's friction b2 measured from the teacher's calibration page.

The measurement runs inside the lab's tick (LabCore on the virtual clock here), then
through the real server on a real port: on the simulated rig with a b2 the test set
(the lab's model keeps the thesis's, where the fit starts), and on the emulated rig
(real moteus library over the virtual CAN bus, rendered camera) to the rig config."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import time
import tomllib

import pytest

from server.commands import CommandError
from server.lab import LabCore
from server.presets import Preset
from server.rig.ball_friction import fit_ball_friction, save_b2
from server.rig.ball_friction_session import runs_from_lists
from server.rigs import make_rig
from sim.params import IDENTIFIED_B2, Params
from tests.conftest import _lab
from tests.test_calibration_page import _auth, _teacher

#: the simulated rig's b2 (chapter 4's, 30 times below the thesis's tuned one, which the
#: lab's model keeps and the fit starts from)
TRUE_B2 = IDENTIFIED_B2
TILTS = [0.15, -0.15]  # rad: two releases, both signs, steep (the fastest the fit takes)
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


def test_hold_cancels_it_and_the_ball_is_put_back_without_a_trip():
    core = sim_core(PRESET)
    lab = Ticker(core)
    lab.run(0.1)
    lab.b2(action="start", tilts=TILTS)
    lab.run(0.3)  # the ball is off while the beam tilts
    assert core.rig.truth().contact == "lost"
    core.apply({"type": "mode", "mode": "hold"})
    lab.run(0.5)
    assert "cancelled (hold)" in lab.b2(action="status")["ended"]
    assert core.safety["ok"] and core.supervisor.mode.value == "hold"
    assert core.rig.truth().contact == "flat" and abs(core.rig.truth().theta) < 0.01


def test_a_motor_fault_during_the_measurement_trips_the_lab_and_ends_it():
    """The loop's safety rules stay on while the procedure commands the motor."""
    core = sim_core(PRESET)
    lab = Ticker(core)
    lab.run(0.1)
    lab.b2(action="start", tilts=TILTS)
    lab.run(0.5)
    read = core.rig.read
    core.rig.read = lambda t: dataclasses.replace(read(t), motor_ok=False, fault="overheated")
    lab.run(0.02)
    assert core.safety == {"ok": False, "reason": "motor: overheated"}
    assert core.rig.actuator.active.stop and lab.samples[-1]["mode"] == "stop"
    assert "cancelled (stop)" in lab.b2(action="status")["ended"]


def test_the_loop_refuses_bad_tilts_naming_the_field():
    core = sim_core(PRESET)
    Ticker(core).run(0.05)
    for tilts, words in (([0.2], "0.01..0.15 rad"), ([0.005], "0.01..0.15 rad"),
                         (["x"], "list of numbers"), ([0.05] * 9, "need 1 to 8")):  # fmt: skip
        with pytest.raises(CommandError, match=words) as exc:
            core.apply({"type": "ball_friction", "action": "start", "tilts": tilts})
        assert exc.value.field == "tilts"
    assert not core.status()["measuring"] and core.supervisor.mode.value == "hold"


def test_a_new_b2_goes_into_use_in_hold_and_the_lab_stays_in_hold():
    """The loop takes a saved b2 without a restart: model, twin and supervisor rebuilt
    through configure; the exercise (initial mode balance, a program) does not restart."""
    events = [{"t": 0.0, "mode": "hold"}, {"t": 3.0, "mode": "balance"}]
    preset = {**PRESET, "name": "b2-use", "initial_mode": "balance", "program": {"events": events}}
    core = sim_core(preset)
    lab = Ticker(core)
    lab.run(0.5)  # the program's hold; its balance at 3 s is still to come
    thesis, new = Params.thesis().b2, 1.5e-5
    assert core.status()["b2"] == thesis and core.supervisor.mode.value == "hold"
    core.drain_events()
    assert lab.b2(action="use", b2=new) == {"ok": True, "b2": new, "mode": "hold"}
    assert core.status()["b2"] == new
    assert core.supervisor.params.b2 == core.twin.params.b2 == new
    assert core.rig.params.b2 == TRUE_B2  # the world's ball is not the model's
    messages = [e["message"] for e in core.drain_events()]
    assert messages == ["program stopped by a new b2",
                        "ball friction b2 = 1.5000e-05 N m s/rad in use"], messages  # fmt: skip
    lab.run(3.5)  # past the program's balance: it did not restart
    assert core.supervisor.mode.value == "hold" and core.status()["run_start"] == 0.0
    assert not any(e["kind"] == "mode" for e in core.drain_events())
    core.apply({"type": "mode", "mode": "balance"})
    with pytest.raises(CommandError, match="press hold first") as exc:
        lab.b2(action="use", b2=2e-5)  # a balancing beam keeps its model
    assert exc.value.field == "mode" and core.params.b2 == new
    core.apply({"type": "mode", "mode": "hold"})
    with pytest.raises(CommandError, match=r"must be >= 0") as exc:
        lab.b2(action="use", b2=-1.0)
    assert exc.value.field == "b2" and core.params.b2 == new


def test_a_new_b2_in_stop_keeps_the_motor_off():
    core = sim_core(PRESET)
    lab = Ticker(core)
    lab.run(0.2)
    core.safe_stop("STOP pressed")
    lab.run(0.1)
    assert lab.b2(action="use", b2=3e-5)["mode"] == "stop"
    lab.run(0.2)
    assert core.supervisor.mode.value == "stop" and lab.samples[-1]["mode"] == "stop"
    assert core.rig.actuator.active.stop and core.status()["b2"] == 3e-5


# -- the server on a real port -------------------------------------------------------------
ENDPOINTS = [
    ("GET", "/api/calibration/ball-friction", None),
    ("POST", "/api/calibration/ball-friction/start", {"tilts": TILTS}),
    ("POST", "/api/calibration/ball-friction/cancel", None),
    ("POST", "/api/calibration/ball-friction/save", None),
]


@pytest.fixture(scope="module")
def b2_server(tmp_path_factory):
    """The lab server on a simulated rig whose ball has friction :data:`TRUE_B2`."""
    factory = functools.partial(functools.partial, sim_core)
    with _lab(tmp_path_factory.mktemp("b2"), viser_port=None, core_factory=factory) as lab:
        yield lab


def _measure(http, teacher: dict, limit: float = 60.0) -> dict:
    """Hold, start with :data:`TILTS`, poll until the fit is there: the last status."""
    assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
    r = http.post("/api/calibration/ball-friction/start", json={"tilts": TILTS}, headers=teacher)
    assert r.status_code == 200, r.text
    return _fitted(http, teacher, limit)


def _fitted(http, teacher: dict, limit: float = 60.0) -> dict:
    """Poll the measurement's status, as the page does, until its fit is there. A 503
    (the loop did not answer within 2 s: a machine loaded past its cores) is polled
    again, as the page shows it and polls again; any other answer must be the status."""
    end, busy = time.monotonic() + limit, []
    while True:
        r = http.get("/api/calibration/ball-friction", headers=teacher)
        if r.status_code == 503 and "did not answer in time" in r.text:
            busy.append(r.text)
        else:
            assert r.status_code == 200, r.text
            if (status := r.json())["result"] is not None:
                return status
        assert time.monotonic() < end, (r.text, len(busy))
        time.sleep(0.2)


def test_students_and_observers_are_refused(b2_server):
    with b2_server.client() as http:
        driver = _auth(http.post("/api/driver").json()["token"])
        try:
            for method, path, body in ENDPOINTS:
                anon = http.request(method, path, json=body)
                assert anon.status_code == 401 and "teacher login" in anon.json()["detail"]
                as_driver = http.request(method, path, json=body, headers=driver)
                assert as_driver.status_code == 403, (path, as_driver.text)
        finally:
            http.delete("/api/driver", headers=driver)
    assert not b2_server.state()["measuring"]


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        ({"tilts": [0.2]}, "tilts.0", "within [-0.15, 0.15] rad"),
        ({"tilts": [0.05, 0.005]}, "tilts.1", "at least 0.01 rad in size"),
        ({"tilts": ["0.05"]}, "tilts.0", "number"),
        ({"tilts": [True]}, "tilts.0", "number"),
        ({"tilts": []}, "tilts", "at least 1"),
        ({"tilts": [0.05] * 9}, "tilts", "at most 8"),
        ({"tilt": [0.05]}, "tilt", "unknown field"),
    ],
)
def test_bad_tilts_are_a_422_naming_the_field(b2_server, body, field, words):
    with b2_server.client() as http:
        r = http.post("/api/calibration/ball-friction/start", json=body, headers=_teacher(http))
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field and words in r.json()["message"], r.json()
    state = b2_server.state()
    assert not state["measuring"] and state["mode"] != "calibrate"  # nothing moved


def test_the_page_measures_the_b2_the_test_set(b2_server):
    with b2_server.client() as http:
        teacher = _teacher(http)
        assert http.post("/api/mode", json={"mode": "balance"}, headers=teacher).status_code == 200
        r = http.post("/api/calibration/ball-friction/start", headers=teacher)
        assert r.status_code == 409 and r.json()["detail"].startswith("mode: "), r.text
        driver = _auth(http.post("/api/driver").json()["token"])
        assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
        r = http.post("/api/calibration/ball-friction/start", json={"tilts": TILTS},
                      headers=teacher)  # fmt: skip
        status = r.json()
        assert status["active"] and status["hands"] == "lab" and status["release"] == 1
        state = b2_server.state()
        assert state["measuring"] and state["mode"] == "calibrate"
        for method, path, body in (("POST", "/api/mode", {"mode": "balance"}),
                                   ("PUT", "/api/reference", {"d": 0.01}),
                                   ("PUT", "/api/gains", {"kp": 0.005})):  # fmt: skip
            r = http.request(method, path, json=body, headers=driver)
            assert r.status_code == 422, r.text
            assert "ball-friction measurement is in progress" in r.json()["message"]
        http.delete("/api/driver", headers=driver)
        status = _fitted(http, teacher)
        saved = http.post("/api/calibration/ball-friction/save", headers=teacher)
        forgotten = http.post("/api/calibration/ball-friction/cancel", headers=teacher).json()
        events = [e["message"] for e in http.get("/api/events").json()]
    fit = status["result"]
    print(f"true b2 {TRUE_B2:.4e}: {fit['summary']}")
    assert fit["b2"] == pytest.approx(TRUE_B2, rel=0.10)
    assert fit["r_squared"] > 0.999 and fit["rms_residual"] < 1e-3
    assert [(r["release"], r["tilt"]) for r in fit["releases"]] == [(1, 0.15), (2, -0.15)]
    assert all(r["frames"] >= 10 and r["rms_residual"] < 1e-3 for r in fit["releases"])
    assert status["done"] and not status["active"] and status["recorded"] == 2
    assert any(m.startswith("ball friction: b2 = ") for m in events), events
    # the simulated rig has no rig config: the result is shown, save says why
    assert saved.status_code == 409 and "no rig config" in saved.json()["detail"]
    assert not forgotten["active"]
    state = b2_server.state()
    assert state["mode"] == "hold" and not state["measuring"] and state["safety"]["ok"]


def test_stop_during_the_measurement_stops_the_beam(b2_server):
    with b2_server.client() as http:
        teacher = _teacher(http)
        assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
        r = http.post("/api/calibration/ball-friction/start", json={"tilts": TILTS},
                      headers=teacher)  # fmt: skip
        assert r.status_code == 200, r.text
        b2_server.wait_for(lambda s: abs(s["sample"]["theta"]) > 0.05)  # the beam tilts
        assert http.post("/api/stop", json={"reason": "STOP pressed"}).status_code == 200
        state = b2_server.wait_for(lambda s: s["sample"]["mode"] == "stop")
        status = http.get("/api/calibration/ball-friction", headers=teacher).json()
    assert state["mode"] == "stop" and not state["measuring"]
    assert not status["active"] and "cancelled (stop)" in status["ended"]
    assert status["result"] is None


def test_the_emulated_rig_writes_b2_to_its_rig_config_and_uses_it(emulated_server):
    """The real moteus library over the virtual CAN bus, the rendered camera: the
    emulated rig's b2 (the thesis's) recovered, written to the rig config and in use in
    the running lab; a save while the lab balances is refused and changes nothing."""
    path = emulated_server.data_dir / "emulated-rig.toml"
    with emulated_server.client() as http:
        teacher = _teacher(http)
        status = _measure(http, teacher)
        assert emulated_server.state()["b2"] == Params.thesis().b2  # the model's, as started
        assert http.post("/api/mode", json={"mode": "balance"}, headers=teacher).status_code == 200
        emulated_server.wait_for(lambda s: s["sample"].get("mode") == "balance")
        refused = http.post("/api/calibration/ball-friction/save", headers=teacher)
        balancing, written = emulated_server.state(), path.exists()
        assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
        saved = http.post("/api/calibration/ball-friction/save", headers=teacher)
        state = emulated_server.wait_for(lambda s: s["sample"].get("mode") == "hold")
        events = [e["message"] for e in http.get("/api/events").json()]
    fit = status["result"]
    print(f"emulated, true b2 {Params.thesis().b2:.4e}: {fit['summary']}")
    assert fit["b2"] == pytest.approx(Params.thesis().b2, rel=0.10)
    assert refused.status_code == 409, refused.text
    assert refused.json()["detail"].startswith("mode: ") and "press hold first" in refused.text
    assert balancing["mode"] == "balance" and balancing["b2"] == Params.thesis().b2
    assert not written  # nothing written
    assert saved.status_code == 200, saved.text
    assert saved.json()["saved"] == {"path": str(path), "b2": fit["b2"], "in_use": fit["b2"]}
    assert tomllib.loads(path.read_text())["model"]["b2"] == fit["b2"]
    assert state["b2"] == fit["b2"] and state["mode"] == "hold" and state["safety"]["ok"]
    assert emulated_server.app.state.lab.params.b2 == fit["b2"]  # the web side's planners
    assert any(m.endswith(" N m s/rad in use") for m in events), events


def test_a_restarted_emulated_lab_starts_from_the_b2_its_page_saved(tmp_path):
    """The emulated rig's pages save to the data folder's ``emulated-rig.toml``; the next
    ``serve --rig emulated`` on that folder starts from it, as a real rig from its config
    (before, the saved b2 was lost at the restart)."""
    path = tmp_path / "data" / "emulated-rig.toml"
    path.parent.mkdir()
    save_b2(path, IDENTIFIED_B2)  # as the page's save writes it
    with _lab(tmp_path, rig="emulated", viser_port=None) as lab:
        assert lab.state()["b2"] == IDENTIFIED_B2
        assert lab.app.state.lab.config.saved_config() == path  # and its pages save there
