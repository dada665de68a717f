"""Figures of merit of a run and the check of an exercise's success criteria."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

#: Settling band around the reference, m.
BAND = 0.002
#: Criteria measured on balancing: a safety trip (other than the ball falling off, which
#: ``ball_lost`` judges) fails them, since the figures cover only part of the program.
BALANCE_CRITERIA = ("settling_time", "overshoot", "steady_state_error", "rms_error")
#: The safety message of a ball that left the rig (LabCore trips with it).
BALL_FELL_OFF = "the ball fell off the beam"


def step_metrics(t: np.ndarray, d: np.ndarray, d_ref: np.ndarray, band: float = BAND) -> list[dict]:
    """Per constant-reference segment: settling time, overshoot, steady-state error.

    Settling time: from the segment's start until ``|d - d_ref|`` stays within ``band``
    (inf if it never does). Overshoot: the largest excursion past the new reference as
    a fraction of the step (0 for a segment without a step). Steady-state error: mean
    ``|d - d_ref|`` over the segment's last second.
    """
    starts = [0, *list(np.flatnonzero(np.diff(d_ref) != 0) + 1)]
    ends = [*starts[1:], len(t)]
    out = []
    for i, (a, b) in enumerate(zip(starts, ends, strict=True)):
        err = d[a:b] - d_ref[a:b]
        outside = np.flatnonzero(~(np.abs(err) <= band))
        if len(outside) == 0:
            settle = 0.0
        elif outside[-1] == b - a - 1:
            settle = math.inf
        else:
            settle = float(t[a + outside[-1] + 1] - t[a])
        step = d_ref[a] - (d_ref[a - 1] if a > 0 else d[a])
        past = -err * np.sign(step) if step else np.zeros(1)
        overshoot = float(max(0.0, np.nanmax(-past))) / abs(step) if abs(step) > band else 0.0
        tail = t[a:b] >= t[b - 1] - 1.0
        out.append(
            {
                "index": i, "t_start": float(t[a]), "reference": float(d_ref[a]),
                "settling_time": settle, "overshoot": overshoot,
                "steady_state_error": float(np.nanmean(np.abs(err[tail]))),
            }
        )  # fmt: skip
    return out


#: The columns each figure can be computed from, in order of preference: the first the
#: run has values in is used, and ``summary["sources"]`` names it. The ball's figures
#: take the simulated truth ``d`` where the rig has one, else the camera's ``d_measured``
#: (a real rig: the results say so); the ones that need the truth's ``contact`` are not
#: measurable on hardware and say that, never pass.
SOURCES: dict[str, tuple[str, ...]] = {
    "settling_time": ("d", "d_measured"),
    "overshoot": ("d", "d_measured"),
    "steady_state_error": ("d", "d_measured"),
    "rms_error": ("d", "d_measured"),
    "throw_error": ("d", "d_measured"),
    "peak_torque": ("tau",),
    "ball_lost": ("contact",),
    "round_held_time": ("contact",),
    "throw_caught": (),
    "revolve_completed": (),
}
#: What a source column means in a result's note.
SOURCE_NOTES = {"d_measured": "measured by the camera: this rig has no simulated truth"}

#: The camera's d is averaged over this window (centred, within one reference step), s:
#: about six frames, so the camera's +-0.5 mm noise at rest (thesis section 7.2) does not
#: decide when the ball has settled, and no lag is added.
SMOOTHING = 0.2


def camera_d(
    t: np.ndarray, d_measured: np.ndarray, d_ref: np.ndarray, window: float = SMOOTHING
) -> np.ndarray:
    """The camera's d averaged over ``window`` seconds centred on each sample, within each
    constant-reference segment (NaN where the camera had no ball for the whole window)."""
    out = np.full(len(t), np.nan)
    if len(t) < 2:
        return np.where(np.isfinite(d_measured), d_measured, np.nan)
    half = max(1, round(0.5 * window / float(t[1] - t[0])))
    kernel = np.ones(2 * half + 1)
    edges = [0, *list(np.flatnonzero(np.diff(d_ref) != 0) + 1), len(t)]
    for a, b in itertools.pairwise(edges):
        seen = np.isfinite(d_measured[a:b])
        total = np.convolve(np.where(seen, d_measured[a:b], 0.0), kernel, mode="same")
        count = np.convolve(seen.astype(float), kernel, mode="same")
        with np.errstate(invalid="ignore", divide="ignore"):
            out[a:b] = np.where(count > 0, total / count, np.nan)
    return out


def missing_columns(samples: dict[str, np.ndarray]) -> set[str]:
    """The columns the run has no value in (a rig without the simulated truth)."""
    missing = set()
    for name, values in samples.items():
        if values.dtype.kind in "OUS":  # text: the truth's "unknown" on hardware
            if not np.any((values != "unknown") & (values != "")):
                missing.add(name)
        elif not np.any(np.isfinite(values.astype(float))):
            missing.add(name)
    return missing


def summarize(samples: dict[str, np.ndarray], events: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of ``summary.json`` from the run's columns and events; a figure whose
    columns the run has no value in is None, and ``not_measurable`` says why."""
    t, ref = samples["t"], samples["d_ref"]
    missing = missing_columns({k: samples[k] for k in {c for n in SOURCES.values() for c in n}})
    sources = {n: next((c for c in cols if c not in missing), None) for n, cols in SOURCES.items()}
    if sources["settling_time"] == "d_measured":
        d = camera_d(t, samples["d_measured"], ref)
    else:
        d = samples["d"]
    balancing = np.isin(samples["mode"], ["balance"]) & np.isfinite(d)
    steps = step_metrics(t[balancing], d[balancing], ref[balancing]) if balancing.any() else []
    contact = samples["contact"]
    finished = [e["t"] for e in events if e.get("finished") == "throw"]
    throw_error = math.nan
    if finished:  # the ball's distance from the throw's target when the throw finished
        k = min(int(np.searchsorted(t, finished[-1])), len(t) - 1)
        throw_error = float(abs(d[k] - ref[k]))
    summary: dict[str, Any] = {
        "duration": float(t[-1] + (t[1] - t[0])) if len(t) > 1 else 0.0,
        "settling_time": max((s["settling_time"] for s in steps), default=math.nan),
        "overshoot": max((s["overshoot"] for s in steps), default=math.nan),
        "steady_state_error": max((s["steady_state_error"] for s in steps), default=math.nan),
        "rms_error": float(np.sqrt(np.nanmean((d[balancing] - ref[balancing]) ** 2)))
        if balancing.any()
        else math.nan,
        "peak_torque": float(np.nanmax(np.abs(samples["tau"]))) if len(t) else math.nan,
        "ball_lost": bool(np.any(contact == "lost")),
        "throw_caught": bool(finished),
        "throw_error": throw_error,
        "round_held_time": _held_time(t, samples["mode"], contact),
        "revolve_completed": any(e.get("finished") == "revolve" for e in events),
        "steps": steps,
    }
    summary["sources"] = {n: c for n, c in sources.items() if c}
    summary["not_measurable"] = {}
    for name, cols in SOURCES.items():
        if cols and sources[name] is None:
            summary[name] = None
            summary["not_measurable"][name] = (
                f"not measurable on this rig (it records no {', '.join(cols)})"
            )
    summary["events"] = events
    return summary


