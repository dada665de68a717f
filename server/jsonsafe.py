"""Values made strict JSON: the one helper for everything the server sends or writes.

Python's ``json`` writes NaN and infinities as ``NaN``/``Infinity``, which browsers'
``JSON.parse`` and strict readers refuse, and cannot write numpy scalars at all. The
WebSocket, the REST replies, recordings' summaries and ``summary.json`` all pass their
values through :func:`json_safe` first.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """``value`` as strict JSON: NaN and infinities ``None``, numpy scalars and arrays
    Python numbers and lists, tuples lists, keys strings, any other object its ``str``."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    return str(value)
