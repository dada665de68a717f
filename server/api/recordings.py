"""Recordings: loop samples written as CSV incrementally, with a JSON sidecar.

A recording lives in ``DATA_DIR/recordings/<id>.csv`` and ``<id>.json``. The CSV is
flushed at least once per second, so a crash loses at most a second; the sidecar holds
the physical parameters, gains, preset and software version, and is rewritten
atomically when the recording stops. Ids are ``[A-Za-z0-9_-]`` only, so no name can
escape the recordings folder.
"""

from __future__ import annotations

import csv
import json
import math
import re
import time
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, TextIO

#: The loop sample fields, in the CSV's column order.
COLUMNS = (
    "t", "mode", "phase", "contact", "theta", "theta_ref", "theta_dot", "ball_x", "ball_y",
    "d", "d_ref", "d_measured", "alpha", "tau", "normal_force", "ball_found",
)  # fmt: skip
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,79}$")
FLUSH_PERIOD = 1.0  # s


def version() -> str:
    try:
        return metadata.version("flying-ball-and-beam")
    except metadata.PackageNotFoundError:
        return "unknown"


def check_id(rec_id: str) -> str:
    """``rec_id`` if it is a valid recording id, else ``ValueError`` naming the rule."""
    if not _ID.match(rec_id):
        raise ValueError(
            "recording id: 1-80 characters of letters, digits, '_' and '-', starting with a "
            f"letter or digit; got {rec_id!r}"
        )
    return rec_id


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _cell(value: Any) -> Any:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


class Recorder:
    """At most one recording at a time, written from the web side's batches."""

    def __init__(self, data_dir: Path) -> None:
        self.folder = data_dir / "recordings"
        self.folder.mkdir(parents=True, exist_ok=True)
        self.active: str | None = None
        self._file: TextIO | None = None
        self._writer: Any = None
        self._meta: dict[str, Any] = {}
        self._last_flush = 0.0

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
        self._file = (self.folder / f"{rec_id}.csv").open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(COLUMNS)
        self._file.flush()
        self._meta = {
            "id": rec_id,
            "version": version(),
            "started": datetime.now(UTC).isoformat(),
            "columns": list(COLUMNS),
            "units": "SI: s, rad, m, N m, N",
            "samples": 0,
            **meta,
        }
        _atomic_write(self.folder / f"{rec_id}.json", json.dumps(self._meta, indent=2))
        self.active = rec_id
        self._last_flush = time.monotonic()
        return rec_id

    def write(self, samples: list[dict[str, Any]]) -> None:
        """Append samples; flush when the last flush is a second old."""
        if self._writer is None or self._file is None:
            return
        for s in samples:
            self._writer.writerow([_cell(s.get(c, math.nan)) for c in COLUMNS])
        self._meta["samples"] += len(samples)
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_PERIOD:
            self._file.flush()
            self._last_flush = now

    def stop(self) -> str | None:
        """Close the active recording and finish its sidecar; returns its id."""
        rec_id = self.active
        if rec_id is None or self._file is None:
            return None
        self._file.close()
        self._file = self._writer = None
        self.active = None
        self._meta["stopped"] = datetime.now(UTC).isoformat()
        _atomic_write(self.folder / f"{rec_id}.json", json.dumps(self._meta, indent=2))
        return rec_id

    def list(self) -> list[dict[str, Any]]:
        """Every recording's sidecar (newest first), with its CSV size."""
        out = []
        for meta_path in sorted(self.folder.glob("*.json"), reverse=True):
            csv_path = meta_path.with_suffix(".csv")
            if not csv_path.exists():
                continue
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, ValueError):
                meta = {"id": meta_path.stem, "error": "sidecar unreadable"}
            entry = {k: meta.get(k) for k in ("id", "started", "stopped", "samples", "preset_name")}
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
