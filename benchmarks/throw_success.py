"""Throw success rate: -50 mm to +50 mm over perturbed plants with the camera model.

Each seed draws every physical parameter the throw depends on (m2, r2, I1, b1, b2, d1,
r1) within +-5 % of the nominal set for the *plant*; the planner and the controller keep
the nominal set. The camera is ``sim.sensors``' default (30 ms frames, 30 ms latency,
0.5 mm noise). Success: the ball landed (an impact), was never lost, and ends balanced
on the top face within +-3 mm of the target, with the behaviour reporting done.

    .venv/bin/python benchmarks/throw_success.py [--seeds 100]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from server.control.throw import ThrowBehaviour, ThrowPlan, ThrowPlanner
from server.control.trajectory import run_behaviour
from sim import Params, Plant
from sim.sensors import SensorSettings

PERTURBED = ("m2", "r2", "I1", "b1", "b2", "d1", "r1")
RELEASE, TARGET, TOL, TARGET_RATE = -0.05, 0.05, 0.003, 0.90


def perturbed(seed: int, spread: float = 0.05) -> Params:
    """The nominal parameters with each of :data:`PERTURBED` scaled by U(1 +- spread)."""
    rng = np.random.default_rng(seed)
    base = Params.thesis()
    return base.replace(
        **{k: getattr(base, k) * (1 + rng.uniform(-spread, spread)) for k in PERTURBED}
    )


def trial(plan: ThrowPlan, seed: int, duration: float = 4.0) -> dict:
    """One throw on a perturbed plant; the outcome flags and the final error."""
    plant = Plant(
        perturbed(seed),
        x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": RELEASE, "d_dot": 0.0},
    )
    run = run_behaviour(ThrowBehaviour(plan), plant, duration, sensors=SensorSettings(), seed=seed)
    final = run.final
    landed = any(e.kind == "impact" for e in run.events)
    caught = landed and final.contact == "flat" and final.face == "top"
    error = abs(final.d - TARGET) if caught else float("inf")
    ok = caught and error <= TOL and run.done and not run.failed
    return {"landed": landed, "caught": caught, "error": error, "ok": ok, "failed": run.failed}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    plan = ThrowPlanner().plan(RELEASE, TARGET)
    print(
        f"plan: launch to {plan.launch_amplitude:+.3f} rad, lift-off at {plan.liftoff_time:.3f} s, "
        f"landing at x = {plan.landing_x * 1e3:+.1f} mm, t = {plan.landing_time:.3f} s"
    )
    results = [trial(plan, seed) for seed in range(args.seeds)]
    n = len(results)
    rate = sum(r["ok"] for r in results) / n
    landed = sum(r["landed"] for r in results) / n
    caught = sum(r["caught"] for r in results) / n
    errors = [r["error"] for r in results if r["caught"]]
    print(f"landed {landed:.0%}, caught {caught:.0%}, success {rate:.0%} of {n} seeds")
    if errors:
        print(
            f"final error: median {np.median(errors) * 1e3:.2f} mm, max {max(errors) * 1e3:.2f} mm"
        )
    for seed, r in enumerate(results):
        if not r["ok"]:
            print(f"  seed {seed}: {r}")
    ok = rate >= TARGET_RATE
    elapsed = time.perf_counter() - t0
    verdict = "PASS" if ok else "FAIL"
    print(f"throw success {rate:.0%} (target >= {TARGET_RATE:.0%}) in {elapsed:.1f} s: {verdict}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
