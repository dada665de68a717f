"""Helpers the server benchmarks share: start ``flyingball serve`` on a free loopback port,
wait until it answers, and read a process's memory."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid``, MB (NaN if it cannot be read)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start_server(data_dir: str) -> tuple[subprocess.Popen, str]:
    """``flyingball serve`` on the sim at a free 127.0.0.1 port: the process and its URL."""
    port = free_port()
    cmd = [sys.executable, "-m", "server.cli", "serve", "--host", "127.0.0.1",
           "--port", str(port), "--viser-port", "0", "--data-dir", data_dir]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
    return proc, f"http://127.0.0.1:{port}"


def wait_ready(base: str, proc: subprocess.Popen, timeout: float = 30.0) -> float | None:
    """Seconds until ``/healthz`` answers ok, or None if the server died or timed out."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout and proc.poll() is None:
        try:
            if httpx.get(f"{base}/healthz", timeout=1).json()["ok"]:
                return time.monotonic() - t0
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return None


@contextlib.contextmanager
def served() -> Iterator[str | None]:
    """``flyingball serve`` on the sim in a temporary data dir: its URL once it answers
    (None if it did not start); stopped on exit."""
    with tempfile.TemporaryDirectory() as data:
        proc, base = start_server(data)
        try:
            yield base if wait_ready(base, proc) is not None else None
        finally:
            proc.terminate()
            proc.wait(10)


def chromium(playwright: Any, webgl: bool = False) -> Any:
    """Debian's Chromium, headless (software WebGL when ``webgl``)."""
    args = ["--no-sandbox", "--disable-background-networking"]
    if webgl:
        args += ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
    return playwright.chromium.launch(
        executable_path=shutil.which("chromium"), headless=True, args=args
    )
