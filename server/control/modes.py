"""The mode state machine: which mode the rig is in and which it may go to next."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Mode(StrEnum):
    HOLD = "hold"  # beam level, no ball control
    BALANCE = "balance"  # ball on the flat part at any reference
    BALANCE_ROUND = "balance_round"  # ball on the tip of the rounded end, theta = pi/2
    THROW = "throw"  # approach, wind-up, launch, flight, catch, balance
    REVOLVE = "revolve"  # half turn carrying the ball over the rounded end
    STOP = "stop"  # motor off: the safe state


#: Allowed transitions. STOP is reachable from everywhere and leaves only to HOLD
#: (re-arming is a deliberate act); a throw or revolve that finishes moves to BALANCE.
TRANSITIONS: dict[Mode, frozenset[Mode]] = {
    Mode.HOLD: frozenset({Mode.HOLD, Mode.BALANCE, Mode.BALANCE_ROUND, Mode.STOP}),
    Mode.BALANCE: frozenset(
        {Mode.HOLD, Mode.BALANCE, Mode.BALANCE_ROUND, Mode.THROW, Mode.REVOLVE, Mode.STOP}
    ),
    Mode.BALANCE_ROUND: frozenset({Mode.HOLD, Mode.BALANCE, Mode.STOP}),
    Mode.THROW: frozenset({Mode.HOLD, Mode.BALANCE, Mode.STOP}),
    Mode.REVOLVE: frozenset({Mode.HOLD, Mode.BALANCE, Mode.STOP}),
    Mode.STOP: frozenset({Mode.HOLD, Mode.STOP}),
}


class ModeError(ValueError):
    """An illegal mode request; the message names the current and the allowed modes."""

    def __init__(self, current: Mode, requested: str, allowed: list[str]) -> None:
        self.current, self.requested, self.allowed = current, requested, allowed
        self.field = "mode"
        self.message = (
            f"cannot go from {current.value!r} to {requested!r}; "
            f"allowed from {current.value!r}: {', '.join(allowed)}"
        )
        super().__init__(f"mode: {self.message}")


@dataclass(frozen=True)
class Transition:
    t: float
    before: Mode
    after: Mode
    reason: str


class ModeMachine:
    """Current mode, explicit transitions and their log (time, reason)."""

    def __init__(self, initial: Mode = Mode.HOLD, enabled: set[Mode] | None = None) -> None:
        self.mode = initial
        self.enabled = set(Mode) if enabled is None else enabled | {Mode.HOLD, Mode.STOP}
        self.log: list[Transition] = []

    def allowed(self) -> list[str]:
        return sorted(m.value for m in TRANSITIONS[self.mode] if m in self.enabled)

    def check(self, requested: str | Mode) -> Mode:
        """The mode ``requested`` names if it may be entered now, else :class:`ModeError`."""
        value = requested.value if isinstance(requested, Mode) else requested
        try:
            target = Mode(value)
        except ValueError:
            raise ModeError(self.mode, str(value), self.allowed()) from None
        if target not in TRANSITIONS[self.mode] or target not in self.enabled:
            raise ModeError(self.mode, target.value, self.allowed())
        return target

    def request(self, requested: str | Mode, t: float, reason: str) -> Transition:
        """Move to ``requested`` or raise :class:`ModeError`."""
        target = self.check(requested)
        tr = Transition(t, self.mode, target, reason)
        self.mode = target
        self.log.append(tr)
        return tr
