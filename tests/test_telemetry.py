"""Telemetry and grading mean the same on every rig (issue 13, defect 3).

Before: on a rig without the simulated truth, ``d`` and ``ball_x/y`` were the raw camera
reading, ``contact`` "unknown" and ``tau`` the commanded feed-forward, so ``ball_lost =
false`` always passed there, ``round_held_time`` was always 0 and ``peak_torque`` meant
nothing. The rig "as hardware" here is the emulated rig (real moteus driver, rendered
camera, real detector) seen through the Rig interface only, as a real rig is: no truth.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.metrics import check_criteria, summarize
from server.rig.emulated import build_emulated_rig
from server.telemetry import COLUMN_MEANINGS, COLUMNS, TRUTH
from sim.params import Params

PARAMS = Params.thesis()
DOCS = Path(__file__).resolve().parents[1] / "docs"


class AsHardware:
    """An emulated rig through the Rig interface alone: what the loop sees of real
    hardware (no ``truth``, no ``normal_force``)."""

    kind = "hardware"

    def __init__(self, rig) -> None:
        self._rig = rig
        self.limits = rig.limits

    def read(self, t):
        return self._rig.read(t)

    def command(self, cmd):
        self._rig.command(cmd)

    def advance(self, t):
        self._rig.advance(t)

    def safe_stop(self):
        self._rig.safe_stop()

    def close(self):
        self._rig.close()

    @property
    def world(self):  # for the test's own checks, never for the loop
        return self._rig.truth()


def _run(rig, preset: str = "thesis-pid", seconds: float = 6.0):
    core = LabCore(find_preset(preset), rig=rig, params=PARAMS)
    rows: list[dict] = []
    try:
        run_virtual(core, 1.0, rows.append)
        core.apply({"type": "reference", "d": 0.03})  # a step: the ball and the beam move
        run_virtual(core, seconds, rows.append)
        events = core.drain_events()
    finally:
        core.close()
    text = ("mode", "phase", "contact")
    cols = {c: np.array([r[c] for r in rows], dtype=object if c in text else float)
            for c in COLUMNS}  # fmt: skip
    return rows, cols, events


@pytest.fixture(scope="module")
def hardware_run():
    rig = AsHardware(build_emulated_rig(PARAMS))
    rows, cols, events = _run(rig)
    return rig, rows, cols, events


def test_on_hardware_the_truth_columns_are_empty_and_the_measured_ones_are_measured(
    hardware_run,
):
    rig, rows, cols, _ = hardware_run
    last = rows[-1]
    assert last["contact"] == "unknown"
    for name in TRUTH[1:]:
        assert np.all(np.isnan(cols[name])), name  # no truth on hardware
    world = rig.world
    assert last["mode"] == "balance" and world.contact == "flat"
    assert abs(last["d_measured"] - world.d) < 0.003  # the camera saw the ball where it was
    assert abs(last["ball_x_measured"] - world.x) < 0.003
    assert np.isfinite(cols["d_estimate"][-200:]).all()  # the estimator's d the PID used
    assert abs(last["d_estimate"] - world.d) < 0.003
    # tau is what the motor reports: it holds the beam against the ball, so it moves
    assert np.nanmax(np.abs(cols["tau"])) > 0.01
    assert np.isfinite(cols["tau_command"]).all()


def test_on_hardware_a_criterion_that_needs_the_truth_is_not_measurable_never_a_pass(
    hardware_run,
):
    _, _, cols, events = hardware_run
    summary = summarize(cols, events)
    results = {r["name"]: r for r in check_criteria(summary, find_preset("thesis-pid").criteria)}
    lost = results["ball_lost"]
    assert lost["pass"] is False and lost["measurable"] is False and lost["value"] is None
    assert lost["note"] == "not measurable on this rig (it records no contact)"
    # the ball's figures come from the camera here, and the results say so
    assert math.isfinite(summary["steady_state_error"]) and summary["steady_state_error"] < 0.002
    steady = results["steady_state_error"]
    assert steady["pass"] is True and steady["source"] == "d_measured"
    assert steady["note"] == "measured by the camera: this rig has no simulated truth"
    assert summary["peak_torque"] > 0.01
    assert check_criteria(summary, {"round_held_time": 1.0})[0]["measurable"] is False


def test_on_the_simulated_rig_every_figure_is_measured_from_the_same_columns():
    _, cols, events = _run("sim")
    summary = summarize(cols, events)
    assert summary["not_measurable"] == {} and summary["sources"]["settling_time"] == "d"
    results = check_criteria(summary, find_preset("thesis-pid").criteria)
    assert all(r["pass"] for r in results), results
    assert np.all(cols["contact"] == "flat") and np.isfinite(cols["d"]).all()
    # tau is the torque the model applied, which the rig reports back
    assert np.nanmax(np.abs(cols["tau"])) > 0.01


def test_grading_keys_on_the_events_fields_not_their_english():
    t = np.arange(0.0, 1.0, 0.005)
    cols = {
        "t": t, "mode": np.array(["balance"] * len(t), dtype=object),
        "contact": np.array(["flat"] * len(t), dtype=object), "d": np.zeros_like(t),
        "d_measured": np.zeros_like(t), "d_ref": np.zeros_like(t), "tau": np.zeros_like(t),
    }  # fmt: skip
    said = [{"kind": "mode", "t": 0.5, "message": "throw finished"}]  # a message alone
    assert not summarize(cols, said)["throw_caught"]
    done = [{"kind": "mode", "t": 0.5, "finished": "throw", "message": "ein Wurf, gefangen"}]
    assert summarize(cols, done)["throw_caught"] and summarize(cols, done)["throw_error"] == 0
    turned = [{"kind": "mode", "t": 0.5, "finished": "revolve", "message": "..."}]
    assert summarize(cols, turned)["revolve_completed"]


def test_the_api_doc_lists_every_column_with_its_meaning():
    text = (DOCS / "api.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    documented = {}
    for line in rows:
        name, meaning = (cell.strip() for cell in line.strip("|").split("|")[:2])
        documented[name.strip("`")] = meaning
    assert {k: documented.get(k) for k in COLUMNS} == COLUMN_MEANINGS


def test_the_3d_view_draws_a_real_rigs_ball_where_the_camera_saw_it(hardware_run, tmp_path):
    """Live and in a replay: a run without the truth columns puts the ball at the
    camera's position, not nowhere."""
    import csv

    from server.telemetry import ball_position, csv_cell
    from server.viz import read_recording

    _, rows, _, _ = hardware_run
    assert ball_position(rows[-1]) == (rows[-1]["ball_x_measured"], rows[-1]["ball_y_measured"])
    path = tmp_path / "run.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows([csv_cell(r[c]) for c in COLUMNS] for r in rows)
    replay = read_recording(path)
    assert np.isfinite(replay["ball_x"][-100:]).all()
    assert replay["ball_x"][-1] == pytest.approx(rows[-1]["ball_x_measured"], abs=1e-8)


