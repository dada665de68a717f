"""Into rounded-end balancing from hold, through the lab: how often the placed ball is held.

Each seed runs LabCore with the LQR tip balancing on the simulated rig (the full sensor
model) or, with ``--rig emulated``, on the emulated one (the real moteus driver over the
virtual CAN bus, the rendered camera and its detector): the ball on the level beam in
hold, ``balance_round`` pressed (the rig's hand takes the ball off, the beam presents the
tip and waits 2 s), then ``place_tip`` at an alpha drawn per seed within ``--spread``
(a hand's error, rad), and 5 s more. *Held*: the ball on the end all 5 s with the
balancing running (no failure, no trip). Both the default parameters and the identified
b2 (eq. 4.1), plant and controller alike; the target (:data:`TARGET`) is on the
identified b2, with which the tip is balanceable with the default camera (with the
tuned b2 no controller holds it there: docs/manoeuvres.md).

    .venv/bin/python benchmarks/tip_entry_success.py [--seeds N] [--rig sim|emulated]
        [--spread RAD]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from server.control.tip_limits import tip_floor
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset
from sim import Params
from sim.params import IDENTIFIED_B2

#: Held 5 s after placement, of the seeds with the identified b2.
TARGET = 0.9
#: Held within :data:`NEAR` of the tip all 5 s, of the seeds with the identified b2.
NEAR_TARGET = 0.9
NEAR = 0.1  # rad
HOLD = 5.0  # s on the end after the placement
PRESET = {"name": "tip-entry", "pipeline": "lqr", "initial_mode": "hold",
          "modes": ["hold", "balance", "balance_round"]}  # fmt: skip
NOMINAL = {
    "default": Params.thesis(),
    "identified b2": Params.thesis().replace(b2=IDENTIFIED_B2),
}


def trial(params: Params, seed: int, rig: str, spread: float) -> tuple[bool, float, float, str]:
    """``(held, max |alpha|, rms alpha over the hold, why not)`` for one seed."""
    alpha0 = float(np.random.default_rng(seed).uniform(-spread, spread))
    lab = LabCore(Preset.from_dict(PRESET), rig=rig, seed=seed, params=params)
    rows: list[dict] = []
    try:
        run_virtual(lab, 0.3)
        lab.apply({"type": "mode", "mode": "balance_round"})
        run_virtual(lab, 2.0)
        lab.apply({"type": "place_tip", "alpha": alpha0})
        run_virtual(lab, HOLD, rows.append)
        events = [e["message"] for e in lab.drain_events() if e["kind"] == "safety"]
    finally:
        lab.close()
    alpha = np.abs([r["alpha"] for r in rows])
    held = all(r["mode"] == "balance_round" and r["contact"] == "rounded" for r in rows)
    why = "" if held else (events or ["left the end"])[0]
    return held, float(np.nanmax(alpha)), float(np.sqrt(np.nanmean(alpha**2))), why


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--rig", choices=("sim", "emulated"), default="sim")
    ap.add_argument("--spread", type=float, default=0.01, help="placement error, rad")
    args = ap.parse_args()
    print(f"balance_round from hold on the {args.rig} rig, {args.seeds} seeds, the ball placed "
          f"within +-{args.spread:g} rad of the tip; held = {HOLD:g} s on the end")  # fmt: skip
    t0 = time.perf_counter()
    held, near = {}, {}
    for name, params in NOMINAL.items():
        results = [trial(params, s, args.rig, args.spread) for s in range(args.seeds)]
        held[name] = sum(r[0] for r in results) / args.seeds
        near[name] = sum(r[0] and r[1] <= NEAR for r in results) / args.seeds
        peaks = [r[1] for r in results if r[0]]
        rms = [r[2] for r in results if r[0]]
        why = sorted({r[3] for r in results if r[3]})
        print(f"{name}: held {held[name]:.0%}, within {NEAR:g} rad {near[name]:.0%}" + (
            f"; max |alpha| median {np.median(peaks):.3f} rad, max {max(peaks):.3f} rad"
            f"; rms alpha median {np.median(rms):.4f} rad, max {max(rms):.4f} rad"
            if peaks else "") + (f"; lost: {', '.join(why)}" if why else ""))  # fmt: skip
    print(f"({time.perf_counter() - t0:.0f} s)")
    floor = tip_floor(NOMINAL["identified b2"], latency=0.03).alpha
    ok = held["identified b2"] >= TARGET and near["identified b2"] >= NEAR_TARGET
    print(f"tip entry ({args.rig} rig): identified b2 held {held['identified b2']:.0%}, "
          f"within {NEAR:g} rad {near['identified b2']:.0%}, default {held['default']:.0%} "
          f"(targets >= {TARGET:.0%} held, >= {NEAR_TARGET:.0%} within {NEAR:g} rad with "
          f"identified b2; LQG floor on rms alpha {floor:.4f} rad): "
          f"{'PASS' if ok else 'FAIL'}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
