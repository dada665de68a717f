"""What the tip balancing receives when the carry onto the end hands over, per seed.

Each seed runs :func:`server.trials.onto_end_trial` (identified b2, the default camera,
``--rig sim`` or ``emulated``) and reads, every tick, the rig's true ball beside the
behaviour's estimate: the carry's :class:`~server.control.model_predictor.ModelPredictor`
until the handover, the tip balancing's filter after it. It prints the true beam angle
off upright and rate, the true ``alpha`` and ``alpha_dot`` and the estimate's errors at
the profile's end and at the handover, the largest true ``|alpha|``, beam rate and
estimate error over the next 0.5 s, and how the run ended (docs/manoeuvres.md, "Onto
the end", has the figures).

    .venv/bin/python benchmarks/carry_handover.py [--seeds 0,1,2] [--rig sim|emulated]
"""

from __future__ import annotations

import argparse
import math

from server.control.onto_end import OntoEndBehaviour, carry_duration
from server.lab import LabCore
from server.trials import onto_end_trial
from sim import Params
from sim.params import IDENTIFIED_B2

AFTER = 0.5  # s after the handover that are summarized
RUN = 16.0  # s of each run (as benchmarks/onto_end_success.py)


def estimate(b: OntoEndBehaviour) -> tuple[float, float]:
    """The behaviour's ``(alpha, alpha_dot)`` now (NaN while its ball is not on the end)."""
    if b.phase == "balance_round":
        st = b.tip.state_estimate()
        return (st.alpha, st.alpha_dot) if st is not None else (math.nan, math.nan)
    st = b.predictor.plant.state
    return (st.alpha, st.alpha_dot) if st.contact == "rounded" else (math.nan, math.nan)


def record(seed: int, rig: str) -> tuple[list[tuple], str]:
    """Per tick of the manoeuvre ``(t, phase, theta - pi/2, theta_dot, alpha, alpha_dot,
    alpha estimated, alpha_dot estimated)`` (true values from the rig) and the failure."""
    rows: list[tuple] = []

    def watch(core: LabCore) -> None:
        b = core.supervisor.behaviour
        if not isinstance(b, OntoEndBehaviour):
            return
        tr = core.rig.truth()
        on = tr.contact == "rounded"
        a, ad = (tr.alpha, tr.alpha_dot) if on else (math.nan, math.nan)
        rows.append((core.t, b.phase, tr.theta - 0.5 * math.pi, tr.theta_dot, a, ad,
                     *estimate(b)))  # fmt: skip

    params = Params.thesis().replace(b2=IDENTIFIED_B2)
    run = onto_end_trial(params, seed, RUN, rig=rig, watch=watch)
    return rows, run.failed


def line(r: tuple) -> str:
    return (f"beam {r[2]:+.3f} rad {r[3]:+.2f} rad/s, alpha {r[4]:+.3f} rad {r[5]:+.2f} rad/s,"
            f" estimate off by {r[6] - r[4]:+.3f} rad {r[7] - r[5]:+.2f} rad/s")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--rig", choices=("sim", "emulated"), default="sim")
    args = ap.parse_args()
    for seed in (int(s) for s in args.seeds.split(",")):
        rows, failed = record(seed, args.rig)
        carry = [r for r in rows if r[1] == "carry"]
        tip = [r for r in rows if r[1] == "balance_round"]
        on_tip = tip[-1][0] - tip[0][0] if tip else 0.0
        print(f"seed {seed}: {failed or 'no failure'}, {on_tip:.2f} s on the tip")
        if not carry:
            continue
        end = [r for r in rows if r[0] - carry[0][0] >= carry_duration() - 1e-9]
        if end:
            print(f"  profile's end: {line(end[0])}")
        if tip:
            print(f"  handover:      {line(tip[0])}")
            nxt = [r for r in tip if r[0] - tip[0][0] <= AFTER]
            fell = any(math.isnan(r[4]) for r in nxt)
            peak = "off the end" if fell else f"{max(abs(r[4]) for r in nxt):.3f} rad"
            err = max((abs(r[6] - r[4]) for r in nxt if not math.isnan(r[4])), default=math.nan)
            rate = max(abs(r[3]) for r in nxt)
            print(f"  next {AFTER:g} s: max |alpha| {peak}, max |beam rate| {rate:.2f} rad/s, "
                  f"max |alpha error| {err:.3f} rad")  # fmt: skip


if __name__ == "__main__":
    main()
