"""Throw success rate through the lab: the ``throw`` preset on SimRig over perturbed plants.

Each seed runs the shipped preset ``lab_exercises/throw.toml`` the way ``flyingball run``
does (:class:`server.lab.LabCore`: the supervisor, its LQR + Kalman balancing at -50 mm,
the reference program that requests the throw at 3 s, the model-planned throw fed by
the raw camera frames) on a :class:`server.rig.simrig.SimRig` with the preset's sensor
model (30 ms frames, 30 ms latency, 0.25 mm noise, 0.1 px quantization, 0.5 ms command
latency, encoder quantization; the noise drawn from the seed). The *plant* draws every
physical parameter the throw depends on (m2, r2, I1, b1, b2, d1, r1) within +-5 % of
the nominal set; the planner and the controllers keep the nominal set.

Success, over the preset's full 10 s: the ball landed (an impact), the throw reported
finished (caught: 0.5 s within 3 mm), the ball was never lost, and over the last
``SETTLED`` s of the run (the LQR balancing that follows) it lies on the beam within
+-3 mm of the target.

    .venv/bin/python benchmarks/throw_success.py [--seeds 100] [--jobs 2]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from multiprocessing import Pool
from typing import Any

import numpy as np

from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.rigs import make_rig
from sim import Params

PERTURBED = ("m2", "r2", "I1", "b1", "b2", "d1", "r1")
TOL, TARGET_RATE = 0.003, 0.90
#: The ball must stay within TOL of the target over this last part of the run, s.
SETTLED = 0.5


def perturbed(seed: int, spread: float = 0.05) -> Params:
    """The nominal parameters with each of :data:`PERTURBED` scaled by U(1 +- spread)."""
    rng = np.random.default_rng(seed)
    base = Params.thesis()
    return base.replace(
        **{k: getattr(base, k) * (1 + rng.uniform(-spread, spread)) for k in PERTURBED}
    )


def trial(seed: int, duration: float | None = None) -> dict[str, Any]:
    """One run of the throw preset (its full length unless ``duration``, s) on a perturbed
    plant; the outcome flags, the error, where the ball first touched down and when the
    throw reported finished."""
    preset = find_preset("throw")
    duration = preset.length if duration is None else duration
    target = next(ev.target for ev in preset.program if ev.target is not None)
    rig = make_rig("sim", preset, perturbed(seed), seed)
    core = LabCore(preset, rig=rig, seed=seed, params=Params.thesis())
    rows: list[tuple[float, str, float]] = []
    events: list[tuple[float, str, str | None]] = []  # (t, message, manoeuvre finished)
    phases: dict[str, None] = {}  # the throw's phases in order

    def collect(sample: dict[str, Any]) -> None:
        rows.append((sample["t"], sample["contact"], sample["d"]))
        if sample["mode"] == "throw":
            phases.setdefault(sample["phase"])
        events.extend((e["t"], e["message"], e.get("finished")) for e in core.drain_events())

    try:
        run_virtual(core, duration, collect)
    finally:
        core.close()
    events.extend((e["t"], e["message"], e.get("finished")) for e in core.drain_events())
    messages = [m for _, m, _ in events]
    t = np.array([r[0] for r in rows])
    contact = np.array([r[1] for r in rows])
    d = np.array([r[2] for r in rows])
    tail = t >= t[-1] - SETTLED
    landed = any(m.startswith("impact:") for m in messages)
    finished = [t for t, _, done in events if done == "throw"]
    caught = bool(finished)
    lost = bool(np.any(contact == "lost"))
    on_face = bool(np.all(contact[tail] == "flat"))
    error = float(np.max(np.abs(d[tail] - target))) if on_face else float("inf")
    failed = [m for m in messages if "throw failed" in m]
    launch = next((e.t for e in rig.events if e.kind == "liftoff"), math.inf)
    hits = [e for e in rig.events if e.kind in ("bounce", "impact") and e.t > launch]
    landing = hits[0].detail["x"] - target if hits else float("nan")  # beam near level
    after = (t > hits[0].t) & (contact == "flat") if hits else np.zeros(len(t), bool)
    furthest = float(np.max(d[after])) if np.any(after) else float("nan")
    ok = landed and caught and not lost and error <= TOL
    return {
        "landed": landed, "caught": caught, "lost": lost, "error": error, "ok": ok,
        "failed": failed[0] if failed else "", "phases": list(phases), "landing": landing,
        "furthest": furthest,
        "finished": finished[0] if finished else math.nan,
    }  # fmt: skip


def _finite(results: list[dict], key: str) -> np.ndarray:
    """``key`` of every trial that has a finite value for it (nan: the event never came)."""
    values = np.array([r[key] for r in results], dtype=float)
    return values[np.isfinite(values)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.jobs < 1:
        parser.error("--seeds and --jobs must be at least 1")
    t0 = time.perf_counter()
    with Pool(args.jobs) as pool:
        results = pool.map(trial, range(args.seeds))
    n = len(results)
    rate = sum(r["ok"] for r in results) / n
    for key in ("landed", "caught"):
        print(f"{key}: {sum(r[key] for r in results) / n:.0%}", end=", ")
    print(f"lost: {sum(r['lost'] for r in results) / n:.0%}")
    errors = _finite(results, "error")
    if len(errors):
        print(
            f"error over the last {SETTLED:g} s: median {np.median(errors) * 1e3:.2f} mm, "
            f"max {errors.max() * 1e3:.2f} mm (tolerance {TOL * 1e3:g} mm)"
        )
    landing = _finite(results, "landing")
    if len(landing):
        print(
            f"first touch-down from the target: median {np.median(landing) * 1e3:+.1f} mm, "
            f"range {landing.min() * 1e3:+.1f} to {landing.max() * 1e3:+.1f} mm"
        )
    furthest = _finite(results, "furthest")
    if len(furthest):
        print(
            f"furthest roll on the face after touch-down: median {np.median(furthest) * 1e3:.1f} "
            f"mm, max {furthest.max() * 1e3:.1f} mm (the rounded end starts near 85 mm)"
        )
    done = _finite(results, "finished")
    if len(done):
        print(
            f"throw finished (0.5 s within 3 mm) at t = {np.median(done):.2f} s median, "
            f"{done.max():.2f} s latest (requested at 3 s)"
        )
    for seed, r in enumerate(results):
        if not r["ok"]:
            print(f"  seed {seed}: {r}")
    ok = rate >= TARGET_RATE
    elapsed = time.perf_counter() - t0
    verdict = "PASS" if ok else "FAIL"
    print(
        f"throw success through the lab {rate:.0%} of {n} seeds "
        f"(target >= {TARGET_RATE:.0%}) in {elapsed:.1f} s: {verdict}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
