"""Which unit reading of the thesis's PID gains (7.1) balances the model?

Runs the thesis pipeline in closed loop on ``sim.Plant`` (exact model, 200 Hz loop,
cascade motor control, camera frames every 30 ms with 30 ms latency and 0.5 mm noise,
linear estimator + 6-sample moving mean + 1.5 mm dead zone) for every candidate reading
of (7.1) and prints, per reading, whether the ball stayed on the beam and how each
reference step settled. Ends with one summary line; exits 1 if the documented reading
(``THESIS_READING``) does not balance (ball kept and within 10 mm of the reference over
the last second of every 10 s step) or if another reading also does (the choice would
not be unique).
It also says which readings meet the issue's 4 s settling target.

Usage: ``.venv/bin/python benchmarks/thesis_pid_units.py [--seed N]``

The helpers here (:class:`DelayedCamera`, :func:`run_thesis_pipeline`) are also used by
``tests/test_control_blocks.py`` and ``tests/test_kalman_lqr.py`` on shorter programs.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

import sim
from server.control.cascade import CascadeController, CascadeGains
from server.control.thesis_blocks import (
    THESIS_CASCADE_OUTER,
    THESIS_READING,
    GainReading,
    LinearEstimator,
    MovingMean,
    ThesisPID,
    readings,
)
from server.control.transforms import signed_distance

DT = 0.005
BAND = 2e-3  # settling band, m
TARGET = 4.0  # settling time target per step, s
HOLD = 10e-3  # a reading "balances" if the ball stays on and ends every step within 10 mm
PROGRAM = ((0.02, 10.0), (0.0, 10.0), (-0.02, 10.0), (0.0, 10.0))  # (d_ref m, duration s)


class Frame(NamedTuple):
    t_capture: float
    seq: int
    x: float  # world frame, m (NaN: no ball)
    y: float
    d: float  # the state's d plus noise, m (NaN off a face)


class DelayedCamera:
    """A bare test camera: samples the ball every ``period`` s, delivers it ``latency`` later.

    Gaussian noise (``noise`` m, one sigma) on x, y and, independently, on ``d``. Not the
    lab's sensor model (that lives in ``sim/``); just enough to close loops in tests.
    """

    def __init__(self, period: float = 0.030, latency: float = 0.030, noise: float = 5e-4,
                 seed: int = 0) -> None:  # fmt: skip
        self.period, self.latency, self.noise = period, latency, noise
        self.rng = np.random.default_rng(seed)
        self.next_capture = 0.0
        self.pending: deque[Frame] = deque()
        self.seq = -1
        self.latest: Frame | None = None

    def sense(self, t: float, plant: sim.Plant) -> Frame | None:
        """Call once per tick at time ``t``: capture if due, return the newest arrived frame."""
        while t + 1e-9 >= self.next_capture:
            st = plant.state
            self.seq += 1
            nx, ny, nd = self.noise * self.rng.standard_normal(3)
            self.pending.append(Frame(self.next_capture, self.seq, st.x + nx, st.y + ny, st.d + nd))
            self.next_capture += self.period
        while self.pending and self.pending[0].t_capture + self.latency <= t + 1e-9:
            self.latest = self.pending.popleft()
        return self.latest


@dataclass
class RunResult:
    t: np.ndarray
    d: np.ndarray
    d_ref: np.ndarray
    theta: np.ndarray
    tau: np.ndarray
    lost: bool
    settling: list[float] = field(default_factory=list)  # per step, s (inf: never settled)


def settling_times(
    t: np.ndarray, d: np.ndarray, d_ref: np.ndarray, band: float = BAND
) -> list[float]:
    """Per constant-reference segment: time from its start until |d - d_ref| stays in band."""
    out = []
    starts = [0, *list(np.flatnonzero(np.diff(d_ref)) + 1)]
    ends = [*starts[1:], len(t)]
    for a, b in zip(starts, ends, strict=True):
        outside = np.flatnonzero(~(np.abs(d[a:b] - d_ref[a:b]) <= band))
        if len(outside) == 0:
            out.append(0.0)
        elif outside[-1] == b - a - 1:
            out.append(math.inf)
        else:
            out.append(float(t[a + outside[-1] + 1] - t[a]))
    return out


def tail_errors(res: RunResult, window: float = 1.0) -> list[float]:
    """Per constant-reference segment: the largest |d - d_ref| in its last ``window`` s, m."""
    if res.lost:
        return [math.inf]
    ends = [*list(np.flatnonzero(np.diff(res.d_ref)) + 1), len(res.t)]
    w = round(window / DT)
    return [float(np.max(np.abs(res.d[b - w : b] - res.d_ref[b - w : b]))) for b in ends]


def run_thesis_pipeline(reading: GainReading = THESIS_READING,
                        program: tuple[tuple[float, float], ...] = PROGRAM,
                        seed: int = 0, latency: float = 0.030, noise: float = 5e-4,
                        estimator: bool = True, mean: bool = True,
                        cascade_outer: float = THESIS_CASCADE_OUTER) -> RunResult:  # fmt: skip
    """The thesis pipeline of Fig. 7.1 on the exact model; ball starts at rest at d = 0."""
    plant = sim.Plant(sim.Params.thesis(), x0={"contact": "flat", "theta": 0.0,
                      "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}, max_step=DT)  # fmt: skip
    camera = DelayedCamera(latency=latency, noise=noise, seed=seed)
    est, avg = LinearEstimator(enabled=estimator), MovingMean(enabled=mean)
    pid = ThesisPID(reading=reading)
    p = plant.params
    gains = CascadeGains.for_rotor(p.I1 + p.m2 * p.R**2 + p.I2, p.b1, outer=cascade_outer)
    cascade = CascadeController(gains)
    refs = np.concatenate([np.full(round(dur / DT), r) for r, dur in program])
    n = len(refs)
    log = {k: np.full(n, np.nan) for k in ("t", "d", "theta", "tau")}
    last_seq, lost = -1, False
    for k in range(n):
        t = k * DT
        st = plant.state
        frame = camera.sense(t, plant)
        if st.contact != "flat":
            lost = True
            break
        tau = 0.0
        if frame is not None and not math.isnan(frame.x):
            d_cam = signed_distance(frame.x, frame.y, st.theta)
            d_hat = avg.update(est.update(d_cam, frame.seq != last_seq))
            last_seq = frame.seq
            theta_ref = pid.update(refs[k], d_hat, DT)
            tau = cascade.update(theta_ref, st.theta, st.theta_dot, DT)
        log["t"][k], log["d"][k], log["theta"][k], log["tau"][k] = t, st.d, st.theta, tau
        plant.step(tau, DT)
    result = RunResult(log["t"], log["d"], refs, log["theta"], log["tau"], lost)
    result.settling = (
        [math.inf] * len(program) if lost else settling_times(result.t, result.d, refs)
    )
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--outer", type=float, default=THESIS_CASCADE_OUTER,
                    help="cascade angle-loop bandwidth, 1/s")  # fmt: skip
    args = ap.parse_args()
    print(f"cascade angle loop {args.outer:g} 1/s; steps 0 -> +20 -> 0 -> -20 -> 0 mm, 10 s each")
    print(f"{'reading':12s} {'rad/m':>8s} {'lost':>5s}  settling to +-2 mm per step (s)"
          "   max|d - d_ref| in each step's last 1 s (mm)")  # fmt: skip
    balancing, fast = [], []
    for r in readings():
        res = run_thesis_pipeline(r, seed=args.seed, cascade_outer=args.outer)
        tails = tail_errors(res)
        err = "-" if res.lost else " ".join(f"{1e3 * e:5.1f}" for e in tails)
        steps = " ".join(f"{s:5.2f}" for s in res.settling)
        print(f"{r.name:12s} {r.scale:8.4g} {res.lost!s:>5s}  {steps}   {err}")
        if all(e < HOLD for e in tails):
            balancing.append(r)
            if all(s < TARGET for s in res.settling):
                fast.append(r)
    good = balancing == [THESIS_READING]
    names = ", ".join(r.name for r in balancing) or "none"
    print(f"SUMMARY readings that balance: {names} (within {TARGET:g} s: "
          f"{', '.join(r.name for r in fast) or 'none'}); documented {THESIS_READING.name}: "
          f"{'OK' if good else 'MISSED'}")  # fmt: skip
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
