"""Figures of merit of a run and the check of an exercise's success criteria."""

from __future__ import annotations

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


def summarize(samples: dict[str, np.ndarray], events: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of ``summary.json`` from the run's columns and events."""
    t, d, ref = samples["t"], samples["d"], samples["d_ref"]
    balancing = np.isin(samples["mode"], ["balance"]) & np.isfinite(d)
    steps = step_metrics(t[balancing], d[balancing], ref[balancing]) if balancing.any() else []
    contact = samples["contact"]
    lost = bool(np.any(contact == "lost"))
    kinds = [e.get("message", "") for e in events]
    finished = [e["t"] for e in events if "throw finished" in e.get("message", "")]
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
        "peak_torque": float(np.nanmax(np.abs(samples["tau"]))),
        "ball_lost": lost,
        "throw_caught": bool(finished),
        "throw_error": throw_error,
        "round_held_time": _held_time(t, samples["mode"], contact),
        "revolve_completed": any("revolve finished" in k for k in kinds),
        "steps": steps,
        "events": events,
    }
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
        if how == "equal":
            ok = bool(value) == bool(limit)
        elif how == "max":
            ok = value is not None and math.isfinite(value) and value <= limit
        else:
            ok = value is not None and math.isfinite(value) and value >= limit
        row = {"name": name, "limit": limit, "value": value, "unit": unit, "pass": ok}
        if tripped and name in BALANCE_CRITERIA:  # figures of a run cut short prove nothing
            row.update({"pass": False, "note": f"the run was cut short: {tripped[0]}"})
        results.append(row)
    return results
