"""Faults of the server process and its disk: a recording survives them readable.

``flyingball serve`` runs as a child and is killed (SIGKILL, then SIGTERM) while it
records; the disk-full test puts the data directory on a 24 KiB tmpfs. Split from
``test_faults.py`` (the loop's faults) so the two run side by side under ``-n auto``.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from server.telemetry import COLUMNS
from tests.conftest import TEACHER_PASSWORD
from tests.test_faults import ROOT, _assert_contiguous, _drive, _events, _rows, _server


# -- the server process killed while recording ----------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(data: Path, port: int, *extra: str, stdout=subprocess.DEVNULL) -> subprocess.Popen:
    """``flyingball serve`` (with ``extra`` arguments) as a child, once it answers."""
    cmd = [sys.executable, "-m", "server.cli", "serve", "--host", "127.0.0.1", "--port",
           str(port), "--viser-port", "0", "--data-dir", str(data), *extra]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=stdout, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 60  # a busy machine (pytest -n auto) starts it slowly
    while time.monotonic() < end and proc.poll() is None:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).json()["ok"]:
                return proc
        time.sleep(0.1)
    proc.kill()
    raise AssertionError("flyingball serve did not start")


def _record_then_kill(base: str, proc: subprocess.Popen, sig: int) -> tuple[str, float]:
    """Record 2 s (two flush periods), send ``sig``; the id and the loop time just before."""
    with httpx.Client(base_url=base, timeout=10) as http:
        auth = _drive(http)
        rec = http.post("/api/recordings", json={"name": sig.name}, headers=auth).json()["id"]
        time.sleep(2.0)
        t_last = http.get("/api/state").json()["sample"]["t"]
        loop_pid = http.get("/api/loop").json()["pid"]
    proc.send_signal(sig)
    proc.wait(15)
    for _ in range(100):  # SIGKILL: the orphaned loop sees its parent gone and stops
        if not Path(f"/proc/{loop_pid}").exists():
            break
        time.sleep(0.05)
    assert not Path(f"/proc/{loop_pid}").exists()
    return rec, t_last


def _check_recording(folder: Path, rec: str, t_last: float) -> tuple[list, dict]:
    """The killed recording is readable, gap-free and misses at most 1 s; rows, sidecar."""
    rows = _rows((folder / f"{rec}.csv").read_text())
    _assert_contiguous(rows)
    assert t_last - float(rows[-1][0]) <= 1.0  # the file is flushed at least once a second
    meta = json.loads((folder / f"{rec}.json").read_text())
    assert meta["id"] == rec and meta["columns"] == list(COLUMNS)  # the sidecar is whole
    return rows, meta


def test_a_killed_server_leaves_a_readable_recording_missing_at_most_1_s(tmp_path):
    """SIGKILL, then (on the restarted server, which serves the killed one) SIGTERM."""
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    folder = tmp_path / "recordings"
    proc = _serve(tmp_path, port)
    try:
        killed, t_killed = _record_then_kill(base, proc, signal.SIGKILL)
        rows, meta = _check_recording(folder, killed, t_killed)
        assert "stopped" not in meta  # no time to close it: the CSV itself is the record
        proc = _serve(tmp_path, port)
        listed = {r["id"]: r for r in httpx.get(f"{base}/api/recordings").json()}
        served = httpx.get(f"{base}/api/recordings/{killed}.csv").text
        assert killed in listed and listed[killed]["active"] is False
        assert listed[killed]["samples"] == len(_rows(served)) == len(rows)  # repaired sidecar
        termed, t_termed = _record_then_kill(base, proc, signal.SIGTERM)
    finally:
        if proc.poll() is None:
            proc.kill()
    rows, meta = _check_recording(folder, termed, t_termed)
    assert meta["stopped"] and meta["samples"] == len(rows)  # a graceful stop closes it


# -- the data directory's disk is full ----------------------------------------------------
@pytest.fixture
def tiny_disk(tmp_path) -> Iterator[Path]:
    """A 64 KiB tmpfs (needs root; skipped elsewhere): a few flushes of a recording fit."""
    mount = tmp_path / "tiny"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)],
                          capture_output=True)  # fmt: skip
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def _fill(folder: Path) -> Path:
    """Fill the disk under ``folder`` to the last byte; the filler file."""
    filler = folder / "filler"
    with contextlib.suppress(OSError), filler.open("wb", buffering=0) as f:
        while True:
            f.write(b"\0" * 512)
    return filler


def test_a_full_disk_stops_the_recording_with_a_message_and_the_loop_goes_on(
    tmp_path, tiny_disk, monkeypatch
):
    """The recording stops with a message; new recordings and preset saves get 507."""
    monkeypatch.setenv("FLYINGBALL_TEACHER_PASSWORD", TEACHER_PASSWORD)
    with _server(tmp_path, data_dir=tiny_disk) as lab, lab.client() as http:
        auth = _drive(http)
        login = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()
        teacher = {"Authorization": f"Bearer {login['token']}"}
        spare = {**http.get("/api/presets/test-balance").json(), "name": "spare"}
        rec = http.post("/api/recordings", json={"name": "full"}, headers=auth).json()["id"]
        state = lab.wait_for(lambda s: s["recording"] is None, timeout=30.0)
        events = _events(lab, "error")
        csv_path = tiny_disk / "recordings" / f"{rec}.csv"
        on_disk = _rows(csv_path.read_text())
        filler = _fill(tiny_disk)
        refused = http.post("/api/recordings", json={"name": "no-room"}, headers=auth)
        unsaved = http.put("/api/presets/spare", json=spare, headers=teacher)
        filler.unlink()
        csv_path.unlink()  # the teacher frees space: recording works again
        again = http.post("/api/recordings", json={"name": "after"}, headers=auth)
        time.sleep(0.3)
        stopped = http.post("/api/recordings/stop", headers=auth).json()
        saved = http.put("/api/presets/spare", json=spare, headers=teacher)
        after = _rows(http.get(f"/api/recordings/{again.json()['id']}.csv").text)
        http.delete("/api/driver", headers=auth)
        health = http.get("/healthz").json()
    assert state["recording"] is None and state["loop_running"] is True
    assert any(m.startswith("recording stopped: [Errno 28] No space left") for m in events)
    _assert_contiguous(on_disk)  # what reached the disk is whole, from the start
    assert refused.status_code == 507 and "No space left" in refused.json()["detail"]
    assert unsaved.status_code == 507, unsaved.text  # was a 500
    assert unsaved.json()["detail"].startswith("cannot save the preset: [Errno 28] No space")
    assert saved.status_code == 200 and (tiny_disk / "presets" / "spare.toml").is_file()
    assert again.status_code == 200 and stopped["id"] == again.json()["id"]
    _assert_contiguous(after)
    assert health["ok"] is True
