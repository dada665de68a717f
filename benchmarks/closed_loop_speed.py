"""Closed-loop speed: a 10 s thesis-pid run on the virtual clock against real time.

Prints the real-time factor of the whole loop (SimRig physics + sensors + supervisor +
telemetry) and, as a machine-noise baseline measured in the same run, the open-loop
plant alone at the same 5 ms steps. Target (issue 3): at least 50x real time.

Usage: ``.venv/bin/python benchmarks/closed_loop_speed.py [--repeat N]``
"""

from __future__ import annotations

import argparse
import sys
import time

from server.headless import find_preset
from server.lab import LabCore
from server.loop import run_virtual
from sim import Plant

TARGET = 50.0
DURATION = 10.0


def closed_loop() -> float:
    core = LabCore(find_preset("thesis-pid"))
    t0 = time.process_time()
    run_virtual(core, DURATION)
    return DURATION / (time.process_time() - t0)


def plant_only() -> float:
    plant = Plant()
    t0 = time.process_time()
    for _ in range(round(DURATION / 0.005)):
        plant.step(0.0, 0.005)
    return DURATION / (time.process_time() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    loop = max(closed_loop() for _ in range(args.repeat))
    base = max(plant_only() for _ in range(args.repeat))
    print(f"closed loop (thesis-pid, 200 Hz, 10 s): {loop:7.1f}x real time   target >= {TARGET:g}x")
    print(f"baseline: plant alone, 5 ms steps:      {base:7.1f}x real time")
    print(f"loop / plant-only ratio:                {loop / base:7.2f}")
    ok = loop >= TARGET
    verdict = "OK" if ok else "MISSED"
    print(f"SUMMARY closed-loop {loop:.1f}x real time (target {TARGET:g}x): {verdict}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
