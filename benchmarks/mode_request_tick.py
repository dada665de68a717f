"""The loop's CPU time for the tick that accepts each mode request, and for the ticks after.

The loop process applies a command between two ticks (``LabCore.apply``, then the next
``LabCore.tick``), so a behaviour whose controller is designed when the mode is entered
delays that tick by the design's time: 35 ms on a 5 ms tick would be seven missed ticks
with the beam moving. This runs each request on the simulated rig on the virtual clock
(``server.loop.run_virtual``) and measures ``time.process_time`` around the apply plus
the first tick ("accept"), the worst of the :data:`AFTER` ticks that follow, and the
median tick before the request ("base"), in the same run.

Each run is a fresh spawned process (the loop process of a server is one): a design
cached by an earlier run in the same process cannot hide a design done in the tick. Each
command is first prepared by :func:`server.commands.prepare` in this process, as the web
side does before it reaches the loop (a throw's plan; the designs a request makes).
Each request is run ``--repeat`` times; the best is kept
(machine noise only adds).

Target: the accepting tick costs at most :data:`TARGET_MS` more than the median tick,
a fifth of the 200 Hz loop's 5 ms (a Raspberry Pi 4, some 3-5 times slower on such
python code, then stays within the tick). A rebuild of the whole exercise in hold (an
activation, a new ball friction b2 from the calibration page) has :data:`REBUILD_MS`:
the beam is held level, and one tick late by a tick is no missed deadline.

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/mode_request_tick.py [--repeat N]``;
exits 1 on a miss.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import statistics
import sys
import time
from typing import Any

#: The accepting tick's cost beyond the median tick at most, ms.
TARGET_MS = 1.0
#: The same for a rebuild of the exercise in hold (its requests in :data:`REBUILDS`), ms.
REBUILD_MS = 5.0
REBUILDS = ("activate", "b2 in use")
#: Ticks measured after the accepting one (0.5 s at 200 Hz: a drop's release is in them).
AFTER = 100
_ALL = ["hold", "balance", "balance_round", "throw", "revolve", "stop"]
#: (name, preset, modes (None: the preset's), initial mode, settle s, command)
REQUESTS: tuple[tuple[str, str, list[str] | None, str, float, dict[str, Any]], ...] = (
    ("balance lqr", "lqr", None, "hold", 0.5, {"type": "mode", "mode": "balance"}),
    ("balance thesis", "thesis-pid", None, "hold", 0.5, {"type": "mode", "mode": "balance"}),
    ("tip entry", "lqr", _ALL, "hold", 0.5, {"type": "mode", "mode": "balance_round"}),
    ("carry", "lqr", _ALL, "balance", 1.5, {"type": "mode", "mode": "balance_round"}),
    ("throw", "throw", None, "balance", 1.5, {"type": "mode", "mode": "throw"}),
    ("throw elsewhere", "lqr", _ALL, "balance", 1.5,
     {"type": "mode", "mode": "throw", "release": -0.04, "target": 0.03}),
    ("revolve", "revolve", None, "balance", 1.5, {"type": "mode", "mode": "revolve"}),
    ("revolve to 3 cm", "revolve", None, "balance", 1.5,
     {"type": "mode", "mode": "revolve", "target": 0.03}),
    ("gains lqr", "lqr", None, "balance", 1.0, {"type": "gains", "values": {"q_d": 1.5e5}}),
    ("gains pid", "thesis-pid", None, "balance", 1.0, {"type": "gains", "values": {"kp": 0.005}}),
    ("drop", "lqr", None, "hold", 0.5, {"type": "drop", "d": 0.03}),
    ("calibrate", "lqr", None, "hold", 0.5, {"type": "ball_friction", "action": "start"}),
    ("stop", "lqr", None, "balance", 1.0, {"type": "mode", "mode": "stop"}),
    # the exercise itself: another (its every mode) activated, a new b2 put in use
    ("activate", "lqr", None, "hold", 0.5, {"type": "preset", "preset": "throw"}),
    ("b2 in use", "lqr", _ALL, "hold", 0.5,
     {"type": "ball_friction", "action": "use", "b2": 2.574e-6, "preset": "lqr"}),
)  # fmt: skip


def exercise(index: int):
    """``REQUESTS[index]``'s exercise: its preset with the modes and initial mode given."""
    from server.headless import find_preset
    from server.presets import Preset

    _, name, modes, initial, *_ = REQUESTS[index]
    data = {**find_preset(name).to_dict(), "initial_mode": initial}
    if modes is not None:
        data["modes"] = modes
    return Preset.from_dict(data)


