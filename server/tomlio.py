"""TOML writing and the rig config file: one writer for presets, motor, camera, identification.

Python reads TOML (``tomllib``) but cannot write it; tomlkit writes it, and edits a file
in place keeping what a person wrote: comments, the order of keys and tables, blank lines
and the spelling of values nobody changed. Before anything is written the values are
checked against what TOML holds: booleans, 64-bit integers, finite floats (written as
``repr``, so they read back exactly), strings, dates and times, arrays (nested too, e.g.
a 3x3 matrix) and tables; NaN and infinity have no place in a config and raise
``ValueError`` naming the key (``camera.H[1][1]``).

The rig config holds one table per subsystem (``[motor]``, ``[camera]``,
``[identification]``); :func:`update_table` rewrites one of them atomically, changing
only the values that changed: a teacher's comments and the other tables stay as they were.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomlkit
from tomlkit.items import InlineTable, Table

_INT_RANGE = (-(2**63), 2**63 - 1)  # TOML integers are 64-bit


def dumps(data: Mapping[str, Any]) -> str:
    """``data`` as a TOML document (``tomllib.loads(dumps(data)) == data``)."""
    return tomlkit.dumps(_checked(data, ""))


def read_table(path: str | Path, table: str) -> dict[str, Any]:
    """The ``[table]`` of a TOML file (empty when the file or the table is missing)."""
    path = Path(path)
    value = _parse(path, _source(path)).get(table, {})
    if not isinstance(value, dict):
        raise ValueError(f"{path}: [{table}] must be a table, got {type(value).__name__}")
    return value


def update_table(path: str | Path, table: str, values: Mapping[str, Any]) -> None:
    """Replace (or add) ``[table]`` of a TOML file, keeping everything else as written.

    Keys of the table that ``values`` lacks go, changed values are rewritten in place
    (a comment after one stays), unchanged ones keep their spelling (``0.010``), new
    ones are added; comments, blank lines and the other tables are not touched.

    The new content goes to a temporary file in the same folder, which then replaces the
    file with ``os.replace``: a reader sees the old file or the new one, never a torn
    one, and a failure (bad value, full disk) leaves the old file as it was.
    """
    path = Path(path)
    text = _source(path)
    _parse(path, text)  # a broken file is refused, never overwritten
    doc = tomlkit.parse(text)
    new = _checked(values, table)
    current = doc.get(table)
    if isinstance(current, Table | InlineTable):
        _merge(current, new)
    else:
        doc[table] = new
    text = tomlkit.dumps(doc)
    mode = path.stat().st_mode & 0o7777 if path.exists() else 0o644
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _source(path: Path) -> str:
    """The file's text ("" when it does not exist yet)."""
    try:
        return path.read_text(encoding="utf-8") if path.exists() else ""
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc


def _parse(path: Path, text: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc


def _merge(table: Table | InlineTable, new: Mapping[str, Any]) -> None:
    """Make ``table`` (a tomlkit table, edited in place) hold exactly ``new``."""
    for key in [k for k in table if k not in new]:
        del table[key]
    for key, value in new.items():
        old = table.get(key)
        if isinstance(value, dict) and isinstance(old, Table | InlineTable):
            _merge(old, value)
        elif old is None or not _same(_plain(old), value):
            table[key] = value


def _plain(item: Any) -> Any:
    return item.unwrap() if hasattr(item, "unwrap") else item


def _same(a: Any, b: Any) -> bool:
    """Equal as TOML values: same types, floats bit for bit (``1 != 1.0``, ``0.0 != -0.0``)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and repr(a) == repr(b)


def _checked(value: Any, label: str) -> Any:
    """``value`` with tuples as lists, or ``ValueError`` naming the first thing TOML
    cannot hold; ``label`` names it (``camera.H[0][1]``, ``runs[2].t``)."""
    if isinstance(value, Mapping):
        for key in value:
            if not isinstance(key, str):
                raise ValueError(f"TOML keys are strings, got {key!r}")
            _text(key, repr(key))
        return {k: _checked(v, _join(label, k)) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_checked(v, f"{label}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        if not _INT_RANGE[0] <= value <= _INT_RANGE[1]:
            raise ValueError(f"{label}: TOML integers are 64-bit, got {value}")
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{label}: must be a finite number, got {value!r}")
        return value
    if isinstance(value, str):
        return _text(value, label)
    if isinstance(value, dt.time) and value.tzinfo is not None:
        raise ValueError(f"{label}: TOML times have no time zone, got {value!r}")
    if isinstance(value, dt.datetime | dt.date | dt.time):
        return value
    raise ValueError(
        f"{label}: TOML cannot hold a {type(value).__name__} ({value!r}); "
        "use a bool, int, float, str, date/time, list or dict"
    )


def _text(text: str, label: str) -> str:
    if any("\ud800" <= c <= "\udfff" for c in text):
        raise ValueError(f"{label}: lone surrogate in {text!r} is not Unicode text")
    return text


def _join(label: str, key: str) -> str:
    return f"{label}.{key}" if label else key
