"""Per-cycle cost of the moteus driver over the virtual bus with the emulated controller.

Measures ``SyncMoteusMotor.cycle`` (command + query: moteus library + python-can
virtual bus + the emulator's reply thread + a persistent event loop), the query-only
``SyncMoteusMotor.query``, a whole tick of :class:`HardwareRig` (query at ``read``, one
command at ``command``) and, for comparison, the bare ``transport.cycle`` of the library
on the same bus. Target: mean <= 2 ms per cycle (a 200 Hz loop spends at most 40 % of
its period on the motor).
"""

from __future__ import annotations

import asyncio
import statistics
import sys
import time
import uuid

import numpy as np

from server.rig.moteus_emu import EmulatedMoteus
from server.rig.motor import SyncMoteusMotor
from server.rig.motor_config import MotorConfig
from server.rig_io import MotorCommand

N = 3000
TARGET_MS = 2.0


def main() -> int:
    emu = EmulatedMoteus(f"bench-{uuid.uuid4().hex}")
    motor = SyncMoteusMotor(MotorConfig(), emu.make_transport)
    hold = MotorCommand(position=0.0, kp=0.5, kd=0.02, max_torque=0.5)
    try:
        for _ in range(200):
            motor.cycle(hold)
        ours, query, tick = [], [], []
        for _ in range(N):
            t0 = time.perf_counter()
            motor.cycle(hold)
            t1 = time.perf_counter()
            motor.query()
            t2 = time.perf_counter()
            motor.cycle(hold)
            ours.append(t1 - t0)
            query.append(t2 - t1)
            tick.append(time.perf_counter() - t1)
            emu.advance(0.005)
        raw_cmd = motor.motor.make_command(hold)
        loop: asyncio.AbstractEventLoop = motor._loop
        bare = []
        for _ in range(N):
            t0 = time.perf_counter()
            loop.run_until_complete(motor.motor.transport.cycle([raw_cmd]))
            bare.append(time.perf_counter() - t0)
    finally:
        motor.close()
        emu.close()
    rows = (
        ("SyncMoteusMotor.cycle", ours),
        ("SyncMoteusMotor.query", query),
        ("tick (query + cycle)", tick),
        ("bare transport.cycle", bare),
    )
    for name, samples in rows:
        ms = np.array(samples) * 1e3
        print(
            f"{name:24s} mean {ms.mean():.3f} ms  median {statistics.median(ms):.3f} ms  "
            f"p99 {np.percentile(ms, 99):.3f} ms  max {ms.max():.3f} ms  (n = {N})"
        )
    mean = float(np.mean(ours)) * 1e3
    ok = mean <= TARGET_MS
    print(f"motor cycle mean {mean:.3f} ms (target <= {TARGET_MS} ms): {'OK' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
