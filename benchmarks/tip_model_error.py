"""Tip balancing when the beam's model is off: lqr-beam's fallback to lqr against plain lqr.

Each seed is :func:`tip_entry_success.trial` (the lab's tip entry from hold, the ball
placed within ``--spread`` rad of the tip, 5 s more) with the controller designed on the
identified b2 and the simulated plant's beam inertia ``I1`` or motor friction ``b1``
changed (a rig identified only to about 2 %). ``lqr-beam`` reads the ball through the
beam too, so its filter needs the beam's model; when the beam turns faster than the
right model lets it (``round_balance.FALLBACK_RATE``) it balances on as ``lqr``.
*Held*: on the end all 5 s with the balancing running; *near*: within 0.1 rad all 5 s.
Targets (exit 1 below them): with the right model lqr-beam never falls back and keeps
90 % near; with each model error under which plain lqr holds 90 % of the seeds,
lqr-beam (falling back) holds 90 % too. (With ``b1`` x4 lqr too loses the ball.)

    .venv/bin/python benchmarks/tip_model_error.py [--seeds N] [--spread RAD]
"""

from __future__ import annotations

import argparse
import sys
import time

from tip_entry_success import NEAR, NEAR_TARGET, NOMINAL, TARGET, trial

#: (label, factors of the simulated plant's parameters) of each row.
ERRORS: tuple[tuple[str, dict[str, float]], ...] = (
    ("right model", {}),
    ("I1 +2 %", {"I1": 1.02}),
    ("I1 +5 %", {"I1": 1.05}),
    ("I1 -5 %", {"I1": 0.95}),
    ("b1 x4", {"b1": 4.0}),
)
CONTROLLERS = ("lqr-beam", "lqr")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--spread", type=float, default=0.01, help="placement error, rad")
    args = ap.parse_args()
    if args.seeds < 1 or not 0 < args.spread <= 0.1:
        ap.error("--seeds must be >= 1 and --spread within (0, 0.1] rad")
    params = NOMINAL["identified b2"]
    print(f"tip balancing, simulated rig, {args.seeds} seeds, the ball placed within "
          f"+-{args.spread:g} rad; the controller designed on the identified b2")  # fmt: skip
    t0 = time.perf_counter()
    ok = True
    for label, scale in ERRORS:
        plant = params.replace(**{k: getattr(params, k) * f for k, f in scale.items()})
        held = {}
        for controller in CONTROLLERS:
            runs = [
                trial(params, s, "sim", args.spread, plant=plant, controller=controller)
                for s in range(args.seeds)
            ]
            held[controller] = sum(r[0] for r in runs)
            near = sum(r[0] and r[1] <= NEAR for r in runs)
            fell_back = sum(r[4] for r in runs)
            print(f"{label:<12} {controller:<9} held {held[controller]:>3}, within {NEAR:g} rad "
                  f"{near:>3}, fell back to lqr {fell_back:>3} of {args.seeds}")  # fmt: skip
            if controller == "lqr-beam" and not scale:
                ok &= fell_back == 0 and near >= NEAR_TARGET * args.seeds
        if scale and held["lqr"] >= TARGET * args.seeds:
            ok &= held["lqr-beam"] >= TARGET * args.seeds
    print(f"({time.perf_counter() - t0:.0f} s)")
    print(
        "target (right model: no fallback, >= 90 % within 0.1 rad; each model error under "
        f"which lqr holds >= 90 %: lqr-beam holds >= 90 %): {'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
