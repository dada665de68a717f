"""Revolve through the lab over perturbed plants: completion rate and smallest normal force.

Each seed runs the ``revolve`` preset (the LQR pipeline balances the ball at 70 mm for
2 s, then the program requests the revolve with target 50 mm) in :class:`LabCore` on a
:class:`SimRig` with the full sensor model (30 ms frames, 30 ms latency, 0.25 mm noise,
0.1 px quantization, encoder counts, 0.5 ms command latency). Only the plant is
perturbed: m2, r2, I1, b1, b2, d1, r1 by U(+-5 %) (as ``benchmarks/throw_success.py``;
``--perturb dynamics``: m2, I1, b1, b2 only); the supervisor and the plan keep the
nominal set. Complete: the supervisor logs "revolve finished" (the ball within 3 mm of
50 mm on the other face for 0.5 s). Two nominal sets: the default parameters (the
thesis's tuned frictions, what the lab runs) and the same with the ball friction b2 as
identified (eq. 4.1). Target: at least 80 % complete (on the default set).

    .venv/bin/python benchmarks/revolve_success.py [--seeds N] [--perturb all|dynamics]
"""

from __future__ import annotations

import argparse
import collections
import sys
import time

import numpy as np

from server.headless import find_preset
from server.lab import LabCore, initial_state
from server.presets import Preset
from server.rig.simrig import SimRig
from sim import Params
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


def trial(preset: Preset, nominal: Params, seed: int, keys: tuple[str, ...]):
    """``(complete, min normal force in the turn (N), outcome)`` of one lab run."""
    settings = SensorSettings(torque_limit=nominal.torque_limit, **preset.sensor)
    rig = SimRig(perturbed(nominal, seed, keys), settings, seed, x0=initial_state(preset))
    core = LabCore(preset, rig=rig, params=nominal)
    n_turn, outcome = [], "timed out"
    try:
        for k in range(round(preset.length / core.period)):
            sample = core.tick(k * core.period)
            if sample["phase"] == "turn":
                n_turn.append(sample["normal_force"])
            messages = [e["message"] for e in core.drain_events() if e["kind"] != "physics"]
            if any("revolve finished" in m for m in messages):
                outcome = "done"
                break
            failed = [m.partition("revolve failed: ")[2] for m in messages if "revolve failed" in m]
            if failed or not core.safety["ok"]:
                outcome = failed[0] if failed else core.safety["reason"]
                break
    finally:
        core.close()
    return outcome == "done", min(n_turn) if n_turn else float("nan"), outcome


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
    preset = find_preset("revolve")
    for name, nominal in NOMINAL.items():
        results = [trial(preset, nominal, seed, keys) for seed in range(args.seeds)]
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
