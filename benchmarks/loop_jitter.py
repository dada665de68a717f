"""Loop timing of ``flyingball serve`` idle and under web load, telemetry latency, memory.

Starts the server on the sim (a subprocess), measures the loop's lateness (tick start
after its deadline) over ``--duration`` s idle, then again while 30 WebSocket clients
receive telemetry, 20 REST requests/s arrive and one client stops reading. Targets
(issue 4): p99 jitter <= 0.5 ms, <= 0.1 % missed deadlines under load, p99 under load
<= 1.5x idle p99, telemetry latency p95 <= 50 ms (measured on the reading clients while
the non-reading one stays connected: it must not delay them), RSS <= 300 MB.
Prints the figures and one summary line; exit 1 on a miss.

    .venv/bin/python benchmarks/loop_jitter.py [--duration 60]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import websockets
from serve_process import rss_mb, start_server, wait_ready

ROOT = Path(__file__).resolve().parents[1]
RATIO_FLOOR_MS = 0.05


def _jitter(url: str) -> dict:
    data = httpx.get(f"{url}/api/loop", timeout=10).json()
    late = np.array(data["lateness"]) * 1e3
    return {"p50": np.percentile(late, 50), "p99": np.percentile(late, 99), "max": late.max(),
            "n": late.size, "ticks": data["ticks"], "missed": data["missed"],
            "pid": data["pid"], "slow": data["slow_clients_dropped"]}  # fmt: skip


async def _client(url: str, latencies: list[float], stop: asyncio.Event) -> None:
    async with websockets.connect(url, max_size=2**22) as ws:
        while not stop.is_set():
            try:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
            except TimeoutError:
                continue
            if msg["type"] == "telemetry" and msg.get("wall"):
                # the oldest sample of a batch waited one batch period more than the newest
                span = msg["samples"][-1]["t"] - msg["samples"][0]["t"]
                latencies.append(time.time() - msg["wall"] + span)


async def _slow_client(url: str, stop: asyncio.Event) -> None:
    async with websockets.connect(url, max_queue=1) as ws:  # stops reading when full
        await stop.wait()  # never reads: its buffers fill and the server must drop it
        ws.transport.abort()


async def _rest(url: str, rate: float, stop: asyncio.Event, errors: list[str]) -> int:
    n = 0
    async with httpx.AsyncClient(base_url=url, timeout=5) as http:
        token = (await http.post("/api/driver")).json()["token"]
        auth = {"Authorization": f"Bearer {token}"}
        while not stop.is_set():
            t0 = time.monotonic()
            if n % 2:
                r = await http.get("/api/state")
            else:
                r = await http.put("/api/reference", json={"d": 0.01 * (n % 3)}, headers=auth)
            if r.status_code != 200:
                errors.append(f"{r.status_code} {r.text[:80]}")
            n += 1
            await asyncio.sleep(max(0.0, 1.0 / rate - (time.monotonic() - t0)))
    return n


async def _load(base: str, duration: float) -> dict:
    ws_url = base.replace("http", "ws") + "/ws"
    stop = asyncio.Event()
    latencies: list[float] = []
    errors: list[str] = []
    tasks = [asyncio.create_task(_client(ws_url, latencies, stop)) for _ in range(30)]
    tasks.append(asyncio.create_task(_slow_client(ws_url, stop)))
    rest = asyncio.create_task(_rest(base, 20.0, stop, errors))
    await asyncio.sleep(duration)
    stop.set()
    requests = await rest
    await asyncio.gather(*tasks, return_exceptions=True)
    return {"latency": np.array(latencies) * 1e3, "requests": requests, "errors": errors}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per phase")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as data:
        proc, base = start_server(data)
        try:
            ready = wait_ready(base, proc)
            if ready is None:
                print("the server did not start")
                return 1
            print(f"server ready in {ready:.2f} s (target <= 3 s)")
            time.sleep(2.0)
            start = _jitter(base)
            time.sleep(args.duration)
            idle = _jitter(base)
            load = asyncio.run(_load(base, args.duration))
            loaded = _jitter(base)
            rss_web, rss_loop = rss_mb(proc.pid), rss_mb(loaded["pid"])
        finally:
            proc.terminate()
            proc.wait(10)
    idle_missed = idle["missed"] - start["missed"]
    idle_ticks = idle["ticks"] - start["ticks"]
    load_missed = loaded["missed"] - idle["missed"]
    load_ticks = loaded["ticks"] - idle["ticks"]
    lat = load["latency"]
    missed_pct = 100.0 * load_missed / max(load_ticks, 1)
    # below 0.05 ms the p99 is the spin's resolution, not jitter: floor the ratio's base there
    ratio = loaded["p99"] / max(idle["p99"], RATIO_FLOOR_MS)
    print(f"idle  lateness ms: p50 {idle['p50']:.3f}  p99 {idle['p99']:.3f}  max {idle['max']:.3f}"
          f"  missed {idle_missed}/{idle_ticks}")  # fmt: skip
    print(
        f"load  lateness ms: p50 {loaded['p50']:.3f}  p99 {loaded['p99']:.3f}"
        f"  max {loaded['max']:.3f}  missed {load_missed}/{load_ticks} ({missed_pct:.3f} %)"
    )
    print(f"p99 load / max(idle p99, {RATIO_FLOOR_MS} ms): {ratio:.2f} (target <= 1.5)")
    print(
        f"telemetry latency ms (oldest sample of a batch, 30 clients): p50 "
        f"{np.percentile(lat, 50):.1f}  p95 {np.percentile(lat, 95):.1f}  max {lat.max():.1f}"
    )
    print(
        f"REST: {load['requests']} requests, {len(load['errors'])} errors; one client never "
        f"read (latency above is the others'); dropped as too slow: {loaded['slow']}"
    )
    print(f"RSS MB: web {rss_web:.0f} + loop {rss_loop:.0f} = {rss_web + rss_loop:.0f}")
    checks = {
        "ready<=3s": ready <= 3.0,
        "p99<=0.5ms": loaded["p99"] <= 0.5 and idle["p99"] <= 0.5,
        "missed<=0.1%": missed_pct <= 0.1,
        "p99 ratio<=1.5": ratio <= 1.5,
        "latency p95<=50ms": np.percentile(lat, 95) <= 50.0,
        "rss<=300MB": rss_web + rss_loop <= 300.0,
        "no REST errors": not load["errors"],
    }
    failed = [k for k, ok in checks.items() if not ok]
    print(f"SUMMARY loop_jitter: {'PASS' if not failed else 'FAIL ' + ', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
