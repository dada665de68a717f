"""Physics of the Flying Ball and Beam: parameters, hybrid dynamics, linearization.

No web, no hardware: a notebook can ``import sim`` alone. The names below are imported
when first used (PEP 562), so ``from sim import Params`` does not import scipy's
optimizer with the plant: the lab server's web side starts without it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim import batch
    from sim.linearize import linearize
    from sim.params import Params
    from sim.plant import Plant
    from sim.simulate import Trajectory, simulate
    from sim.state import CONTACTS, Event, State

#: each public name and the module that defines it
_HOMES = {
    "CONTACTS": "sim.state",
    "Event": "sim.state",
    "Params": "sim.params",
    "Plant": "sim.plant",
    "State": "sim.state",
    "Trajectory": "sim.simulate",
    "batch": "sim.batch",
    "linearize": "sim.linearize",
    "simulate": "sim.simulate",
}
__all__ = [
    "CONTACTS",
    "Event",
    "Params",
    "Plant",
    "State",
    "Trajectory",
    "batch",
    "linearize",
    "simulate",
]


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    module = importlib.import_module(_HOMES[name])
    value = module if name == "batch" else getattr(module, name)
    globals()[name] = value  # once imported, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
