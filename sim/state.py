"""The user-facing state of the hybrid system and the record of its events."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

CONTACTS = ("flat", "rounded", "flight", "lost")
FACES = ("top", "bottom")
ENDS = ("right", "left")
NAN = math.nan

#: Keys a mapping must give per contact, besides ``contact``.
REQUIRED = {
    "flat": ("theta", "theta_dot", "d", "d_dot"),
    "rounded": ("theta", "theta_dot", "alpha", "alpha_dot"),
    "flight": ("theta", "theta_dot", "x", "y", "x_dot", "y_dot"),
    "lost": ("theta", "theta_dot"),
}
OPTIONAL = ("face", "end", "spin")


@dataclass(frozen=True)
class State:
    """Beam angle and rate plus the ball's coordinates for its contact mode.

    ``d, d_dot`` apply on a flat face (``face`` says which), ``alpha, alpha_dot`` on a
    rounded end (``end`` says which); ``x, y, x_dot, y_dot`` (world frame at the pivot)
    and ``spin`` (ball angular velocity, rad/s) are filled whenever the ball is on the
    rig. Coordinates that do not apply are NaN.
    """

    contact: str
    theta: float
    theta_dot: float
    d: float = NAN
    d_dot: float = NAN
    alpha: float = NAN
    alpha_dot: float = NAN
    x: float = NAN
    y: float = NAN
    x_dot: float = NAN
    y_dot: float = NAN
    spin: float = NAN
    face: str = "top"
    end: str = "right"

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> State:
        """Validate a mapping such as ``{"contact": "flat", "theta": 0, ...}``."""
        contact = data.get("contact")
        if contact not in CONTACTS:
            raise ValueError(
                f"state.contact: must be one of {', '.join(CONTACTS)}, got {contact!r}"
            )
        allowed = {"contact", *REQUIRED[contact], *OPTIONAL}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ValueError(
                f"state: key(s) {', '.join(unknown)} do not apply to contact {contact!r}; "
                f"allowed: {', '.join(sorted(allowed))}"
            )
        values: dict[str, Any] = {"contact": contact}
        for key in REQUIRED[contact]:
            if key not in data:
                raise ValueError(f"state.{key}: required for contact {contact!r}")
            values[key] = _finite(key, data[key])
        if "spin" in data:
            values["spin"] = _finite("spin", data["spin"])
        if data.get("face", "top") not in FACES:
            raise ValueError(f"state.face: must be one of {', '.join(FACES)}, got {data['face']!r}")
        if data.get("end", "right") not in ENDS:
            raise ValueError(f"state.end: must be one of {', '.join(ENDS)}, got {data['end']!r}")
        values["face"] = data.get("face", "top")
        values["end"] = data.get("end", "right")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


_new = object.__new__
_set = object.__setattr__


def make_state(values: dict[str, Any]) -> State:
    """A :class:`State` from a dict of every field, already checked (the plant's hot path).

    Equal to ``State(**values)`` but several times faster: the dict becomes the
    instance's ``__dict__`` instead of 14 frozen-dataclass ``__setattr__`` calls.
    """
    st = _new(State)
    _set(st, "__dict__", values)
    return st


def _finite(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"state.{key}: must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Event:
    """A hybrid transition: time, kind and the contact modes it joins."""

    t: float
    kind: str  # "edge" (face <-> end), "liftoff", "impact", "bounce", "lost"
    before: str
    after: str
    detail: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
