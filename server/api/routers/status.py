"""What the lab is doing: ``/healthz``, the state every page shows, loop timing, events."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter

from server.api.deps import LabDep

TELEMETRY_STALE = 1.0  # s without a batch from the loop (30 a second) before healthz fails

router = APIRouter()


@router.get("/healthz")
async def healthz(lab: LabDep) -> dict[str, Any]:
    """``ok`` only while the loop runs and its telemetry is fresh (a batch within
    ``TELEMETRY_STALE`` s): a stuck reader or a frozen loop shows here."""
    running = bool(lab.runtime and lab.runtime.running)
    age = time.monotonic() - lab.runtime.last_batch if lab.runtime else None
    fresh = age is not None and age < TELEMETRY_STALE
    return {"ok": running and fresh, "loop": running, "telemetry_fresh": fresh,
            "telemetry_age": age, "batches": lab.batches}  # fmt: skip


@router.get("/api/state")
async def get_state(lab: LabDep) -> dict[str, Any]:
    return lab.state()


@router.get("/api/loop")
async def loop_timing(lab: LabDep) -> dict[str, Any]:
    """Loop timing: tick and missed-deadline counts, recent lateness (s) for benchmarks."""
    return {
        **lab.loop_counts,
        "period": lab.runtime.period if lab.runtime else None,
        "pid": lab.runtime.pid if lab.runtime else None,
        "slow_clients_dropped": lab.hub.disconnected_slow,
        "lateness": list(lab.lateness),
    }


@router.get("/api/events")
async def get_events(lab: LabDep) -> list[dict[str, Any]]:
    return list(lab.events)
