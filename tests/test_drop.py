"""The open-loop drop of thesis Fig. 5.6 on the rig, with the model run from the same
measured start beside it (issue 16: "the twin beside the rig")."""

from __future__ import annotations

import csv
import io
import math
import time

import pytest

from server.commands import CommandError
from server.headless import find_preset
from server.lab import DROP_DURATION, DROP_SETTLE, LabCore
from server.loop import run_virtual


def _drop(lab: LabCore, d: float = 0.03) -> tuple[list[dict], list[dict]]:
    lab.apply({"type": "mode", "mode": "hold"})
    run_virtual(lab, 0.3)
    reply = lab.apply({"type": "drop", "d": d})
    assert reply["duration"] == pytest.approx(DROP_SETTLE + DROP_DURATION)
    rows: list[dict] = []
    run_virtual(lab, DROP_SETTLE + DROP_DURATION + 0.1, on_sample=rows.append)
    return rows, lab.drain_events()


@pytest.mark.parametrize("rig", ["sim", "emulated"])
def test_the_drop_releases_the_ball_and_the_model_follows_the_rig(rig):
    lab = LabCore(find_preset("thesis-pid"), rig=rig)
    try:
        rows, events = _drop(lab)
    finally:
        lab.rig.close()
    released = [r for r in rows if r["mode"] == "stop"]
    assert all(abs(r["tau"]) < 1e-6 for r in released[2:])  # the motor off, as in the thesis
    start = released[0]
    assert abs(start["theta"]) < 0.01 and start["d_measured"] == pytest.approx(0.03, abs=0.003)
    # the beam overbalances towards the ball and the model predicts it: Fig. 5.6
    assert released[-1]["theta"] < -1.0
    both = [r for r in released if math.isfinite(r["theta_twin"])]
    assert len(both) >= 0.9 * DROP_DURATION / lab.period
    assert max(abs(r["theta"] - r["theta_twin"]) for r in both) < 0.03
    report = [e["message"] for e in events if e["kind"] == "drop"]
    assert report[0].startswith("drop (Fig. 5.6): the ball at 30 mm")
    assert report[-1].startswith(f"drop: after {DROP_DURATION:.2f} s the beam is at -")
    assert not [e for e in events if e["kind"] == "twin"]  # placing the ball is no fault


def test_the_drop_is_refused_outside_hold_and_off_the_face():
    lab = LabCore(find_preset("thesis-pid"))
    run_virtual(lab, 0.1)
    with pytest.raises(CommandError) as err:
        lab.apply({"type": "drop", "d": 0.03})
    assert err.value.field == "mode" and "press hold first" in str(err.value)
    lab.apply({"type": "mode", "mode": "hold"})
    with pytest.raises(CommandError) as err:
        lab.apply({"type": "drop", "d": 0.07})
    assert err.value.field == "d" and "[-0.06, 0.06]" in str(err.value)
    lab.apply({"type": "drop", "d": 0.02})
    with pytest.raises(CommandError, match="a drop is under way"):
        lab.apply({"type": "drop", "d": 0.02})


def test_the_drop_through_the_api_is_recorded_with_the_model_beside_the_measurement(lab_server):
    with lab_server.client() as http:
        auth = {"Authorization": f"Bearer {http.post('/api/driver').json()['token']}"}
        assert http.post("/api/mode", json={"mode": "hold"}, headers=auth).status_code == 200
        bad = http.post("/api/drop", json={"d": "far"}, headers=auth)
        assert bad.status_code == 422 and "d" in str(bad.json()["detail"])
        reply = http.post("/api/drop", json={"d": 0.03}, headers=auth)
        assert reply.status_code == 200, reply.text
        rec_id = reply.json()["recording"]
        assert rec_id and rec_id.endswith("drop")
        end = time.monotonic() + 30
        while time.monotonic() < end:
            listed = {r["id"]: r for r in http.get("/api/recordings").json()}
            if not listed[rec_id]["active"]:
                break
            time.sleep(0.2)
        assert not listed[rec_id]["active"]  # it stopped by itself
        rows = list(csv.DictReader(io.StringIO(http.get(f"/api/recordings/{rec_id}.csv").text)))
        http.post("/api/mode", json={"mode": "hold"}, headers=auth)
    stopped = [r for r in rows if r["mode"] == "stop" and r["theta_twin"]]
    assert len(stopped) > 100
    assert min(float(r["theta"]) for r in stopped) < -1.0
    assert max(abs(float(r["theta"]) - float(r["theta_twin"])) for r in stopped) < 0.03


def test_the_drop_on_the_face_a_revolve_turned_up():
    """After a revolve the beam is held at pi: the ball goes on the face that is up."""
    lab = LabCore(find_preset("thesis-pid"))
    lab.rig.reset({"contact": "flat", "theta": math.pi, "theta_dot": 0.0, "d": 0.0,
                   "d_dot": 0.0, "face": "bottom"})  # fmt: skip
    rows, events = _drop(lab)
    start = next(r for r in rows if r["mode"] == "stop")
    assert abs(start["theta"] - math.pi) < 0.01
    assert start["d_measured"] == pytest.approx(0.03, abs=0.003)
    report = [e for e in events if e["kind"] == "drop" and e["message"].startswith("drop: after")]
    assert report and abs(report[0]["theta_residual"]) < 0.03, report


def test_on_a_real_rig_the_drop_starts_where_the_camera_sees_the_ball():
    """A rig with no hands (hardware): the person puts the ball there, the last tick's
    frame must show it within DROP_PLACEMENT, else the refusal says where it is."""
    from server.rig.emulated import build_emulated_rig
    from server.rigs import initial_state
    from tests.test_tip_entry import PersonsRig

    preset = find_preset("thesis-pid")
    world = build_emulated_rig(x0=initial_state(preset))
    lab = LabCore(preset, rig=PersonsRig(world))
    try:
        lab.apply({"type": "mode", "mode": "hold"})
        world.place_ball(-0.02)
        run_virtual(lab, 0.5)
        with pytest.raises(CommandError) as err:
            lab.apply({"type": "drop", "d": 0.03})
        assert err.value.field == "d" and "the camera sees it at -20 mm" in str(err.value)
        world.place_ball(0.03)
        run_virtual(lab, 0.3)
        lab.apply({"type": "drop", "d": 0.03})
        rows: list[dict] = []
        run_virtual(lab, DROP_SETTLE + 0.2, on_sample=rows.append)
        assert rows[-1]["mode"] == "stop" and world.truth().theta < -0.01  # it tips over
    finally:
        lab.close()


def test_reset_ball_on_the_turned_beam_keeps_the_face_up_and_the_balance():
    """The simulator's Reset ball after a revolve: the ball at rest at d on the face now
    up, the beam left where it is (it used to jump back to 0 under the running balance,
    whose frame was the turned face's: the angle limit tripped)."""
    lab = LabCore(find_preset("thesis-pid"))
    lab.rig.reset({"contact": "flat", "theta": math.pi, "theta_dot": 0.0, "d": 0.0,
                   "d_dot": 0.0, "face": "bottom"})  # fmt: skip
    lab.apply({"type": "mode", "mode": "balance"})
    run_virtual(lab, 1.0)
    lab.apply({"type": "sim_reset", "d": 0.02})
    rows: list[dict] = []
    run_virtual(lab, 2.0, on_sample=rows.append)
    assert lab.safety["ok"] and {r["mode"] for r in rows} == {"balance"}
    truth = lab.rig.truth()
    assert truth.contact == "flat" and truth.face == "bottom"
    assert abs(rows[-1]["theta"] - math.pi) < 0.2
