#!/usr/bin/env python3
"""Solve the default parameters' revolve family and write server/data/revolve_plans.json.

Run it after a change to the model, the default parameters or the turn's problem
(tests/test_turn_plan.py fails until the shipped plans match the code again):

    .venv/bin/python scripts/ship_plans.py
"""

from __future__ import annotations

import time

from server.plans import SHIPPED, write_shipped


def main() -> None:
    started = time.perf_counter()
    records = write_shipped()
    for record in sorted(records.values(), key=lambda r: r["scale"]):
        print(f"b2 x {record['scale']:<5g} n_min {record['n_min']:.2f} N, "
              f"{record['iterations']} iterations")  # fmt: skip
    print(f"{len(records)} plans in {time.perf_counter() - started:.1f} s -> {SHIPPED}")


if __name__ == "__main__":
    main()
