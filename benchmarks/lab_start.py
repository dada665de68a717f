"""The lab's second start: ``./scripts/lab`` on an installed virtual environment with no
package index reachable, from the command to the printed address (issue 17).

A first ``./scripts/lab --help`` installs when that is needed (then it needs the package
index); every timed start runs with pip's index, links and proxies pointed at a closed
loopback port, and must answer ``/healthz``. Target: the median start under 3 s. Prints
each start, the figures and one summary line; exit 1 on a miss.

Other work on the machine slows every start, so each start also reports the CPU seconds
the lab's processes used by the address, and is preceded by a baseline, ``python -c
'import numpy'`` in the same environment: the ratio of the two medians compares runs made
at different loads.

    .venv/bin/python benchmarks/lab_start.py [--runs 5]   # needs httpx (dev); VENV=... another venv
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from serve_process import free_port, wait_ready

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "scripts" / "lab"
TARGET = 3.0  # s, the median second start to the printed address
ADDRESS = "Flying Ball and Beam lab ready: open http://"
INSTALLING = "Installing the lab into"


def offline_env(venv: str) -> dict[str, str]:
    """This environment with every way pip could reach packages closed: no pip config
    file, no index, no find-links, and the index and proxies on a loopback port nobody
    listens on."""
    closed = f"http://127.0.0.1:{free_port()}"
    proxies = {"http_proxy", "https_proxy", "all_proxy", "no_proxy"}
    env = {
        k: v for k, v in os.environ.items() if not k.startswith("PIP_") and k.lower() not in proxies
    }
    env.update(
        VENV=venv,
        PIP_CONFIG_FILE=os.devnull,
        PIP_NO_INDEX="1",
        PIP_INDEX_URL=f"{closed}/simple",
        http_proxy=closed,
        https_proxy=closed,
        all_proxy=closed,
        PYTHONUNBUFFERED="1",
    )
    return env


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid``, of the children it waited for
    (``scripts/ensure-venv``'s check) and of those it has now (the loop process), s:
    beside the wall time, a figure that the machine's other work inflates less."""
    pids = [pid]
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            pids += [int(c) for c in (task / "children").read_text().split()]
    ticks = 0
    for p in pids:
        with contextlib.suppress(OSError):
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            ticks += int(fields[11]) + int(fields[12])  # utime, stime
            if p == pid:
                ticks += int(fields[13]) + int(fields[14])  # cutime, cstime
    return ticks / os.sysconf("SC_CLK_TCK")


@dataclass
class Start:
    """One ``./scripts/lab`` started on a free loopback port."""

    proc: subprocess.Popen
    url: str
    lines: list[str]  # what it printed up to and including the address (or its end)
    seconds: float | None  # from the command to the printed address; None if never printed
    cpu: float = float("nan")  # s of CPU the lab's processes had used by then


def start_lab(env: dict[str, str], data_dir: str, timeout: float = 60.0) -> Start:
    """Run ``./scripts/lab`` on the sim at a free 127.0.0.1 port and wait (at most
    ``timeout`` s) for the line that says where to open it. The process keeps running."""
    port = free_port()
    cmd = [str(LAB), "--host", "127.0.0.1", "--port", str(port), "--viser-port", "0",
           "--data-dir", data_dir]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: queue.Queue[str | None] = queue.Queue()

    def drain() -> None:  # read to the end, so the server never blocks on a full pipe
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line.rstrip("\n"))
        lines.put(None)

    threading.Thread(target=drain, daemon=True).start()
    seen: list[str] = []
    while (left := t0 + timeout - time.monotonic()) > 0:
        try:
            line = lines.get(timeout=left)
        except queue.Empty:
            break
        if line is None:
            break
        seen.append(line)
        if line.startswith(ADDRESS):
            seconds = time.monotonic() - t0
            return Start(proc, f"http://127.0.0.1:{port}", seen, seconds, cpu_seconds(proc.pid))
    return Start(proc, f"http://127.0.0.1:{port}", seen, None)


def stop(start: Start) -> int:
    """Stop the lab as Ctrl-C would (SIGTERM to ``flyingball serve``); its exit code."""
    start.proc.terminate()
    try:
        return start.proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        start.proc.kill()
        return start.proc.wait()


BASELINE = "import numpy"


def baseline(venv: str) -> tuple[float, float]:
    """Wall and CPU seconds of ``python -c BASELINE`` in ``venv`` now."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    subprocess.run([f"{venv}/bin/python", "-c", BASELINE], check=True)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime


def first_start(venv: str) -> None:
    """``./scripts/lab --help``: installs into ``venv`` when needed, starts nothing."""
    subprocess.run([str(LAB), "--help"], cwd=ROOT, env={**os.environ, "VENV": venv},
                   check=True, stdout=subprocess.DEVNULL)  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    venv = os.environ.get("VENV", str(ROOT / ".venv"))
    first_start(venv)
    times: list[float] = []
    cpus: list[float] = []
    bases: list[tuple[float, float]] = []
    failed: list[str] = []
    with tempfile.TemporaryDirectory() as data_dir:
        for i in range(args.runs):
            bases.append(baseline(venv))
            start = start_lab(offline_env(venv), data_dir)
            ok = start.seconds is not None and wait_ready(start.url, start.proc, 10.0) is not None
            stop(start)
            installed = any(line.startswith(INSTALLING) for line in start.lines)
            if not ok or installed:
                why = "it installed" if installed else "no address or no /healthz"
                print(f"start {i + 1}: {why}; it printed:")
                print("\n".join(f"  {line}" for line in start.lines))
                failed.append(f"start {i + 1}")
                continue
            times.append(start.seconds)
            cpus.append(start.cpu)
            print(f"start {i + 1}: address printed after {start.seconds:.2f} s "
                  f"(the lab's processes used {start.cpu:.2f} s of CPU); baseline just before: "
                  f"{bases[-1][0]:.2f} s, {bases[-1][1]:.2f} s of CPU")  # fmt: skip
    load = os.getloadavg()[0]
    print(f"load average {load:.1f} on {os.cpu_count()} cores after the runs")
    if times:
        median = statistics.median(times)
        print(
            f"second start to the printed address, offline: median {median:.2f} s, "
            f"max {max(times):.2f} s over {len(times)} starts (target median < {TARGET:.0f} s); "
            f"CPU median {statistics.median(cpus):.2f} s"
        )
        base_wall = statistics.median(b[0] for b in bases)
        base_cpu = statistics.median(b[1] for b in bases)
        print(
            f"baseline python -c {BASELINE!r}: median {base_wall:.2f} s, "
            f"{base_cpu:.2f} s of CPU; start / baseline: {median / base_wall:.1f} (wall), "
            f"{statistics.median(cpus) / base_cpu:.1f} (CPU)"
        )
        if median >= TARGET:
            failed.append("median start")
    print(f"SUMMARY lab_start: {'PASS' if not failed else 'FAIL ' + ', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
