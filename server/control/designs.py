"""Controller designs cached by their inputs, so that no mode request designs in the tick.

A behaviour is built when its mode is requested, between two 5 ms ticks of the loop.
Its linear model (``sim.linearize``), its LQR (a Riccati equation) and a face balancer's
gains at a reference take 1-6 ms each here and several times that on a Raspberry Pi 4.
Each is computed through :func:`cached`, keyed by everything it depends on (the
parameters, the weights, the reference, the loop's period), so a design made once is
taken from memory afterwards. :meth:`server.lab.LabCore.configure` builds the preset's
behaviours once (``Supervisor.prepare``); the web side runs the same pass for a preset
it sends (an activation, an edit, a new ball friction), and a request whose design
depends on what it asks (a gains apply's new weights, a throw's release and target, a
revolve's target) has it made there too, by :func:`server.commands.prepare` under
:func:`recording`, which sends the designs with the command for the loop to
:func:`learn`: the loop's configure then takes them from memory.

Cached values are shared: arrays in them are read-only (a caller that would change one
gets an error, not another behaviour's design changed).
"""

from __future__ import annotations

import contextlib
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from typing import Any, TypeVar

import numpy as np

from sim import linearize  # (the package's name: the submodule shares it)
from sim.params import Params

T = TypeVar("T")
#: Designs kept, newest used last out (a class of students trying weights makes many).
CAPACITY = 256

_designs: OrderedDict[Hashable, Any] = OrderedDict()
_local = threading.local()  # each thread's recordings (the web side prepares in several)
#: How many designs were computed (not taken from memory) in this process: the tests
#: check that a mode request's tick adds none.
made = 0


def _frozen(value: Any) -> Any:
    """``value`` with its arrays (also inside tuples and dataclasses) made read-only."""
    if isinstance(value, np.ndarray):
        value.flags.writeable = False
    elif isinstance(value, tuple):
        for v in value:
            _frozen(v)
    elif hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            _frozen(getattr(value, name))
    return value


def cached(key: Hashable, make: Callable[[], T]) -> T:
    """The design ``make()`` for ``key``: from memory, or computed now and remembered."""
    global made
    if key in _designs:
        _designs.move_to_end(key)
        value = _designs[key]
    else:
        value = _frozen(make())
        made += 1
        _designs[key] = value
        if len(_designs) > CAPACITY:
            _designs.popitem(last=False)
    for rec in getattr(_local, "recordings", ()):
        rec[key] = value
    return value


def learn(entries: dict[Hashable, Any]) -> None:
    """Remember designs made elsewhere (the web side's, sent with a command)."""
    for key, value in entries.items():
        _designs[key] = _frozen(value)
        _designs.move_to_end(key)
    while len(_designs) > CAPACITY:
        _designs.popitem(last=False)


@contextlib.contextmanager
def recording() -> Iterator[dict[Hashable, Any]]:
    """Collect every design made or taken from memory inside the ``with`` block."""
    rec: dict[Hashable, Any] = {}
    if not hasattr(_local, "recordings"):
        _local.recordings = []
    _local.recordings.append(rec)
    try:
        yield rec
    finally:
        _local.recordings.remove(rec)


def key_of(*parts: Any) -> tuple:
    """A hashable key of design inputs: arrays by shape and bytes, the rest as they are."""
    return tuple(
        (p.shape, np.ascontiguousarray(p, float).tobytes()) if isinstance(p, np.ndarray) else p
        for p in parts
    )


def linearized(mode: str, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """``sim.linearize(mode, params)`` (the exact model), made once per parameter set."""
    return cached(("linearize", mode, params), lambda: linearize(mode, params))
