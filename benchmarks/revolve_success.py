"""Revolve over perturbed plants: completion rate and the smallest normal force seen.

Each seed perturbs m2, r2, I1, b1, b2, d1, r1 of the plant by U(+-5 %) (as
``benchmarks/throw_success.py``; ``--perturb dynamics``: m2, I1, b1, b2 only); the plan
and the controller keep the nominal set. The ball starts at rest at d = 70 mm on the top
face; :class:`RevolveBehaviour` runs on the
supervisor's raw estimate with the default camera (30 ms frames, 30 ms latency, 0.25 mm
noise). Complete: the behaviour reports done (the ball within 3 mm of d = 50 mm on the
bottom face, now on top, for 0.5 s). Two nominal sets: the default parameters (the
thesis's tuned frictions) and the same with the ball friction b2 as identified (eq. 4.1).
Target: at least 80 % complete (on the default set).

    .venv/bin/python benchmarks/revolve_success.py [--seeds N] [--perturb all|dynamics]
"""

from __future__ import annotations

import argparse
import collections
import sys
import time

import numpy as np

from server.control.revolve import RevolveBehaviour, RevolvePlan
from server.control.trajectory import run_behaviour
from sim import Params, Plant
from sim.params import IDENTIFIED_B2
from sim.sensors import SensorSettings

TARGET = 0.8
PERTURBED = {
    "all": ("m2", "r2", "I1", "b1", "b2", "d1", "r1"),
    "dynamics": ("m2", "I1", "b1", "b2"),
}
NOMINAL = {
    "default": Params.thesis(),
    "identified b2": Params.thesis().replace(b2=IDENTIFIED_B2),
}


def perturbed(base: Params, seed: int, keys: tuple[str, ...]) -> Params:
    rng = np.random.default_rng(seed)
    return base.replace(**{k: getattr(base, k) * (1 + rng.uniform(-0.05, 0.05)) for k in keys})


def trial(nominal: Params, plan: RevolvePlan, seed: int, keys: tuple[str, ...]):
    """``(complete, min normal force in the turn (N), failure or final phase)``."""
    plant = Plant(
        perturbed(nominal, seed, keys),
        x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.07, "d_dot": 0.0},
    )
    run = run_behaviour(
        RevolveBehaviour(nominal, plan=plan),
        plant,
        10.0,
        sensors=SensorSettings(),
        seed=seed,
        estimator="raw",
        stop_when_done=True,
    )
    turn = [n for n, ph in zip(run.normal_force, run.phase, strict=True) if ph == "turn"]
    n_min = min(turn) if turn else float("nan")
    ok = run.done and run.final.contact == "flat" and run.final.face == "bottom"
    return ok, n_min, run.failed or ("done" if ok else run.phase[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument(
        "--perturb", choices=sorted(PERTURBED), default="all",
        help="all: the throw benchmark's seven parameters; dynamics: m2, I1, b1, b2 only",
    )  # fmt: skip
    args = ap.parse_args()
    keys = PERTURBED[args.perturb]
    print(f"perturbed by U(+-5 %): {', '.join(keys)}")
    t0 = time.perf_counter()
    rates = {}
    for name, nominal in NOMINAL.items():
        plan = RevolvePlan(nominal)
        results = [trial(nominal, plan, seed, keys) for seed in range(args.seeds)]
        rate = sum(r[0] for r in results) / args.seeds
        n_done = [r[1] for r in results if r[0]]
        n_all = [r[1] for r in results if r[1] == r[1]]
        outcomes = collections.Counter(r[2] for r in results)
        rates[name] = rate
        print(f"{name}: complete {rate:.0%} of {args.seeds} seeds; outcomes {dict(outcomes)}")
        if n_all:
            print(
                f"  min normal force in the turn: {min(n_all):.3f} N over all runs"
                + (f", {min(n_done):.3f} N over completed runs" if n_done else "")
                + f" (m2 g = {nominal.m2 * nominal.g:.3f} N)"
            )
    ok = rates["default"] >= TARGET
    print(f"({time.perf_counter() - t0:.0f} s)")
    print(
        f"revolve: default parameters {rates['default']:.0%}, identified b2 "
        f"{rates['identified b2']:.0%} complete (target >= {TARGET:.0%} on the default): "
        + ("PASS" if ok else "FAIL")
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
