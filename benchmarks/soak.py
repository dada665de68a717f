"""Soak test of ``flyingball serve`` on the sim: clients come and go, commands, recordings.

Starts the server (a subprocess), then for ``--duration`` s (default 10 min): WebSocket
observers join and leave every few seconds (up to 12 at once), a driver takes the lease,
moves the reference and the gain kp, and starts and stops a recording every 20 s; every
finished recording is read back (rows = the sidecar's sample count, no gap in ``t``).
Measured: RSS growth of the web and loop processes (after a 30 s warm-up), missed
deadlines (``GET /api/loop``), errors (a non-2xx answer, an ``error`` event, a lost
recording sample, a WebSocket that fails). Targets (issue 7): under 10 MB growth, at most
0.1 % missed deadlines, zero errors. Prints the figures and one summary line; exit 1 on
a miss.

    .venv/bin/python benchmarks/soak.py [--duration 600]
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import io
import itertools
import json
import random
import sys
import tempfile
import time
from pathlib import Path

import httpx
import websockets
from serve_process import rss_mb, start_server, wait_ready

ROOT = Path(__file__).resolve().parents[1]
WARMUP = 30.0  # s before the memory baseline (imports, caches, the first recordings)
MAX_GROWTH_MB = 10.0
MAX_MISSED_PCT = 0.1


async def _observer(url: str, stay: float, errors: list[str]) -> int:
    """One page: connect, read telemetry for ``stay`` s, leave; the messages it got."""
    n = 0
    try:
        async with websockets.connect(url, max_size=2**22) as ws:
            end = time.monotonic() + stay
            while time.monotonic() < end:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
                n += 1
                if msg["type"] == "error":
                    errors.append(f"ws error {msg}")
    except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as exc:
        errors.append(f"observer: {type(exc).__name__}: {exc}")
    return n


async def _observers(url: str, stop: asyncio.Event, errors: list[str], rng: random.Random):
    tasks: set[asyncio.Task] = set()
    joined = 0
    while not stop.is_set():
        if len(tasks) < 12:
            tasks.add(asyncio.create_task(_observer(url, rng.uniform(2.0, 20.0), errors)))
            joined += 1
        await asyncio.sleep(rng.uniform(0.3, 2.0))
        tasks = {t for t in tasks if not t.done()}
    await asyncio.gather(*tasks)
    return joined


def _check_recording(http: httpx.Client, rec_id: str) -> str:
    """'' if the recording is complete (rows = sidecar samples, no gap), else why not."""
    text = http.get(f"/api/recordings/{rec_id}.csv").text
    meta = http.get(f"/api/recordings/{rec_id}.json").json()
    rows = list(csv.reader(io.StringIO(text)))[1:]
    if len(rows) != meta["samples"]:
        return f"recording {rec_id}: {len(rows)} rows, sidecar says {meta['samples']}"
    t = [float(r[0]) for r in rows]
    gaps = [b - a for a, b in itertools.pairwise(t) if abs(b - a - 0.005) > 1e-6]
    return f"recording {rec_id}: {len(gaps)} gaps in t" if gaps else ""


async def _driver(base: str, stop: asyncio.Event, errors: list[str], counts: dict) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=10) as http:

        async def call(method: str, path: str, **kw) -> httpx.Response:
            r = await http.request(method, path, **kw)
            counts["requests"] += 1
            if r.status_code >= 300:
                errors.append(f"{method} {path}: {r.status_code} {r.text[:100]}")
            return r

        token = (await call("POST", "/api/driver")).json()["token"]
        auth = {"Authorization": f"Bearer {token}"}
        rec_id, rec_started = None, 0.0
        for n in itertools.count():
            if stop.is_set():
                break
            await call("PUT", "/api/reference", json={"d": 0.02 * (n % 3 - 1)}, headers=auth)
            if n % 4 == 0:
                kp = 0.004 + 0.001 * (n % 2)
                await call("PUT", "/api/gains", json={"kp": kp}, headers=auth)
            await call("GET", "/api/state")
            now = time.monotonic()
            if rec_id is None:
                rec_id = (await call("POST", "/api/recordings", json={}, headers=auth)).json()["id"]
                rec_started = now
            elif now - rec_started > 20.0:
                await call("POST", "/api/recordings/stop", headers=auth)
                counts["recordings"].append(rec_id)
                rec_id = None
            await asyncio.sleep(0.5)
        if rec_id is not None:
            await call("POST", "/api/recordings/stop", headers=auth)
            counts["recordings"].append(rec_id)
        await call("DELETE", "/api/driver", headers=auth)


async def _soak(base: str, duration: float, on_warm) -> dict:
    stop = asyncio.Event()
    errors: list[str] = []
    counts: dict = {"requests": 0, "recordings": []}
    rng = random.Random(7)
    ws_url = base.replace("http", "ws") + "/ws"
    obs = asyncio.create_task(_observers(ws_url, stop, errors, rng))
    drv = asyncio.create_task(_driver(base, stop, errors, counts))
    await asyncio.sleep(min(WARMUP, duration / 2))
    on_warm()
    await asyncio.sleep(max(0.0, duration - WARMUP))
    stop.set()
    counts["joined"] = await obs
    await drv
    return {"errors": errors, **counts}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="seconds (default 600)")
    args = ap.parse_args()
    if not args.duration >= 10.0:
        ap.error(f"--duration: must be at least 10 s, got {args.duration}")
    with tempfile.TemporaryDirectory() as data:
        proc, base = start_server(data)
        try:
            if wait_ready(base, proc) is None:
                print("the server did not start")
                return 1
            loop_pid = httpx.get(f"{base}/api/loop", timeout=10).json()["pid"]
            marks: dict = {}

            def warm() -> None:
                timing = httpx.get(f"{base}/api/loop", timeout=10).json()
                marks.update(rss0=(rss_mb(proc.pid), rss_mb(loop_pid)), loop0=timing)

            result = asyncio.run(_soak(base, args.duration, warm))
            loop1 = httpx.get(f"{base}/api/loop", timeout=10).json()
            rss1 = (rss_mb(proc.pid), rss_mb(loop_pid))
            with httpx.Client(base_url=base, timeout=10) as http:
                for rec_id in result["recordings"]:
                    if problem := _check_recording(http, rec_id):
                        result["errors"].append(problem)
                events = http.get("/api/events").json()
                state = http.get("/api/state").json()
            result["errors"] += [f"event: {e['message']}" for e in events if e["kind"] == "error"]
            if not state["loop_running"]:
                result["errors"].append(f"the loop stopped: {state['loop_failure']}")
        finally:
            proc.terminate()
            proc.wait(10)
    rss0 = marks["rss0"]
    growth = sum(rss1) - sum(rss0)
    ticks = loop1["ticks"] - marks["loop0"]["ticks"]
    missed = loop1["missed"] - marks["loop0"]["missed"]
    missed_pct = 100.0 * missed / max(ticks, 1)
    safety = [e["message"] for e in events if e["kind"] == "safety"]
    n_rec = len(result["recordings"])
    print(f"duration {args.duration:.0f} s: {result['joined']} observers joined and left, "
          f"{result['requests']} REST requests, {n_rec} recordings")  # fmt: skip
    print(f"RSS MB after warm-up: web {rss0[0]:.1f} loop {rss0[1]:.1f}; at the end: web "
          f"{rss1[0]:.1f} loop {rss1[1]:.1f}; growth {growth:+.1f} MB (target < "
          f"{MAX_GROWTH_MB:g})")  # fmt: skip
    print(f"missed deadlines: {missed}/{ticks} ({missed_pct:.4f} %, target <= {MAX_MISSED_PCT} %)")
    print(f"errors: {len(result['errors'])} (target 0); safety stops: {len(safety)}")
    for line in result["errors"][:10]:
        print(f"  {line}")
    checks = {
        f"growth<{MAX_GROWTH_MB:g}MB": growth < MAX_GROWTH_MB,
        f"missed<={MAX_MISSED_PCT}%": missed_pct <= MAX_MISSED_PCT,
        "zero errors": not result["errors"],
    }
    failed = [k for k, ok in checks.items() if not ok]
    print(f"SUMMARY soak: {'PASS' if not failed else 'FAIL ' + ', '.join(failed)} "
          f"(growth {growth:+.1f} MB, missed {missed_pct:.4f} %, errors "
          f"{len(result['errors'])})")  # fmt: skip
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
