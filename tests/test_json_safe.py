"""One JSON-cleaning helper for everything the server sends or writes as JSON (issue 13).

Strict JSON has no NaN or infinity and no numpy types: the WebSocket, the REST replies,
recordings' summaries and a headless run's ``summary.json`` all go through
:func:`server.jsonsafe.json_safe`.
"""

from __future__ import annotations

import json
import math

import numpy as np

from server.headless import run_preset
from server.jsonsafe import json_safe
from server.presets import Preset, shipped_presets_dir


def _strict(text: str):
    def refuse(name: str):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_a_headless_runs_summary_is_strict_json(tmp_path):
    """``throw_error`` of a run without a throw is NaN: ``null`` in the file, not ``NaN``."""
    preset = Preset.load(shipped_presets_dir() / "thesis-pid.toml")
    summary = run_preset(preset, duration=0.5, out=tmp_path)
    assert math.isnan(summary["throw_error"])  # the figure itself is still NaN in Python
    written = _strict((tmp_path / "summary.json").read_text())
    assert written["throw_error"] is None
    assert written["peak_torque"] == summary["peak_torque"]
    assert written["params"] == summary["params"]


def test_json_safe_makes_every_value_strict_json():
    value = {
        "nan": math.nan, "inf": -math.inf, "x": 0.25, "n": np.int64(3), "f": np.float32(0.5),
        "b": np.bool_(True), "arr": np.array([1.0, np.nan]), "t": (1, None, "s"),
        2: {"deep": [np.float64(np.inf)]}, "obj": ValueError("no plan"),
    }  # fmt: skip
    out = json_safe(value)
    assert out == {
        "nan": None, "inf": None, "x": 0.25, "n": 3, "f": 0.5, "b": True,
        "arr": [1.0, None], "t": [1, None, "s"], "2": {"deep": [None]}, "obj": "no plan",
    }  # fmt: skip
    assert type(out["n"]) is int and type(out["b"]) is bool and type(out["f"]) is float
    assert _strict(json.dumps(out)) == out