def prepared(index: int) -> dict[str, Any]:
    """``REQUESTS[index]``'s command as the web side sends it: through
    :func:`server.commands.prepare` (a throw's plan, the designs), knowing the loop's
    gains (the preset's: none changed yet) and period, in this process, not the loop's."""
    from server.commands import LoopView, prepare
    from server.headless import find_preset
    from sim import Params

    command, preset, params = REQUESTS[index][-1], exercise(index), Params.thesis()
    loop = LoopView(preset.pipeline, preset.gain_values(), 1 / 200.0)
    if command["type"] == "preset":  # the other exercise, with every mode
        other = {**find_preset(command["preset"]).to_dict(), "modes": _ALL}
        return prepare({**command, "preset": other}, params, loop=loop)
    if command.get("action") == "use":  # a new b2: planned and designed as its router does
        planned = prepare(
            {"type": "preset", "preset": preset.to_dict()}, params.replace(b2=command["b2"]),
            loop=loop,
        )  # fmt: skip
        return {**command, **{k: planned[k] for k in ("plans", "revolve", "designs")}}
    return prepare(command, params, loop=loop)


def measure(index: int, command: dict[str, Any]) -> tuple[float, float, float]:
    """Apply ``command`` once in ``REQUESTS[index]``'s exercise: (accept, worst after,
    median before), s of CPU."""
    from server.lab import LabCore
    from server.loop import run_virtual

    settle = REQUESTS[index][4]
    lab = LabCore(exercise(index))
    run_virtual(lab, settle - 0.5)
    before = []
    for _ in range(100):
        t0 = time.process_time()
        run_virtual(lab, lab.period)
        before.append(time.process_time() - t0)
    t0 = time.process_time()
    lab.apply(command)
    run_virtual(lab, lab.period)
    accept = time.process_time() - t0
    after = []
    for _ in range(AFTER):
        t0 = time.process_time()
        run_virtual(lab, lab.period)
        after.append(time.process_time() - t0)
    return accept, max(after), statistics.median(before)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=[], help="the requests to run, by name")
    args = ap.parse_args()
    worst_name, worst_extra, missed = "", -1.0, []
    spawn = multiprocessing.get_context("spawn")
    for i, (label, *_) in enumerate(REQUESTS):
        if args.only and label not in args.only:
            continue
        runs = []
        command = prepared(i)
        for _ in range(args.repeat):  # a fresh process each: no design cached by a run
            with concurrent.futures.ProcessPoolExecutor(1, mp_context=spawn) as pool:
                runs.append(pool.submit(measure, i, command).result())
        accept, after, base = (min(r[k] for r in runs) for k in range(3))
        extra = accept - base
        target = REBUILD_MS if label in REBUILDS else TARGET_MS
        if 1e3 * extra > target:
            missed.append(label)
        if extra > worst_extra and label not in REBUILDS:
            worst_name, worst_extra = label, extra
        print(
            f"{label:15s} accept {1e3 * accept:6.2f} ms, worst of the next {AFTER} "
            f"{1e3 * after:6.2f} ms, median before {1e3 * base:5.2f} ms: "
            f"+{1e3 * extra:6.2f} ms (target <= {target:g} ms)"
        )
    print(
        f"SUMMARY mode-request tick: worst +{1e3 * worst_extra:.2f} ms over the median tick "
        f"({worst_name}; target <= {TARGET_MS:g} ms, a fifth of the 5 ms tick; rebuilds in "
        f"hold <= {REBUILD_MS:g} ms): {'MISSED ' + ', '.join(missed) if missed else 'OK'}"
    )
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
