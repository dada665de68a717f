"""STOP's answer time under every flood of issue 15, on ``flyingball serve`` (sim).

Starts the server (a subprocess), records 2 s, then for ``--duration`` s floods it from
other loopback addresses (127.0.0.2-7, a second process) while this process presses
STOP (``POST /api/stop`` on a new connection each time, from 127.0.0.1) every 100 ms:

- 1010 connections that send a request line and a Host header and nothing more;
- 200 connections that send one byte every 5 s;
- 600 ``throw`` commands with the driver's token, 300 at a time (again and again);
- a WebSocket that sends messages as fast as the server takes them (reconnecting);
- on the 3D view's port: a GUI value of -1e308 and 1500 presses aimed at its GUI (since
  the shared Replay panel went, the view's one placeholder element, or none), a 3 MB
  upload aimed there, a share-link request.

Target: STOP answered within 50 ms at the 99th percentile, none failed. Prints the
figures and one summary line; exit 1 on a miss.

    .venv/bin/python benchmarks/stop_latency.py [--duration 20]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import multiprocessing as mp
import socket
import sys
import tempfile
import time

import httpx
import msgspec
import numpy as np
import viser
import websockets
import zstandard
from serve_process import start_server, wait_ready

TARGET_P99_MS = 50.0
PERIOD = 0.1  # s between STOP presses


def _sock(port: int, source: str) -> socket.socket | None:
    try:
        return socket.create_connection(("127.0.0.1", port), 2, (source, 0))
    except OSError:
        return None


async def _idle(port: int, stop_at: float) -> None:
    socks = []
    for _ in range(1010):
        s = _sock(port, "127.0.0.2")
        if s is not None:
            try:
                s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n")
                socks.append(s)
            except OSError:
                s.close()
        await asyncio.sleep(0)
    await asyncio.sleep(max(0.0, stop_at - time.monotonic()))
    for s in socks:
        s.close()


async def _drip(port: int, stop_at: float) -> None:
    socks = [s for s in (_sock(port, "127.0.0.3") for _ in range(200)) if s is not None]
    while time.monotonic() < stop_at:
        for s in socks:
            with contextlib.suppress(OSError):  # closed by the server: as it should
                s.send(b"G")
        await asyncio.sleep(5.0)
    for s in socks:
        s.close()


async def _throws(url: str, token: str, stop_at: float) -> None:
    transport = httpx.AsyncHTTPTransport(local_address="127.0.0.4")
    limits = httpx.Limits(max_connections=300)
    auth = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=url, transport=transport, limits=limits,
                                 timeout=30) as http:  # fmt: skip
        while time.monotonic() < stop_at:
            calls = [http.post("/api/mode", json={"mode": "throw"}, headers=auth)
                     for _ in range(600)]  # fmt: skip
            await asyncio.gather(*calls, return_exceptions=True)


async def _ws_flood(url: str, stop_at: float) -> None:
    frame = '{"type": "command", "command": {"type": "reference", "d": 0.0}}'
    while time.monotonic() < stop_at:
        try:
            async with websockets.connect(url.replace("http", "ws") + "/ws") as ws:
                while time.monotonic() < stop_at:
                    await ws.send(frame)
        except (OSError, websockets.ConnectionClosed):
            await asyncio.sleep(0.1)


async def _viser(port: int, slider: str, play: str, stop_at: float) -> None:
    enc = msgspec.msgpack.encode
    camera = enc({"type": "ViewerCameraMessage", "wxyz": (1, 0, 0, 0), "position": (0.3, 0, 0.2),
                  "fov": 1.0, "near": 0.01, "far": 10.0, "image_height": 480,
                  "image_width": 640, "look_at": (0, 0, 0), "up_direction": (0, 0, 1)})  # fmt: skip
    url = f"ws://127.0.0.1:{port}"
    while time.monotonic() < stop_at:
        try:
            async with websockets.connect(
                url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None
            ) as ws:
                await ws.send(camera)
                await asyncio.sleep(0.5)
                await ws.send(enc({"type": "GuiUpdateMessage", "uuid": slider,
                                   "updates": {"value": -1e308}}))  # fmt: skip
                for _ in range(1500):
                    await ws.send(enc({"type": "GuiUpdateMessage", "uuid": play,
                                       "updates": {"value": True}}))  # fmt: skip
                await ws.send(enc({"type": "ShareUrlRequest"}))
                start = {"type": "FileTransferStartUpload", "source_component_uuid": slider,
                         "transfer_uuid": "u", "filename": "x", "mime_type": "x",
                         "part_count": 50, "size_bytes": 3_000_000}  # fmt: skip
                await ws.send(enc(start))
                for i in range(50):
                    await ws.send(enc({"type": "FileTransferPart", "source_component_uuid": slider,
                                       "transfer_uuid": "u", "part_index": i,
                                       "content": b"\0" * 60_000}))  # fmt: skip
                await asyncio.sleep(1.0)
        except (OSError, websockets.ConnectionClosed):
            await asyncio.sleep(0.5)


FLOODS = ("idle", "drip", "throws", "ws", "viser")


def _floods(
    url: str, token: str, viser_ids: tuple[int, str, str], duration: float, only: list[str]
) -> None:
    """The flooding process: the floods in ``only`` at once, until ``duration`` s passed."""
    port = int(url.rsplit(":", 1)[1])
    stop_at = time.monotonic() + duration
    floods = {
        "idle": lambda: _idle(port, stop_at),
        "drip": lambda: _drip(port, stop_at),
        "throws": lambda: _throws(url, token, stop_at),
        "ws": lambda: _ws_flood(url, stop_at),
        "viser": lambda: _viser(*viser_ids, stop_at),
    }

    async def run() -> None:
        await asyncio.gather(*(floods[name]() for name in only))

    asyncio.run(run())


def _stop_once(port: int) -> tuple[float, str]:
    """One STOP on a new connection, as a page's button would send it: (ms, status line).
    A raw socket, so the figure is the server's (an ``httpx.post`` spends 40-70 ms here
    building its client)."""
    body = b'{"reason": "benchmark"}'
    head = (b"POST /api/stop HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\nConnection: close\r\n\r\n")  # fmt: skip
    request = head % len(body) + body
    t0 = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port), 10) as s:
        s.sendall(request)
        answer = b""
        while chunk := s.recv(65536):
            answer += chunk
    ms = (time.perf_counter() - t0) * 1e3
    head, _, payload = answer.partition(b"\r\n\r\n")
    status = head.split(b"\r\n")[0].decode("latin-1")
    return ms, status if b'"mode":"stop"' in payload else f"{status} {payload[:80]!r}"


def _stops(url: str, duration: float) -> tuple[list[float], list[str]]:
    """Press STOP every PERIOD s: the latencies (ms) of the answered, the failures."""
    port = int(url.rsplit(":", 1)[1])
    latencies, failures = [], []
    end = time.monotonic() + duration
    while time.monotonic() < end:
        t0 = time.perf_counter()
        try:
            ms, status = _stop_once(port)
            if status == "HTTP/1.1 200 OK":
                latencies.append(ms)
            else:
                failures.append(status)
        except OSError as exc:
            failures.append(f"{type(exc).__name__}: {exc}")
        time.sleep(max(0.0, PERIOD - (time.perf_counter() - t0)))
    return latencies, failures


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="s of floods (default 20)")
    ap.add_argument("--only", nargs="+", choices=FLOODS, default=list(FLOODS),
                    help="run only these floods (default: all at once)")  # fmt: skip
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as data:
        proc, url = start_server(data)
        try:
            if wait_ready(url, proc, 60) is None:
                print("stop_latency: the server did not start")
                return 1
            token = httpx.post(f"{url}/api/driver", json={}).json()["token"]
            auth = {"Authorization": f"Bearer {token}"}
            httpx.post(f"{url}/api/recordings", json={"name": "bench"}, headers=auth)
            time.sleep(2.0)
            httpx.post(f"{url}/api/recordings/stop", headers=auth)
            viser_port = httpx.get(f"{url}/api/state").json()["viser_port"]
            ids = _viser_ids(url)
            quiet, _ = _stops(url, 3.0)
            flood = mp.get_context("spawn").Process(
                target=_floods,
                args=(url, token, (viser_port, *ids), args.duration + 5.0, args.only),
            )
            flood.start()
            time.sleep(3.0)  # the floods are under way
            latencies, failures = _stops(url, args.duration)
            flood.join(30)
            if flood.is_alive():
                flood.kill()
            health = httpx.get(f"{url}/healthz", timeout=10).json()
            timing = httpx.get(f"{url}/api/loop", timeout=10).json()
        finally:
            proc.terminate()
            proc.wait(20)
    lat = np.array(latencies) if latencies else np.array([np.inf])
    q = np.array(quiet) if quiet else np.array([np.inf])
    p99 = float(np.percentile(lat, 99))
    print(f"STOP quiet:        p50 {np.percentile(q, 50):.1f} ms, p99 {np.percentile(q, 99):.1f} "
          f"ms ({len(quiet)} presses)")  # fmt: skip
    print(f"STOP under floods: p50 {np.percentile(lat, 50):.1f} ms, p99 {p99:.1f} ms, max "
          f"{lat.max():.1f} ms ({len(latencies)} answered, {len(failures)} failed; "
          f"target p99 < {TARGET_P99_MS:g} ms)")  # fmt: skip
    for f in failures[:5]:
        print(f"  failed: {f}")
    print(f"afterwards: healthz ok {health['ok']}, loop missed {timing['missed']} of "
          f"{timing['ticks']} deadlines")  # fmt: skip
    ok = p99 < TARGET_P99_MS and not failures and health["ok"]
    print(
        f"stop_latency: p99 {p99:.1f} ms under floods ({', '.join(args.only)}), "
        f"{len(failures)} failed: "
        f"{'PASS' if ok else 'FAIL'} (target p99 < {TARGET_P99_MS:g} ms, none failed)"
    )
    return 0 if ok else 1


def _viser_ids(url: str) -> tuple[str, str]:
    """The uuid of a GUI element of the 3D view (twice: the flood's slider and button),
    read from the scene the viser port sends a new viewer (as a browser would; its wire
    format, viser/infra/_infra.py: sizes, then zstd-compressed msgpack); a made-up one
    when the view shows no GUI (it takes no input)."""
    port = httpx.get(f"{url}/api/state").json()["viser_port"]

    def elements(obj: object) -> list[dict]:
        if isinstance(obj, dict):
            own = [obj] if "uuid" in obj and isinstance(obj.get("props"), dict) else []
            return own + [e for v in obj.values() for e in elements(v)]
        if isinstance(obj, list):
            return [e for v in obj for e in elements(v)]
        return []

    async def read() -> dict[str, str]:
        found: dict[str, str] = {}
        async with websockets.connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        ) as ws:
            end = time.monotonic() + 2
            while not found and time.monotonic() < end:
                try:
                    raw = await asyncio.wait_for(ws.recv(), max(end - time.monotonic(), 0.01))
                except TimeoutError:
                    break
                size, packed = (int.from_bytes(raw[i : i + 8], "little") for i in (0, 8))
                inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + packed], size)
                for e in elements(msgspec.msgpack.decode(inner)):
                    found.setdefault(str(e["props"].get("label")), e["uuid"])
        return found

    uuid = next(iter(asyncio.run(read()).values()), "no-such-element")
    return uuid, uuid


if __name__ == "__main__":
    sys.exit(main())
