"""The folder for results that are slow to compute and safe to recompute.

``$XDG_CACHE_HOME/flyingball`` (``~/.cache/flyingball``), or the temporary folder when
that cannot be created (a read-only home on a classroom laptop).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def cache_dir() -> Path:
    """The cache folder, created if needed."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "flyingball"
    try:
        base.mkdir(parents=True, exist_ok=True)
        return base
    except OSError:
        return Path(tempfile.gettempdir())
