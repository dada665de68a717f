"""Headless runs: one preset on the virtual clock, written to run.csv, summary.json, plot.png."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from server.jsonsafe import json_safe
from server.lab import LabCore
from server.limits import DURATION, SENSOR
from server.loop import run_virtual
from server.metrics import check_criteria, summarize
from server.presets import (
    SOLUTIONS_FILE,
    Preset,
    PresetError,
    load_presets,
    shipped_presets_dir,
)
from server.telemetry import COLUMNS, csv_cell
from sim.params import Params


def find_preset(name: str, folders: list[Path] | None = None) -> Preset:
    """A preset by name (or a path to a TOML file); the error lists the valid names."""
    if name.endswith(".toml") and Path(name).exists():
        return Preset.load(name)
    presets: dict[str, Preset] = {}
    for folder in folders or [shipped_presets_dir()]:
        found, _ = load_presets(folder)
        presets.update(found)
    if name not in presets:
        raise PresetError("preset", f"unknown preset {name!r}; valid: {', '.join(sorted(presets))}")
    return presets[name]


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``key=value`` strings (``--set``) as a mapping; each value is read as TOML."""
    values: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise PresetError("--set", f"expected key=value, got {item!r}")
        try:
            values[key] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            values[key] = text.strip()
    return values


def apply_values(preset: Preset, params: Params, values: dict[str, Any]) -> tuple[Preset, Params]:
    """Overrides by key: a gain name, ``twin``, ``sensor.<setting>`` or ``params.<field>``."""
    data = preset.to_dict()
    param_changes: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise PresetError(key, f"must be a finite number, got {value!r}")
        if key.startswith("params."):
            param_changes[key[7:]] = value
        elif key.startswith("sensor."):
            if key[7:] not in SENSOR:
                raise PresetError(
                    key, f"unknown; valid: {', '.join('sensor.' + k for k in SENSOR)}"
                )
            data.setdefault("sensor", {})[key[7:]] = value
        elif key in data["gains"]:
            data["gains"][key]["value"] = value
        elif key == "twin":  # the model beside the rig on or off (checked by the preset)
            data["twin"] = value
        else:
            valid = [*sorted(data["gains"]), "twin", "sensor.<setting>", "params.<field>"]
            raise PresetError(key, f"unknown key for --set; valid: {', '.join(valid)}")
    return Preset.from_dict(data, source=preset.source), params.replace(**param_changes)


def apply_overrides(preset: Preset, params: Params, items: list[str]) -> tuple[Preset, Params]:
    """``--set`` items ``key=value``: a gain, ``sensor.<setting>`` or ``params.<field>``."""
    return apply_values(preset, params, parse_overrides(items))


def solutions_path() -> Path:
    """The shipped presets' reference solutions: one table of overrides per preset name."""
    return shipped_presets_dir() / SOLUTIONS_FILE


def load_solution(name: str, path: Path | None = None) -> dict[str, Any]:
    """The reference solution of preset ``name`` as ``--set`` keys and values.

    A nested table (``sensor.latency = 0.06`` in TOML) becomes the dotted key
    ``"sensor.latency"``; an empty table means the preset's initial values are the
    solution. A preset without a table has no reference solution (a PresetError).
    """
    path = path or solutions_path()
    try:
        tables = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise PresetError("--solution", f"cannot read {path}: {exc}") from exc
    if name not in tables:
        raise PresetError(
            "--solution",
            f"no reference solution for {name!r} in {path.name}; "
            f"presets with one: {', '.join(sorted(tables))}",
        )
    return _flatten(tables[name])


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def run_preset(
    preset: Preset,
    duration: float | None = None,
    seed: int = 0,
    out: Path | None = None,
    params: Params | None = None,
    progress: bool = False,
    rig: str = "sim",
) -> dict[str, Any]:
    """Run ``preset`` on the simulated (or emulated) rig; returns the summary and writes
    run.csv, summary.json and plot.png to ``out``."""
    core = LabCore(preset, rig=rig, seed=seed, params=params)
    rows: list[dict[str, Any]] = []
    duration = preset.length if duration is None else duration
    if not (0 < duration <= DURATION.hi):
        raise PresetError("duration", f"must be within (0, {DURATION.hi:g}] s, got {duration!r}")
    events: list[dict[str, Any]] = []

    def collect(sample: dict[str, Any]) -> None:
        rows.append(sample)
        events.extend(core.drain_events())

    try:
        run_virtual(core, duration, collect, progress=progress)
    finally:
        core.close()
    events.extend(core.drain_events())
    cols = {c: np.array([r[c] for r in rows]) for c in COLUMNS}
    summary = summarize(cols, events)
    summary.update(preset=preset.name, seed=seed, rig=rig, params=core.params.to_dict())
    summary["criteria"] = check_criteria(summary, preset.criteria)
    summary["passed"] = all(c["pass"] for c in summary["criteria"])
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "run.csv", rows)
        (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2))
        plot_run(cols, out / "plot.png", title=f"{preset.name} (seed {seed})")
    return summary


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow([csv_cell(r[c]) for c in COLUMNS])


def plot_run(cols: dict[str, np.ndarray], path: Path, title: str = "") -> None:
    """Ball position, beam angle and torque against time (as the thesis's figures)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = cols["t"]
    fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ax[0].plot(t, 1e3 * cols["d"], label="d")
    ax[0].plot(t, 1e3 * cols["d_ref"], "--", label="d_ref")
    ax[0].plot(t, 1e3 * cols["d_measured"], ".", ms=1, alpha=0.4, label="camera")
    ax[0].set_ylabel("ball position (mm)")
    ax[1].plot(t, np.degrees(cols["theta"]), label="theta")
    ax[1].plot(t, np.degrees(cols["theta_ref"]), "--", label="theta_ref")
    ax[1].set_ylabel("beam angle (deg)")
    ax[2].plot(t, cols["tau"])
    ax[2].set_ylabel("torque (N m)")
    ax[2].set_xlabel("time (s)")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper right")
    ax[1].legend(loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
