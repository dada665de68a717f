"""The twin's cost: the loop's CPU time per tick with the model beside the rig and without.

The twin (server/twin.py) runs a python SimRig step per tick in the loop process. This
runs the same exercises on the simulated rig on the virtual clock with the preset's
``twin`` on and off, alternately in the same process (so machine noise hits both), and
reports the CPU time per ``LabCore.tick`` of each (the best of ``--repeat`` runs), the
ratio and the twin's own microseconds per tick: balance (the twin's own filter), a throw
(the model predictor's state through the flight) and the rounded end (the tip filter's).

Target: the twin adds under :data:`TARGET_US` per tick on the machine it runs on, a
twentieth of the 200 Hz loop's 5 ms tick, so that on a Raspberry Pi 4, which runs such
python code some 3-5 times slower, it stays within a quarter of the tick. The Pi 4's
own figure is not measured (docs/raspberry-pi.md). Measured on the development machine
(2 cores shared with other work): 56-123 us per tick over three runs, 1.8-3.2 times the
loop's CPU without it.

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/twin_cost.py [--repeat N]``;
exits 1 on a miss.
"""

from __future__ import annotations

import argparse
import sys
import time

from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset
from sim import Params
from sim.params import IDENTIFIED_B2

#: The twin's share of a tick at most, us (a twentieth of the 200 Hz loop's 5 ms).
TARGET_US = 250.0
#: (preset, seconds, parameters): the flat face, a throw, the rounded end (on the
#: identified ball friction, where the ball stays on the tip)
RUNS = (
    ("thesis-pid", 4.0, Params.thesis()),
    ("throw", 6.0, Params.thesis()),
    ("balance-round", 3.0, Params.thesis().replace(b2=IDENTIFIED_B2)),
)


def tick_cost(name: str, seconds: float, params: Params, twin: bool) -> float:
    """CPU seconds per tick of ``seconds`` of preset ``name`` with the twin on or off."""
    preset = Preset.from_dict({**find_preset(name).to_dict(), "twin": twin})
    lab = LabCore(preset, params=params)
    t0 = time.process_time()
    ticks = run_virtual(lab, seconds)
    return (time.process_time() - t0) / ticks


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    tick_cost("thesis-pid", 0.2, Params.thesis(), True)  # compile the rig's physics first
    worst = 0.0
    for name, seconds, params in RUNS:
        best = {True: float("inf"), False: float("inf")}
        for _ in range(args.repeat):
            for twin in (True, False):
                best[twin] = min(best[twin], tick_cost(name, seconds, params, twin))
        on, off = 1e6 * best[True], 1e6 * best[False]
        worst = max(worst, on - off)
        print(f"{name:14s} twin on {on:7.1f} us/tick, off {off:7.1f} us/tick: "
              f"ratio {on / off:4.2f}, the twin {on - off:6.1f} us/tick")  # fmt: skip
    ok = worst < TARGET_US
    verdict = "OK" if ok else "MISSED"
    print(
        f"SUMMARY twin-cost at most {worst:.0f} us per tick ({100 * worst / 5000:.1f} % of the "
        f"200 Hz tick; target < {TARGET_US:g} us): {verdict}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
