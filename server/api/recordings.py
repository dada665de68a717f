"""Recordings: loop samples written as CSV incrementally, with a JSON sidecar.

A recording lives in ``DATA_DIR/recordings/<id>.csv`` and ``<id>.json``. The CSV is
flushed at least once per second and whenever its unwritten rows span half a second of
loop time, so a crash loses at most a second; the sidecar holds
the physical parameters, gains, preset and software version, and is rewritten
atomically when the recording stops. A recording is a run: when it stops, its figures
(:func:`server.metrics.summarize`) and the success criteria of the preset it was made
with (:func:`server.metrics.check_criteria`) go into the sidecar. Ids are
``[A-Za-z0-9_-]`` only, so no name can escape the recordings folder.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import re
import time
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from server import limits
from server.jsonsafe import json_safe
from server.metrics import SOURCES, check_criteria, summarize
from server.telemetry import COLUMNS, csv_cell  # the columns of run.csv, written the same way

_ID = re.compile(limits.RECORDING_ID)
FLUSH_PERIOD = 1.0  # s
#: Loop time the unwritten rows may span before they are written, s: half the flush
#: period, so that a crash loses at most a second of the run even when the web side
#: takes the loop's batches late and several at once (a busy machine).
PENDING_SPAN = 0.5 * FLUSH_PERIOD


#: The columns the run summary needs, kept in memory at full precision while recording.
_SUMMARY_COLUMNS = ("t", "mode", *sorted({c for cols in SOURCES.values() for c in cols}), "d_ref")
_TEXT_COLUMNS = ("mode", "contact", "phase")


def version() -> str:
    try:
        return metadata.version("flying-ball-and-beam")
    except metadata.PackageNotFoundError:
        return "unknown"


def check_id(rec_id: str) -> str:
    """``rec_id`` if it is a valid recording id, else ``ValueError`` naming the rule."""
    if not _ID.fullmatch(rec_id):
        raise ValueError(
            "recording id: 1-80 characters of letters, digits, '_' and '-', starting with a "
            f"letter or digit; got {rec_id!r}"
        )
    return rec_id


def _atomic_write(path: Path, text: str) -> None:
    """Replace ``path`` whole or not at all (no ``.tmp`` is left when the disk is full)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def _span(t0: Any, t1: Any) -> float:
    """Loop time from ``t0`` to ``t1``, s (0 when either is not a number)."""
    numbers = all(isinstance(t, int | float) and not isinstance(t, bool) for t in (t0, t1))
    return float(t1 - t0) if numbers else 0.0


def _csv_text(rows: list[list[Any]]) -> bytes:
    out = io.StringIO(newline="")
    csv.writer(out).writerows(rows)
    return out.getvalue().encode()


def _summary_columns(path: Path) -> tuple[dict[str, list[Any]], int]:
    """The summary's columns of a recording CSV and its row count; a torn last row (the
    server was killed mid-write) is cut off the file first."""
    data = path.read_bytes()
    whole = data[: data.rfind(b"\n") + 1]
    if len(whole) != len(data):
        with path.open("r+b") as f:
            f.truncate(len(whole))
    reader = csv.DictReader(io.StringIO(whole.decode("utf-8", "replace"), newline=""))
    columns: dict[str, list[Any]] = {c: [] for c in _SUMMARY_COLUMNS}
    for row in reader:
        for c, values in columns.items():
            cell = row.get(c) or ""
            if c in _TEXT_COLUMNS:
                values.append(cell)
            else:
                values.append(float(cell) if cell else math.nan)
    return columns, len(columns["t"])


def run_summary(
    columns: dict[str, list[Any]], events: list[dict[str, Any]], criteria: dict[str, Any]
) -> dict[str, Any]:
    """The figures of a recorded run and its criteria results, JSON-safe.

    Times are taken from the recording's first sample, so ``duration`` is the run's.
    """
    t = np.asarray(columns["t"], dtype=float)
    if len(t) == 0:
        summary: dict[str, Any] = {"duration": 0.0, "steps": []}
    else:
        cols = {k: np.asarray(v, dtype=object if k in _TEXT_COLUMNS else float)
                for k, v in columns.items()}  # fmt: skip
        cols["t"] = t - t[0]
        shifted = [{**e, "t": float(e.get("t", t[0])) - t[0]} for e in events]
        summary = summarize(cols, shifted)
        summary.pop("events")
    results = check_criteria(summary, criteria)
    return json_safe(
        {
            **summary,
            "criteria": results,
            "passed": all(r["pass"] for r in results) if results else None,
        }
    )


