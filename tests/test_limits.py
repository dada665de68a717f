"""Leases, recordings and files within limits (issue 15, findings 7 and 8).

A lease held by an open WebSocket ends after the teacher-set idle time without a
command; a driver the teacher revoked cannot take the lease back during the cool-down;
a recording stops at its length limit; TOML nested 500 deep is a 422 naming ``toml``;
names with a trailing newline are refused; recordings left by a killed server or a full
disk are repaired at start-up (sidecar completed from the CSV, whole rows, no stray
files).
"""

from __future__ import annotations

import csv
import errno
import io
import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from server.api.auth import Auth, AuthError
from server.api.recordings import Recorder, check_id
from server.presets import Preset, PresetError
from server.telemetry import COLUMNS
from tests.conftest import TEACHER_PASSWORD, LabServer, _lab


def _teacher(http: httpx.Client) -> dict[str, str]:
    token = http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]
    return {"Authorization": f"Bearer {token}"}


def test_a_websocket_lease_ends_after_the_idle_time_without_a_command() -> None:
    auth = Auth(None, lease_timeout=60.0, idle_timeout=600.0)
    token = auth.acquire("driver at 10.0.0.7", now=0.0)
    auth.lease.ws_bound = 1  # held by an open WebSocket: no REST heartbeat needed
    assert auth.is_driver(token, now=500.0)  # a use that is not a command
    assert auth.require_command(token, now=550.0) == "driver"  # a command: idle from here
    assert auth.expire(now=1100.0) is None
    assert auth.expire(now=1151.0) is not None  # 601 s without a command
    assert not auth.is_driver(token, now=1152.0)


def test_a_lease_whose_page_went_away_waits_for_it_to_reconnect() -> None:
    auth = Auth(None, lease_timeout=60.0, reconnect_grace=10.0)
    token = auth.acquire("driver at 10.0.0.7", now=0.0)
    auth.bind()
    auth.bind()  # two tabs
    assert not auth.unbind(now=5.0)  # one tab closed: the other still holds it
    assert auth.unbind(now=6.0) and auth.lease.detached == 6.0  # the last one
    assert auth.is_driver(token, now=15.0)  # within the grace
    auth.bind()  # the page is back
    assert auth.lease.detached is None and auth.expire(now=100.0) is None
    assert auth.unbind(now=100.0)
    assert auth.expire(now=109.0) is None
    dropped = auth.expire(now=110.5)  # not back within 10 s: the rig is free
    assert dropped is not None and dropped.detached == 100.0 and auth.lease is None


def test_a_revoked_driver_waits_for_the_cool_down() -> None:
    auth = Auth(None, revoke_cooldown=60.0)
    auth.sessions["t-teacher"] = 1e9
    auth.acquire("driver at 10.0.0.7", now=0.0)
    assert auth.release("t-teacher", now=10.0) is True  # the teacher revokes
    with pytest.raises(AuthError) as exc:
        auth.acquire("driver at 10.0.0.7", now=11.0)
    assert exc.value.status == 409 and "may drive again in 59 s" in exc.value.message
    other = auth.acquire("driver at 10.0.0.8", now=12.0)  # someone else may
    assert auth.release(other, now=13.0) is True  # released by its driver: no cool-down
    auth.acquire("driver at 10.0.0.8", now=14.0)
    auth.lease = None
    assert auth.acquire("driver at 10.0.0.7", now=71.0).startswith("d-")  # after it


def test_the_teacher_sets_the_idle_time(lab_server: LabServer) -> None:
    with lab_server.client() as http:
        teacher = _teacher(http)
        assert http.put("/api/driver/idle", json={"minutes": 5}).status_code == 401
        bad = http.put("/api/driver/idle", json={"minutes": 0}, headers=teacher)
        assert bad.status_code == 422 and bad.json()["field"] == "minutes"
        ok = http.put("/api/driver/idle", json={"minutes": 5}, headers=teacher)
        assert ok.status_code == 200
        assert http.get("/api/state").json()["driver_idle_minutes"] == 5.0
        http.put("/api/driver/idle", json={"minutes": 10}, headers=teacher)
        http.delete("/api/login", headers=teacher)