def _held_time(t: np.ndarray, mode: np.ndarray, contact: np.ndarray) -> float:
    """Longest time the ball stayed on the rounded end in balance_round mode, s."""
    held = (mode == "balance_round") & (contact == "rounded")
    best = run = 0
    for h in held:
        run = run + 1 if h else 0
        best = max(best, run)
    return float(best * (t[1] - t[0])) if len(t) > 1 else 0.0


def check_criteria(summary: dict[str, Any], criteria: dict[str, Any]) -> list[dict[str, Any]]:
    """Each criterion with the measured value and pass/fail."""
    from server.presets import CRITERIA

    tripped = [
        e["message"]
        for e in summary.get("events", [])
        if e.get("kind") == "safety" and e.get("message") != BALL_FELL_OFF
    ]
    results = []
    for name, limit in criteria.items():
        unit, how = CRITERIA[name]
        value = summary.get(name, math.nan)
        why = summary.get("not_measurable", {}).get(name)
        if why:  # never a pass
            results.append({"name": name, "limit": limit, "value": None, "unit": unit,
                            "pass": False, "measurable": False, "note": why})  # fmt: skip
            continue
        if how == "equal":
            ok = bool(value) == bool(limit)
        elif how == "max":
            ok = value is not None and math.isfinite(value) and value <= limit
        else:
            ok = value is not None and math.isfinite(value) and value >= limit
        row = {"name": name, "limit": limit, "value": value, "unit": unit, "pass": ok}
        source = summary.get("sources", {}).get(name)
        if source in SOURCE_NOTES:
            row.update({"source": source, "note": SOURCE_NOTES[source]})
        if tripped and name in BALANCE_CRITERIA:  # figures of a run cut short prove nothing
            row.update({"pass": False, "note": f"the run was cut short: {tripped[0]}"})
        results.append(row)
    return results
