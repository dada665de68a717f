"""First activation of the revolve preset on a fresh machine, through the real server.

Starts ``flyingball serve`` on the simulated rig with an empty cache folder (a new
machine: no plan was ever solved or kept here), logs in as the teacher and times
``POST /api/presets/revolve/activate``: the web side reads the shipped plans, checks
each against the problem as the code states it, builds the seven trackers and sends
them to the loop process. A preset without the revolve (``thesis-pid``), activated
first on the same server, is the baseline. Target: under 2 s for the revolve.

    .venv/bin/python benchmarks/revolve_activation.py
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

import httpx
from serve_process import start_server, wait_ready

TARGET = 2.0
PASSWORD = "benchmark-password"


def main() -> int:
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as data:
        os.environ.update(XDG_CACHE_HOME=cache, FLYINGBALL_TEACHER_PASSWORD=PASSWORD)
        proc, base = start_server(data)
        try:
            if wait_ready(base, proc, timeout=60) is None:
                print("the server did not start")
                return 1
            with httpx.Client(base_url=base, timeout=120) as http:
                token = http.post("/api/login", json={"password": PASSWORD}).json()["token"]
                auth = {"Authorization": f"Bearer {token}"}
                times = {}
                for name in ("thesis-pid", "revolve"):
                    t0 = time.perf_counter()
                    r = http.post(f"/api/presets/{name}/activate", headers=auth)
                    times[name] = time.perf_counter() - t0
                    if r.status_code != 200 or r.json().get("warning"):
                        print(f"{name}: HTTP {r.status_code} {r.text}")
                        return 1
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    base_s, revolve_s = times["thesis-pid"], times["revolve"]
    print(f"activate thesis-pid (baseline): {base_s:.2f} s")
    print(f"activate revolve, empty cache:  {revolve_s:.2f} s (target < {TARGET:g} s); "
          f"{revolve_s / base_s:.1f}x the baseline")  # fmt: skip
    ok = revolve_s < TARGET
    print(f"revolve first activation {revolve_s:.2f} s: " + ("PASS" if ok else "FAIL"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
