"""Speed of the simulation core: real-time factor of one rollout, batch throughput.

Targets (issue 2): one rollout at 1 kHz steps at least 100x faster than real time;
``sim.batch`` at least 5e6 state-steps per second for N = 1000 (the numba kernel; the
numpy path is printed for comparison). Times are CPU time of this process
(``time.process_time``), best of several repeats, so other work on the machine disturbs
them less. The numba kernel's first call is timed in fresh processes: once with an
empty numba cache (the compile) and once more with that cache (a later session's
start). Exits 1 if a target is missed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from sim import Params, Plant, simulate
from sim.batch import BatchPlant

DT = 1e-3
X0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.02, "d_dot": 0.0}


def _best(run, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        run()
        best = min(best, time.process_time() - t0)
    return best


def plant_loop(steps: int = 5000) -> float:
    """Seconds per step of the control-loop path: PD on the beam, Plant.step, read state."""
    plant = Plant(Params.thesis(), x0=X0)

    def run() -> None:
        plant.reset(X0)
        for _ in range(steps):
            st = plant.step(-0.05 * (20.0 * plant.th + 2.0 * plant.thd), DT)
        assert st.contact == "flat"

    return _best(run) / steps


def simulate_run(seconds: float = 2.0) -> float:
    """Seconds per step of sim.simulate, which also records 14 arrays per sample."""
    return _best(lambda: simulate(X0, 0.0, seconds), repeats=3) / round(seconds / DT)


def batch_throughput(kernel: str, n: int = 1000, steps: int = 200) -> float:
    """State-steps per second of BatchPlant on N balancing rollouts (no events)."""
    rng = np.random.default_rng(0)
    x0s = [dict(X0, d=float(d)) for d in rng.uniform(-0.01, 0.01, n)]
    batch = BatchPlant(x0s, kernel=kernel)
    batch.step(0.0, DT)  # compiles (or loads) the kernel outside the timing

    def run() -> None:
        for _ in range(steps):
            batch.step(-0.05 * (20.0 * batch.th + 2.0 * batch.thd), DT)

    return n * steps / _best(run, repeats=5)


_FIRST_CALL = """
import time
from sim.batch import BatchPlant
batch = BatchPlant([{"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}])
t0 = time.perf_counter()
batch.step(0.0, 1e-3)
print(time.perf_counter() - t0)
"""


def first_call_seconds() -> tuple[float, float]:
    """Wall time of the first compiled step: with an empty numba cache, then with it."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        run = [sys.executable, "-c", _FIRST_CALL]
        cold, warm = (float(subprocess.run(run, env=env, capture_output=True, text=True,
                                           check=True).stdout) for _ in range(2))  # fmt: skip
    return cold, warm


def main() -> int:
    per_step = plant_loop()
    rtf = DT / per_step
    sim_rtf = DT / simulate_run()
    cold, warm = first_call_seconds()
    throughput = batch_throughput("numba")
    numpy_throughput = batch_throughput("numpy")
    ok_rtf, ok_batch = rtf >= 100.0, throughput >= 5e6
    print(
        f"Plant.step at 1 kHz (control-loop path): {per_step * 1e6:.1f} us/step, "
        f"real-time factor {rtf:.0f}x (target >= 100x) {'ok' if ok_rtf else 'MISSED'}"
    )
    print(f"sim.simulate (records every sample): real-time factor {sim_rtf:.0f}x (no target)")
    print(f"sim.batch N=1000, numba kernel: {throughput:.3g} state-steps/s (target >= 5e6) "
          f"{'ok' if ok_batch else 'MISSED'}")  # fmt: skip
    print(f"sim.batch N=1000, numpy path: {numpy_throughput:.3g} state-steps/s (no target)")
    print(f"numba kernel first call: {cold:.1f} s compiling (empty cache), "
          f"{warm:.2f} s from the cache (no target)")  # fmt: skip
    status = "PASS" if ok_rtf and ok_batch else "FAIL"
    print(f"sim_speed {status}: rtf {rtf:.0f}x/100x, batch {throughput:.2g}/5e6 state-steps/s")
    return 0 if status == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
