"""The one fixed-rate control loop, on a virtual or a wall clock, with its watchdog.

``core`` is anything with ``period`` (s), ``tick(t) -> sample`` and ``safe_stop()``
(in practice :class:`server.lab.LabCore`): one tick reads the rig, estimates,
controls, commands and returns a telemetry sample.

- :func:`run_virtual`: ticks at ``t_k = k * period`` as fast as the CPU allows;
  deterministic for a seed. Used by ``flyingball run`` and the tests.
- :func:`run_realtime`: ticks on absolute deadlines of ``time.perf_counter`` (sleep,
  then spin for the last ``spin`` seconds, as NOTES.md measured best), counts missed
  deadlines and re-bases after an overrun; more than ``max_missed`` consecutive missed
  deadlines, or an exception from the tick, stops the rig and reports why.
- :func:`run_for_life`: :func:`run_realtime` again after each trip, the loop time going
  on from where it stopped: it is monotonic for the life of the server (the
  supervisor's timeouts, programs and recordings all count on it).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol


class Core(Protocol):
    period: float
    t_next: float  # loop time of the next tick, s (0 before the first)

    def tick(self, t: float) -> dict[str, Any]: ...

    def safe_stop(self, reason: str = "") -> None: ...


def run_virtual(
    core: Core,
    duration: float,
    on_sample: Callable[[dict[str, Any]], None] | None = None,
    progress: bool = False,
    until: Callable[[dict[str, Any]], bool] | None = None,
) -> int:
    """Run ``duration`` seconds of loop time from the core's next tick (a core run again
    goes on where it stopped: its time never goes back), or until ``until(sample)`` is
    true; returns the number of ticks run."""
    n = round(duration / core.period)
    t0 = core.t_next
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="tick", desc="simulating", mininterval=0.5)
    ticks = 0
    for k in range(n):
        sample = core.tick(t0 + k * core.period)
        ticks += 1
        if on_sample is not None:
            on_sample(sample)
        if bar is not None:
            bar.update(1)
        if until is not None and until(sample):
            break
    if bar is not None:
        bar.close()
    return ticks


@dataclass
class LoopStats:
    """Timing of a real-time run (lateness = start of a tick after its deadline)."""

    ticks: int = 0
    missed: int = 0  # ticks that started more than one period late
    consecutive_missed: int = 0
    lateness: list[float] = field(default_factory=list)  # s, a bounded recent window
    tripped: str = ""
    t_next: float = 0.0  # loop time of the next tick, s

    def record(self, late: float, period: float, keep: int = 20000) -> None:
        self.ticks += 1
        self.lateness.append(late)
        if len(self.lateness) > keep:
            del self.lateness[: keep // 2]
        if late > period:
            self.missed += 1
            self.consecutive_missed += 1
        else:
            self.consecutive_missed = 0


def run_realtime(
    core: Core,
    stop: threading.Event,
    on_tick: Callable[[dict[str, Any], LoopStats], None] | None = None,
    max_missed: int = 5,
    spin: float = 3e-4,
    clock: Callable[[], float] = time.perf_counter,
    t0: float = 0.0,
) -> LoopStats:
    """Tick ``core`` on the wall clock until ``stop`` is set or the watchdog trips; the
    first tick is at loop time ``t0``."""
    stats = LoopStats(t_next=t0)
    period = core.period
    start = clock()
    k = 0
    while not stop.is_set():
        deadline = start + k * period
        now = clock()
        if deadline - now > spin:
            time.sleep(deadline - now - spin)
        while clock() < deadline:
            pass
        late = clock() - deadline
        stats.record(late, period)
        t = t0 + k * period
        stats.t_next = t + period
        try:
            sample = core.tick(t)
        except Exception as exc:  # the rig or a controller failed: stop safely, say why
            stats.tripped = f"loop error: {type(exc).__name__}: {exc}"
            core.safe_stop(stats.tripped)
            break
        if stats.consecutive_missed > max_missed:
            stats.tripped = f"watchdog: {stats.consecutive_missed} consecutive deadlines missed"
            core.safe_stop(stats.tripped)
            break
        if on_tick is not None:
            on_tick(sample, stats)
        k += 1
        behind = clock() - (start + k * period)
        if behind > period:  # re-base after an overrun instead of bursting to catch up
            skipped = math.floor(behind / period)
            start += skipped * period
    return stats


def run_for_life(
    core: Core,
    stop: threading.Event,
    on_tick: Callable[[dict[str, Any], LoopStats], None] | None = None,
    on_trip: Callable[[str], None] | None = None,
    pause: float = 1.0,
    clock: Callable[[], float] = time.perf_counter,
    idle: Callable[[], None] | None = None,
) -> None:
    """:func:`run_realtime` until ``stop`` is set; after a trip (the core already in its
    safe state) tell ``on_trip``, rest ``pause`` seconds (calling ``idle`` every 20 ms)
    and go on at the loop time where it stopped, never back at 0."""
    t_next = 0.0
    while not stop.is_set():
        stats = run_realtime(core, stop, on_tick, clock=clock, t0=t_next)
        t_next = stats.t_next
        if stats.tripped:
            if on_trip is not None:
                on_trip(stats.tripped)
            deadline = time.monotonic() + pause
            while time.monotonic() < deadline and not stop.wait(min(0.02, pause)):
                if idle is not None:
                    idle()
