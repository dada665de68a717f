"""TOML writing and the rig config file: one writer for presets, motor, camera, identification.

Python reads TOML (``tomllib``) but cannot write it; :func:`dumps` writes the subset our
files use: booleans, 64-bit integers, finite floats (``repr``, so they read back exactly),
strings, dates and times, arrays (nested too, e.g. a 3x3 matrix), tables, arrays of
tables, and inline tables for tables inside arrays that are not arrays of tables. NaN
and infinity have no place in a config and raise ``ValueError`` naming the key.

The rig config holds one table per subsystem (``[motor]``, ``[camera]``,
``[identification]``); :func:`update_table` rewrites one of them atomically and keeps the
others' data (comments are not kept: the file is rewritten from its parsed content).
"""

from __future__ import annotations

import datetime as dt
import math
import os
import re
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_ESCAPES = {
    "\\": "\\\\",
    '"': '\\"',
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}
_INT_RANGE = (-(2**63), 2**63 - 1)  # TOML integers are 64-bit


def dumps(data: Mapping[str, Any]) -> str:
    """``data`` as a TOML document (``tomllib.loads(dumps(data)) == data``)."""
    lines: list[str] = []
    _table(data, (), "", lines, header=None)
    return "\n".join(lines).lstrip("\n") + "\n"


def read_table(path: str | Path, table: str) -> dict[str, Any]:
    """The ``[table]`` of a TOML file (empty when the file or the table is missing)."""
    value = _read(Path(path)).get(table, {})
    if not isinstance(value, dict):
        raise ValueError(f"{path}: [{table}] must be a table, got {type(value).__name__}")
    return value


def update_table(path: str | Path, table: str, values: Mapping[str, Any]) -> None:
    """Replace (or add) ``[table]`` of a TOML file, keeping every other table's data.

    The new content goes to a temporary file in the same folder, which then replaces the
    file with ``os.replace``: a reader sees the old file or the new one, never a torn
    one, and a failure (bad value, full disk) leaves the old file as it was.
    """
    path = Path(path)
    data = _read(path)
    data[table] = dict(values)
    text = dumps(data)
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


def _read(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc


def _table(
    table: Mapping[str, Any],
    keys: tuple[str, ...],
    label: str,
    lines: list[str],
    header: str | None,
) -> None:
    """Key/value lines of ``table`` under ``header``, then its sub-tables and arrays of tables.

    ``keys`` name the table in headers, ``label`` in errors (with indices: ``runs[2].t``);
    ``header`` None writes no header (the root, or a table holding only tables).
    """
    simple = {k: v for k, v in table.items() if not _is_table(v) and not _is_table_array(v)}
    if header is not None:
        lines += ["", header]
    lines += [f"{_key(k)} = {_value(v, _join(label, k))}" for k, v in simple.items()]
    for k, v in table.items():
        sub = (*keys, k)
        name = ".".join(map(_key, sub))
        if _is_table(v):
            only_tables = v and all(_is_table(x) or _is_table_array(x) for x in v.values())
            _table(v, sub, _join(label, k), lines, None if only_tables else f"[{name}]")
        elif _is_table_array(v):
            for i, item in enumerate(v):
                _table(item, sub, f"{_join(label, k)}[{i}]", lines, f"[[{name}]]")


def _is_table(value: Any) -> bool:
    return isinstance(value, Mapping)


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list | tuple) and bool(value) and all(map(_is_table, value))


def _value(value: Any, label: str) -> str:
    """One inline TOML value; ``label`` names it in errors (``camera.H[0][1]``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if not _INT_RANGE[0] <= value <= _INT_RANGE[1]:
            raise ValueError(f"{label}: TOML integers are 64-bit, got {value}")
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{label}: must be a finite number, got {value!r}")
        return repr(value)
    if isinstance(value, str):
        return _string(value, label)
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    if isinstance(value, dt.time):
        if value.tzinfo is not None:
            raise ValueError(f"{label}: TOML times have no time zone, got {value!r}")
        return value.isoformat()
    if isinstance(value, list | tuple):
        items = (_value(v, f"{label}[{i}]") for i, v in enumerate(value))
        return "[" + ", ".join(items) + "]"
    if isinstance(value, Mapping):
        pairs = (f"{_key(k)} = {_value(v, _join(label, k))}" for k, v in value.items())
        return "{ " + ", ".join(pairs) + " }" if value else "{}"
    raise ValueError(
        f"{label}: TOML cannot hold a {type(value).__name__} ({value!r}); "
        "use a bool, int, float, str, date/time, list or dict"
    )


def _key(key: str) -> str:
    if not isinstance(key, str):
        raise ValueError(f"TOML keys are strings, got {key!r}")
    return key if _BARE_KEY.fullmatch(key) else _string(key, repr(key))


def _string(text: str, label: str) -> str:
    """A basic string: quotes, backslashes and control characters escaped."""
    out = []
    for c in text:
        if c in _ESCAPES:
            out.append(_ESCAPES[c])
        elif c < " " or c == "\x7f":
            out.append(f"\\u{ord(c):04x}")
        elif "\ud800" <= c <= "\udfff":
            raise ValueError(f"{label}: lone surrogate {c!r} is not Unicode text")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _join(label: str, key: str) -> str:
    return f"{label}.{key}" if label else key