class Recorder:
    """At most one recording at a time, written from the web side's batches."""

    def __init__(self, data_dir: Path) -> None:
        self.folder = data_dir / "recordings"
        self.folder.mkdir(parents=True, exist_ok=True)
        self.active: str | None = None
        self._file: BinaryIO | None = None
        self._pending: list[list[Any]] = []  # rows not yet on disk
        self._pending_t0: float | None = None  # loop time of the first of them, s
        self._meta: dict[str, Any] = {}
        self._last_flush = 0.0
        self._columns: dict[str, list[Any]] = {}
        self._events: list[dict[str, Any]] = []
        self.repaired = self.repair()

    def repair(self) -> list[str]:
        """Finish what a killed server or a full disk left (at start-up): a sidecar with
        no stop time is completed from its CSV (samples, stop time = the CSV's last write,
        summary and criteria; the loop's events are lost with the process), a torn last
        row is cut off, stray ``.tmp`` files and CSVs of failed starts (no sidecar, no
        rows) are removed. Returns the ids completed."""
        for tmp in self.folder.glob("*.tmp"):
            tmp.unlink(missing_ok=True)
        done = []
        for csv_path in sorted(self.folder.glob("*.csv")):
            meta_path = csv_path.with_suffix(".json")
            if not meta_path.exists():
                if csv_path.read_bytes().count(b"\n") <= 1:  # at most the header
                    csv_path.unlink()
                continue
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, ValueError):
                continue  # listed as "sidecar unreadable"
            if not isinstance(meta, dict) or meta.get("stopped"):
                continue
            columns, rows = _summary_columns(csv_path)
            stamp = datetime.fromtimestamp(csv_path.stat().st_mtime, UTC).isoformat()
            criteria = (meta.get("preset") or {}).get("criteria", {})
            meta.update(
                samples=rows,
                stopped=stamp,
                summary=run_summary(columns, [], criteria),
                repaired="completed at start-up from the CSV: the server stopped while recording",
            )
            with contextlib.suppress(OSError):
                _atomic_write(meta_path, json.dumps(meta, indent=2))
                done.append(meta_path.stem)
        return done

    def start(self, name: str | None, meta: dict[str, Any]) -> str:
        """Open a new recording; ``name`` (optional) becomes part of its id."""
        if self.active is not None:
            raise RuntimeError(f"recording {self.active} is already running; stop it first")
        stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
        rec_id = check_id(f"{stamp}-{name}" if name else stamp)
        n = 1
        while (self.folder / f"{rec_id}.csv").exists():
            n += 1
            rec_id = check_id(f"{stamp}-{name or 'rec'}-{n}")
        self._meta = {
            "id": rec_id,
            "version": version(),
            "started": datetime.now(UTC).isoformat(),
            "columns": list(COLUMNS),
            "units": "SI: s, rad, m, N m, N",
            "samples": 0,
            **meta,
        }
        csv_path = self.folder / f"{rec_id}.csv"
        file = csv_path.open("wb", buffering=0)  # whole rows reach the disk, or none
        try:  # a full disk fails here: no half-open recording (and no file) is left behind
            _write_all(file, _csv_text([list(COLUMNS)]))
            _atomic_write(self.folder / f"{rec_id}.json", json.dumps(self._meta, indent=2))
        except OSError:
            with contextlib.suppress(OSError):
                file.close()
            csv_path.unlink(missing_ok=True)
            raise
        self._file, self._pending, self._pending_t0 = file, [], None
        self.active = rec_id
        self._last_flush = time.monotonic()
        self._columns = {c: [] for c in _SUMMARY_COLUMNS}
        self._events = []
        return rec_id

    def write(self, samples: list[dict[str, Any]]) -> None:
        """Append samples; they reach the disk once the last flush is a second old or
        they span :data:`PENDING_SPAN` of loop time."""
        if self._file is None:
            return

        for s in samples:
            self._pending.append([csv_cell(s.get(c, math.nan)) for c in COLUMNS])
            for c, values in self._columns.items():
                values.append(s.get(c, math.nan))
        self._meta["samples"] += len(samples)
        if samples and self._pending_t0 is None:
            self._pending_t0 = samples[0].get("t")
        now = time.monotonic()
        span = _span(self._pending_t0, samples[-1].get("t") if samples else None)
        if now - self._last_flush >= FLUSH_PERIOD or span >= PENDING_SPAN:
            self._flush()
            self._last_flush, self._pending_t0 = now, None

    def _flush(self) -> None:
        """Write the pending rows; on a full disk, cut the file back to its last whole row
        (a short write can end mid-row) and raise."""
        assert self._file is not None
        rows, self._pending = self._pending, []
        if not rows:
            return
        good = self._file.tell()
        try:
            _write_all(self._file, _csv_text(rows))
        except OSError:
            with contextlib.suppress(OSError):
                self._file.truncate(good)
                self._file.seek(good)
            self._meta["samples"] -= len(rows)  # what the disk holds
            raise

    def length(self) -> float:
        """Loop seconds the active recording spans (0 before its second sample)."""
        t = self._columns.get("t") or [0.0]
        return float(t[-1]) - float(t[0])

    def note_events(self, events: list[dict[str, Any]]) -> None:
        """Keep the loop's events (mode changes, throw results) for the run summary."""
        if self.active is not None:
            self._events.extend({k: v for k, v in e.items() if k != "points"} for e in events)

    def stop(self) -> str | None:
        """Close the active recording and finish its sidecar (with the run's summary and
        criteria results); returns its id."""
        rec_id = self.active
        if rec_id is None or self._file is None:
            return None
        try:
            self._flush()  # may raise (disk full): the recording ends all the same
        finally:
            with contextlib.suppress(OSError):
                self._file.close()
            self._file = None
            self.active = None
        self._meta["stopped"] = datetime.now(UTC).isoformat()
        criteria = (self._meta.get("preset") or {}).get("criteria", {})
        self._meta["summary"] = run_summary(self._columns, self._events, criteria)
        self._columns, self._events = {}, []
        _atomic_write(self.folder / f"{rec_id}.json", json.dumps(self._meta, indent=2))
        return rec_id

    def discard(self) -> str | None:
        """End the active recording and delete it (a run the lab started by itself and
        that did not finish: nobody asked for it); returns its id."""
        rec_id = self.active
        if rec_id is None or self._file is None:
            return None
        with contextlib.suppress(OSError):
            self._file.close()
        self._file, self.active = None, None
        self._pending, self._columns, self._events = [], {}, []
        self._pending_t0 = None
        for suffix in (".csv", ".json"):
            (self.folder / f"{rec_id}{suffix}").unlink(missing_ok=True)
        return rec_id

    def list(self) -> list[dict[str, Any]]:
        """Every recording's sidecar (newest first), with its CSV size."""
        out = []
        for meta_path in sorted(self.folder.glob("*.json"), reverse=True):
            csv_path = meta_path.with_suffix(".csv")
            if not csv_path.exists():
                continue
            try:  # the active one's sample count is in memory until it stops
                meta = (
                    self._meta
                    if meta_path.stem == self.active
                    else json.loads(meta_path.read_text())
                )
            except (OSError, ValueError):
                meta = {"id": meta_path.stem, "error": "sidecar unreadable"}
            entry = {k: meta.get(k) for k in ("id", "started", "stopped", "samples", "preset_name")}
            summary = meta.get("summary") or {}
            entry["criteria"] = summary.get("criteria")
            entry["passed"] = summary.get("passed")
            entry["bytes"] = csv_path.stat().st_size
            entry["active"] = meta_path.stem == self.active
            out.append(entry)
        return out

    def path(self, rec_id: str, suffix: str) -> Path:
        """The file of a recording; ``ValueError`` for a bad id, ``KeyError`` if absent."""
        path = self.folder / f"{check_id(rec_id)}{suffix}"
        if not path.is_file():
            raise KeyError(rec_id)
        return path


def _write_all(file: BinaryIO, data: bytes) -> None:
    """``data`` to an unbuffered file, looping over short writes (OSError when full)."""
    view = memoryview(data)
    while view:
        n = file.write(view)
        if not n:
            raise OSError(28, "No space left on device")
        view = view[n:]
