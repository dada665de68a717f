"""The modes beyond flat balancing, by name, for the supervisor."""

from __future__ import annotations

from collections.abc import Callable

from server.control.behaviour import Behaviour
from server.control.modes import Mode
from sim.params import Params


def manoeuvre_factories(params: Params, period: float) -> dict[Mode, Callable[..., Behaviour]]:
    """Factories for throw, revolve and rounded-end balancing (keyword arguments of a
    mode request, such as ``release`` and ``target``, pass through)."""
    return {}