def test_fig_7_2_is_drawn_from_the_columns_raw_camera_estimator_and_moving_mean():
    """Issue 16: the telemetry carries what the controller used, so Fig. 7.2 (raw camera
    d, the estimator's d between frames, the moving mean) comes from a recording."""
    lab = LabCore(find_preset("thesis-pid"))
    samples: list[dict] = []
    run_virtual(lab, 2.0, on_sample=samples.append)
    raw = np.array([s["d_measured"] for s in samples[100:]])
    between = np.array([s["d_estimator"] for s in samples[100:]])
    mean = np.array([s["d_estimate"] for s in samples[100:]])
    assert np.isfinite(raw).all() and np.isfinite(between).all() and np.isfinite(mean).all()
    # the camera's d holds for a frame (30 ms = 6 ticks); the estimator moves every tick
    # between frames; the moving mean of six is smoother than the estimator
    assert np.mean(np.diff(raw) == 0) > 0.7
    assert np.mean(np.diff(between) == 0) < 0.3
    assert np.std(np.diff(mean)) < np.std(np.diff(between))
    assert "Fig. 7.2" in COLUMN_MEANINGS["d_estimator"]
    # the LQR pipeline's Kalman state is in d_estimate / d_dot_estimate; no estimator (7.2)
    lqr = LabCore(find_preset("lqr"))
    rows: list[dict] = []
    run_virtual(lqr, 1.0, on_sample=rows.append)
    assert all(math.isnan(s["d_estimator"]) for s in rows)
    assert np.isfinite([s["d_dot_estimate"] for s in rows[50:]]).all()
