"""A preset chooses the simulated world's equations: the exact model or the thesis's
(issue 16: "the thesis's own model selectable for the simulated rig in a preset")."""

from __future__ import annotations

import numpy as np
import pytest

from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset, PresetError, shipped_presets_dir


def _preset(**extra) -> Preset:
    """The thesis-pid exercise, its reference at 30 mm, the ball started at 0."""
    data = Preset.load(shipped_presets_dir() / "thesis-pid.toml").to_dict()
    data["reference"].update(d=0.03, ball=0.0)
    data.pop("program", None)
    return Preset.from_dict({**data, **extra})


def _run(lab: LabCore, seconds: float) -> np.ndarray:
    out = []
    run_virtual(lab, seconds, on_sample=lambda s: out.append(s["d"]))
    return np.array(out)


def test_a_bad_model_names_the_field_and_the_choices():
    with pytest.raises(PresetError, match=r"model: must be one of exact, thesis, got 'newton'"):
        _preset(model="newton")
    assert _preset(model="thesis").to_dict()["model"] == "thesis"
    assert "model" not in _preset().to_dict()  # the default is not written
    assert Preset.from_dict(_preset(model="thesis").to_dict()).model == "thesis"


def test_the_thesis_s_equations_run_the_same_controller_to_a_different_trajectory():
    exact, thesis = LabCore(_preset()), LabCore(_preset(model="thesis"))
    assert exact.status()["model"] == "exact" and thesis.status()["model"] == "thesis"
    d_exact, d_thesis = _run(exact, 4.0), _run(thesis, 4.0)
    for d in (d_exact, d_thesis):  # both balance the ball to the 30 mm step
        assert abs(d[-1] - 0.03) < 0.005
    assert np.max(np.abs(d_exact - d_thesis)) > 1e-4  # the models differ where they should


def test_switching_presets_switches_the_world_s_equations_and_keeps_the_clock():
    lab = LabCore(_preset())
    run_virtual(lab, 0.5)
    t = lab.rig.t
    lab.configure(_preset(model="thesis"))
    assert lab.rig.model == "thesis" and lab.rig.plant.t == pytest.approx(t)
    lab._update(_preset(), None, None)  # the teacher's edit without a restart
    assert lab.rig.model == "exact"
    run_virtual(lab, 0.5)
    assert lab.rig.t > t


def test_on_the_emulated_rig_the_model_is_the_world_and_the_lab_says_so():
    lab = LabCore(_preset(model="thesis"), rig="emulated")
    try:
        messages = [e["message"] for e in lab.drain_events() if e["kind"] == "preset"]
        assert any("applies to the simulated rig only" in m for m in messages)
        assert lab.status()["model"] == ""
    finally:
        lab.rig.close()
