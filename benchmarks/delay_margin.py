"""Rounded-end balancing: is the ball held 10 s, against camera latency, PID vs LQR + Kalman.

The ball starts on the right end's tip (alpha = 0.005 rad, theta = pi/2) and
:class:`server.control.round_balance.RoundBalanceBehaviour` runs in the lab's own loop
(:func:`server.trials.tip_trial`: LabCore on SimRig, with its camera of ``sim.sensors``,
30 ms frames, 0.25 mm noise, its command latency and encoder) at each latency. The
supervisor levels the beam when the newest frame with the ball was captured more than
200 ms ago, so at 200 ms of latency no ball mode runs. Two plants: the default
parameters (the thesis's tuned frictions) and the same with the ball friction ``b2`` as
identified in chapter 4 (eq. 4.1); the controllers are designed on the plant they run on.
On the default plant the LQR also runs with a five times quieter camera (0.05 mm).

Under the table, the LQG floors (:func:`server.control.tip_limits.tip_floor`): the
smallest rms alpha and rms psi (the ball's world angle) any controller can reach with
that camera and latency on the linearized plant, with the rig's encoder. On the
default plant with the default camera they are 0.21-0.29 and 0.07-0.10 rad, above the
largest rms of every run that held here (printed), so no controller is to be expected
to hold it there; with the identified b2 they are 0.005 and 0.001 rad. The targets are
therefore the thesis's finding (the PID fails at 90 ms, on both plants) and our LQR
holding with the default 30 ms latency on the plant where the floor allows it
(identified b2), whose delay margin is printed; the default plant's rows stay in the
table as measured.

    .venv/bin/python benchmarks/delay_margin.py [--seeds N] [--duration S]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from server.control.round_balance import TIP_START
from server.control.tip_limits import OUTPUTS, TipFloor, min_peak_alpha, tip_floor
from server.trials import tip_trial
from sim import Params
from sim.params import IDENTIFIED_B2

LATENCIES = (0.0, 0.010, 0.020, 0.030, 0.045, 0.060, 0.090, 0.120, 0.200)
PLANTS = {
    "default": Params.thesis(),
    "identified b2": Params.thesis().replace(b2=IDENTIFIED_B2),
}
#: Camera noise of the default sensor model and of the quieter camera, m.
NOISE, QUIET = 0.00025, 0.00005
#: (label, plant, controller, camera noise, changes of the simulated plant from the one
#: the controller is designed on) of each row of the table.
ROWS: tuple[tuple[str, str, str, float, dict[str, float]], ...] = (
    ("default, pid", "default", "pid", NOISE, {}),
    ("default, lqr", "default", "lqr", NOISE, {}),
    ("default, lqr, 0.05 mm", "default", "lqr", QUIET, {}),
    ("default, lqr-beam", "default", "lqr-beam", NOISE, {}),
    ("identified b2, pid", "identified b2", "pid", NOISE, {}),
    ("identified b2, lqr", "identified b2", "lqr", NOISE, {}),
    ("identified b2, lqr-beam", "identified b2", "lqr-beam", NOISE, {}),
    ("  same, plant I1 +5 %", "identified b2", "lqr-beam", NOISE, {"I1": 1.05}),
)
#: (plant, camera noise) pairs whose LQG floor is printed.
CAMERAS = (("default", NOISE), ("default", QUIET), ("identified b2", NOISE))


def held(
    params: Params,
    controller: str,
    latency: float,
    seed: int,
    duration: float,
    noise: float,
    plant: Params,
) -> tuple[float, float] | None:
    """``(rms alpha, rms psi)`` over the second half (rad) if the ball is still on the
    right end, not given up, after ``duration``; None if it was lost."""
    run = tip_trial(params, controller, latency, seed, duration, noise=noise, plant=plant)
    if run.failed or run.final.contact != "rounded" or run.final.end != "right":
        return None
    half = len(run.samples) // 2
    alpha = run["alpha"][half:]
    psi = alpha + run["theta"][half:] - 0.5 * math.pi  # the encoder's theta
    return float(np.sqrt(np.mean(alpha**2))), float(np.sqrt(np.mean(psi**2)))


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
    if args.seeds < 1 or not args.duration > 0:
        ap.error("--seeds must be >= 1 and --duration > 0")
    t0 = time.perf_counter()
    results: dict[str, dict[float, int]] = {}
    print(
        f"ball held {args.duration:g} s on the tip (from alpha = {TIP_START:g} rad), of "
        f"{args.seeds} seeds, 30 ms frames, 0.25 mm noise unless stated"
    )
    print(f"{'latency (ms)':<30}" + "".join(f"{lat * 1e3:>6.0f}" for lat in LATENCIES))
    held_rms: list[tuple[float, float]] = []
    for label, plant, controller, noise, scale in ROWS:
        params = PLANTS[plant]
        simulated = params.replace(**{k: getattr(params, k) * f for k, f in scale.items()})
        rates = {}
        for lat in LATENCIES:
            runs = [
                held(params, controller, lat, s, args.duration, noise, simulated)
                for s in range(args.seeds)
            ]
            held_rms += [r for r in runs if r is not None]
            rates[lat] = sum(r is not None for r in runs)
        results[label] = rates
        print(f"{label:<30}" + "".join(f"{rates[lat]:>6d}" for lat in LATENCIES))
    floors: dict[tuple[str, str, float], dict[float, TipFloor]] = {}
    for output in OUTPUTS:
        print(f"LQG floor, rms {output} (rad), any controller on the linearized plant:")
        for plant, noise in CAMERAS:
            floor = {
                lat: tip_floor(PLANTS[plant], noise, latency=lat, output=output)
                for lat in LATENCIES
            }
            floors[(output, plant, noise)] = floor
            label = f"{plant}, {noise * 1e3:g} mm camera"
            print(f"  {label:<28}" + "".join(f"{floor[lat].rms:>6.3f}" for lat in LATENCIES))
    peaks = {p: min_peak_alpha(PLANTS[p], alpha0=0.02) for p in PLANTS}
    ideal = tip_floor(PLANTS["default"], latency=0.03, encoder_counts=1 << 40)
    unknown = tip_floor(PLANTS["default"], latency=0.03, torque_noise=1e-4)
    print(f"({time.perf_counter() - t0:.0f} s)")

    pid_fails_90 = all(results[row[0]][0.090] == 0 for row in ROWS if row[2] == "pid")
    ident = margin(results["identified b2, lqr"], args.seeds)
    beam = margin(results["identified b2, lqr-beam"], args.seeds)
    beam_off = margin(results["  same, plant I1 +5 %"], args.seeds)
    quiet = margin(results["default, lqr, 0.05 mm"], args.seeds)
    default = margin(results["default, lqr"], args.seeds)
    most = (max((r[0] for r in held_rms), default=math.nan),
            max((r[1] for r in held_rms), default=math.nan))  # fmt: skip
    worst = {o: floors[(o, "default", NOISE)] for o in OUTPUTS}

    def says(m: float) -> str:
        if m == LATENCIES[-1]:
            return f"holds at every latency tested (to {m * 1e3:.0f} ms)"
        return f"holds up to {m * 1e3:.0f} ms" if m >= 0 else "never holds"

    ok = pid_fails_90 and ident >= 0.030
    print(f"PID at 90 ms (the thesis's loop): {'fails' if pid_fails_90 else 'HOLDS'}, both plants")
    print(
        f"LQR + Kalman, default camera: identified b2 {says(ident)}; default {says(default)}; "
        f"default with the 0.05 mm camera {says(quiet)}; lqr-beam (the encoder also reads "
        f"the ball): identified b2 {says(beam)}, "
        f"{says(beam_off)} if the plant's I1 is 5 % off its model"
    )
    a30, ia30 = worst["alpha"][0.030], floors[("alpha", "identified b2", NOISE)][0.030]
    p30 = worst["psi"][0.030]
    index = (a30.rms / most[0]) ** 2 + (p30.rms / most[1]) ** 2
    print(
        f"default plant, default camera, 30 ms: any controller has rms alpha >= {a30.rms:.3f} "
        f"and rms psi >= {p30.rms:.3f} rad (0-90 ms: {worst['alpha'][0.0].rms:.2f}-"
        f"{worst['alpha'][0.090].rms:.2f}, {worst['psi'][0.0].rms:.3f}-"
        f"{worst['psi'][0.090].rms:.3f}); the runs that held here had at most {most[0]:.3f} "
        f"and {most[1]:.3f} (second halves), so (alpha/{most[0]:.3f})^2 + (psi/{most[1]:.3f})^2 "
        f"is >= {index:.1f} for any controller there, <= 2 for every run that held: "
        + (
            "no controller is to be expected to hold it with this camera"
            if index > 2
            else "the floor does not rule a controller out"
        )
    )
    print(
        f"why: the estimate of alpha is good to {a30.error:.4f} rad rms, the floor is "
        f"{a30.rms / a30.error:.0f} times that (identified b2: {ia30.rms / ia30.error:.0f}): "
        "the tuned b2 puts a zero beside the unstable pole, so the torque moves the "
        "unstable mode only by moving the ball far"
    )
    print(
        "the beam's encoder sees the ball through its reaction: with a perfect encoder and "
        f"the torque known exactly (an idealization, no rig's) the 30 ms "
        f"floor would be {ideal.alpha:.3f} rad; with 1e-4 N m rms of unknown torque per tick "
        f"{unknown.alpha:.2f} rad (lqr-beam trusts the beam's row to 1e-4 N m)"
    )
    print(
        "without noise, from alpha = 0.02 rad any torque program (<= 1 N m, full state) "
        f"lets |alpha| reach {peaks['default']:.3f} rad on the default plant, "
        f"{peaks['identified b2']:.4f} rad with identified b2"
    )
    print(
        "target (PID fails at 90 ms; LQR holds at 30 ms on identified b2, the plant where the "
        f"floor allows it): {'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
