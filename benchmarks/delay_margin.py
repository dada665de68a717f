"""Rounded-end balancing: is the ball held 10 s, against camera latency, PID vs LQR + Kalman.

The ball starts on the right end's tip (alpha = 0.02 rad, theta = pi/2) and
:class:`server.control.round_balance.RoundBalanceBehaviour` runs on the supervisor's raw
estimate with the camera of ``sim.sensors`` (30 ms frames, 0.25 mm noise) at each
latency. Two plants: the default parameters (the thesis's tuned frictions) and the
same with the ball friction ``b2`` as identified in chapter 4 (eq. 4.1); the
controllers are designed on the plant they run on. Targets: the PID fails at the
thesis's 90 ms, and the LQR holds the ball with the default 30 ms camera latency.

    .venv/bin/python benchmarks/delay_margin.py [--seeds N] [--duration S]
"""

from __future__ import annotations

import argparse
import sys
import time

from server.control.round_balance import tip_trial
from sim import Params
from sim.params import IDENTIFIED_B2

LATENCIES = (0.0, 0.005, 0.010, 0.020, 0.030, 0.045, 0.060, 0.090)
PLANTS = {
    "default": Params.thesis(),
    "identified b2": Params.thesis().replace(b2=IDENTIFIED_B2),
}


def held(params: Params, controller: str, latency: float, seed: int, duration: float) -> bool:
    """True if the ball is still on the right end, not given up, after ``duration``."""
    run = tip_trial(params, controller, latency, seed, duration)
    return not run.failed and run.final.contact == "rounded" and run.final.end == "right"


def margin(rates: dict[float, int], seeds: int) -> float:
    """Largest latency below which every tested latency held on every seed (-1: none)."""
    best = -1.0
    for lat in LATENCIES:
        if rates[lat] < seeds:
            break
        best = lat
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    results: dict[tuple[str, str], dict[float, int]] = {}
    header = f"{'latency (ms)':<24}" + "".join(f"{lat * 1e3:>6.0f}" for lat in LATENCIES)
    print(f"ball held {args.duration:g} s on the tip, of {args.seeds} seeds, 30 ms frames")
    print(header)
    for plant_name, params in PLANTS.items():
        for controller in ("pid", "lqr"):
            rates = {
                lat: sum(held(params, controller, lat, s, args.duration) for s in range(args.seeds))
                for lat in LATENCIES
            }
            results[(plant_name, controller)] = rates
            label = f"{plant_name}, {controller}"
            print(f"{label:<24}" + "".join(f"{rates[lat]:>6d}" for lat in LATENCIES))
    pid_fails_90 = all(results[(p, "pid")][0.090] == 0 for p in PLANTS)
    lines = []
    for p in PLANTS:
        m = margin(results[(p, "lqr")], args.seeds)
        lines.append(f"{p}: LQR holds up to {m * 1e3:.0f} ms" if m >= 0 else f"{p}: LQR never")
    ok = pid_fails_90 and results[("default", "lqr")][0.030] == args.seeds
    print(f"({time.perf_counter() - t0:.0f} s)")
    print(
        f"delay margin: PID at 90 ms {'fails' if pid_fails_90 else 'HOLDS'}; "
        + "; ".join(lines)
        + f"; target LQR at 30 ms on the default plant: {'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