@pytest.fixture(scope="module")
def short_recordings(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    with _lab(tmp_path_factory.mktemp("short"), viser_port=None, recording_max_s=1.0) as lab:
        yield lab


def test_a_recording_stops_at_its_length_limit(short_recordings: LabServer) -> None:
    lab = short_recordings
    with lab.client() as http:
        auth = {"Authorization": f"Bearer {http.post('/api/driver', json={}).json()['token']}"}
        rec_id = http.post("/api/recordings", json={"name": "long"}, headers=auth).json()["id"]
        state = lab.wait_for(lambda s: s["recording"] is None)
        http.delete("/api/driver", headers=auth)
        events = [e["message"] for e in http.get("/api/events").json()]
        meta = http.get(f"/api/recordings/{rec_id}.json").json()
    assert state["recording"] is None and state["recording_max_s"] == 1.0
    assert f"recording {rec_id} stopped: it reached the length limit of 1 s" in events
    assert meta["stopped"] and 200 <= meta["samples"] <= 220  # 1 s at 200 Hz, one batch more


def test_a_revoked_driver_cannot_take_the_lease_back_at_once(short_recordings: LabServer) -> None:
    with short_recordings.client() as http:
        token = http.post("/api/driver", json={}).json()["token"]
        teacher = _teacher(http)
        assert http.delete("/api/driver", headers=teacher).json()["released"] is True
        again = http.post("/api/driver", json={})
        http.delete("/api/login", headers=teacher)
    assert again.status_code == 409 and "may drive again in" in again.json()["detail"]
    assert short_recordings.state()["driver"] is None and token


def test_toml_nested_500_deep_is_a_422(lab_server: LabServer) -> None:
    with lab_server.client() as http:
        teacher = _teacher(http)
        deep = 'name = "deep"\nv = ' + "[" * 500 + "]" * 500 + "\n"
        r = http.post("/api/presets/import", content=deep, headers=teacher)
        http.delete("/api/login", headers=teacher)
    assert r.status_code == 422 and r.json()["field"] == "toml"
    assert "nested too deep" in r.json()["message"]


def test_a_file_nested_too_deep_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "deep.toml"
    path.write_text("v = " + "[" * 500 + "]" * 500 + "\n")
    with pytest.raises(PresetError) as exc:
        Preset.load(path)
    assert exc.value.field == "deep.toml" and "nested too deep" in exc.value.message


@pytest.mark.parametrize("name", ["evil\n", "abc\n"])
def test_names_with_a_trailing_newline_are_refused(name: str) -> None:
    with pytest.raises(PresetError) as exc:
        Preset.from_dict({"name": name})
    assert exc.value.field == "name"
    with pytest.raises(ValueError, match="recording id"):
        check_id(name)


def _sample(t: float) -> dict:
    return {c: 0.0 for c in COLUMNS} | {"t": t, "mode": "balance", "contact": "flat"}


def test_late_batches_reach_the_disk_within_half_a_second_of_loop_time(tmp_path: Path) -> None:
    """A busy web side takes the loop's batches late and several at once, so the wall
    clock's once-a-second flush alone let a killed server lose more than a second of the
    run (1.09 s in a full test run): rows are on disk once they span half a second."""
    recorder = Recorder(tmp_path)
    rec_id = recorder.start("late", {})
    batches = [[_sample(0.005 * (7 * b + k)) for k in range(7)] for b in range(20)]  # 0.7 s
    for batch in batches:  # all within far less than a wall-clock second
        recorder.write(batch)
    text = (tmp_path / "recordings" / f"{rec_id}.csv").read_text()
    rows = list(csv.reader(io.StringIO(text)))[1:]
    assert rows, "nothing on disk after 0.7 s of loop time"
    assert 0.7 - float(rows[-1][0]) < 0.5  # what a crash now would lose


def test_recordings_left_by_a_killed_server_are_repaired_at_start_up(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path)
    rec_id = recorder.start("killed", {"preset": {"criteria": {"ball_lost": False}}})
    recorder.write([_sample(k * 0.005) for k in range(400)])
    recorder._flush()  # on disk, as the periodic flush would; then kill -9 mid-row:
    folder = tmp_path / "recordings"
    with (folder / f"{rec_id}.csv").open("ab") as f:
        f.write(b"2.0,balance,")
    (folder / f"{rec_id}.json.tmp").write_text("{")  # a sidecar write cut short
    (folder / "20260101-000000-failed.csv").write_text(",".join(COLUMNS) + "\n")
    before = json.loads((folder / f"{rec_id}.json").read_text())
    assert before["samples"] == 0 and "stopped" not in before

    again = Recorder(tmp_path)  # the restarted server
    assert again.repaired == [rec_id]
    meta = json.loads((folder / f"{rec_id}.json").read_text())
    assert meta["samples"] == 400 and meta["stopped"] and "repaired" in meta
    assert meta["summary"]["duration"] == pytest.approx(400 * 0.005, abs=0.006)
    assert meta["summary"]["criteria"][0]["name"] == "ball_lost"
    text = (folder / f"{rec_id}.csv").read_text()
    assert text.endswith("\n") and len(list(csv.reader(io.StringIO(text)))) == 401
    assert sorted(p.name for p in folder.iterdir()) == [f"{rec_id}.csv", f"{rec_id}.json"]
    assert [r["samples"] for r in again.list()] == [400]


class _FullDisk:
    """A file that takes ``room`` more bytes, then fails as a full disk does (a short write
    first, then ENOSPC)."""

    def __init__(self, file, room: int) -> None:
        self.file, self.room = file, room

    def write(self, data) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = self.file.write(bytes(data[: self.room]))
        self.room -= n
        return n

    def __getattr__(self, name: str):
        return getattr(self.file, name)


def test_a_full_disk_leaves_whole_rows_and_no_stray_file(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path)
    rec_id = recorder.start("full", {})
    recorder._file = _FullDisk(recorder._file, room=1000)
    recorder.write([_sample(k * 0.005) for k in range(100)])
    with pytest.raises(OSError, match="No space"):
        recorder.stop()
    folder = tmp_path / "recordings"
    data = (folder / f"{rec_id}.csv").read_bytes()
    assert data == ",".join(COLUMNS).encode() + b"\r\n"  # the rows that did not fit: cut off
    Recorder(tmp_path)  # the next start completes the sidecar
    meta = json.loads((folder / f"{rec_id}.json").read_text())
    assert meta["samples"] == 0 and meta["stopped"]
    assert sorted(p.suffix for p in folder.iterdir()) == [".csv", ".json"]


def test_a_disk_full_later_keeps_the_rows_already_written(tmp_path: Path) -> None:
    """Rows flushed before the disk filled stay whole; the rows of the failed flush are cut
    back to the last whole row; no temporary file is left, even before the next start."""
    recorder = Recorder(tmp_path)
    rec_id = recorder.start("later", {})
    recorder.write([_sample(k * 0.005) for k in range(10)])
    recorder._flush()  # these 10 reach the disk
    folder = tmp_path / "recordings"
    kept = (folder / f"{rec_id}.csv").read_bytes()
    recorder._file = _FullDisk(recorder._file, room=150)  # part of one more row fits
    recorder.write([_sample(0.05 + k * 0.005) for k in range(90)])  # under PENDING_SPAN
    with pytest.raises(OSError, match="No space"):
        recorder.stop()
    data = (folder / f"{rec_id}.csv").read_bytes()
    assert data == kept and data.count(b"\r\n") == 11  # the header and 10 whole rows
    assert not [p.name for p in folder.iterdir() if p.suffix not in (".csv", ".json")]
    Recorder(tmp_path)  # the next start completes the sidecar from the file
    meta = json.loads((folder / f"{rec_id}.json").read_text())
    assert meta["samples"] == 10 and meta["stopped"]


def test_a_failed_start_leaves_no_csv(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    recorder = Recorder(tmp_path)

    def full(self, text: str) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(OSError):
        recorder.start("nospace", {})
    monkeypatch.undo()
    assert list((tmp_path / "recordings").iterdir()) == []
    assert recorder.active is None
