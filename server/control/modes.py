"""The mode state machine: which mode the rig is in and which it may go to next."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Mode(StrEnum):
    HOLD = "hold"  # beam level, no ball control
    BALANCE = "balance"  # ball on the flat part at any reference
    BALANCE_ROUND = "balance_round"  # ball on the tip of the rounded end, theta = pi/2
    THROW = "throw"  # approach, wind-up, launch, flight, catch, balance
    REVOLVE = "revolve"  # half turn carrying the ball over a rounded end (either)
    STOP = "stop"  # motor off: the safe state
    CALIBRATE = "calibrate"  # the camera calibration turns the beam to a marker, ball off


#: The modes a user may ask for and a preset may list; calibrate is the lab's own (the
#: calibration page enters it), so no mode request, preset or mode button offers it.
USER_MODES: tuple[Mode, ...] = tuple(m for m in Mode if m != Mode.CALIBRATE)
#: Every exercise has these, whatever its preset lists.
_ALWAYS = frozenset({Mode.HOLD, Mode.STOP, Mode.CALIBRATE})


#: Allowed transitions. STOP is reachable from everywhere and leaves only to HOLD
#: (re-arming is a deliberate act); a throw or revolve that finishes moves to BALANCE;
#: CALIBRATE is entered from HOLD (the beam level, the motor on) and leaves to HOLD.
TRANSITIONS: dict[Mode, frozenset[Mode]] = {
    Mode.HOLD: frozenset({Mode.HOLD, Mode.BALANCE, Mode.BALANCE_ROUND, Mode.STOP, Mode.CALIBRATE}),
    Mode.BALANCE: frozenset(
        {Mode.HOLD, Mode.BALANCE, Mode.BALANCE_ROUND, Mode.THROW, Mode.REVOLVE, Mode.STOP}
    ),
    Mode.BALANCE_ROUND: frozenset({Mode.HOLD, Mode.BALANCE, Mode.STOP}),
    Mode.THROW: frozenset({Mode.HOLD, Mode.BALANCE, Mode.STOP}),
    Mode.REVOLVE: frozenset({Mode.HOLD, Mode.BALANCE, Mode.STOP}),
    Mode.STOP: frozenset({Mode.HOLD, Mode.STOP}),
    Mode.CALIBRATE: frozenset({Mode.HOLD, Mode.STOP, Mode.CALIBRATE}),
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
        self.enabled = set(Mode) if enabled is None else enabled
        self.log: list[Transition] = []

    @property
    def enabled(self) -> set[Mode]:
        """The modes this exercise may enter: the preset's, and hold, stop and calibrate."""
        return self._enabled

    @enabled.setter
    def enabled(self, modes: set[Mode]) -> None:
        self._enabled = set(modes) | _ALWAYS

    def allowed(self) -> list[str]:
        """The modes a user may ask for now (calibrate is never one)."""
        return sorted(m.value for m in TRANSITIONS[self.mode] & self.enabled if m in USER_MODES)

    def check(self, requested: str | Mode, by_lab: bool = False) -> Mode:
        """The mode ``requested`` names if it may be entered now, else :class:`ModeError`.
        Only the lab itself (``by_lab``) enters a mode that is not a user's."""
        value = requested.value if isinstance(requested, Mode) else requested
        try:
            target = Mode(value)
        except ValueError:
            raise ModeError(self.mode, str(value), self.allowed()) from None
        legal = target in TRANSITIONS[self.mode] and target in self.enabled
        if not legal or not (by_lab or target in USER_MODES):
            raise ModeError(self.mode, target.value, self.allowed())
        return target

    def request(
        self, requested: str | Mode, t: float, reason: str, by_lab: bool = False
    ) -> Transition:
        """Move to ``requested`` or raise :class:`ModeError`."""
        target = self.check(requested, by_lab)
        tr = Transition(t, self.mode, target, reason)
        self.mode = target
        self.log.append(tr)
        return tr
