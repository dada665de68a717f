"""Guided measurements on the rig, tick by tick: the ball's releases and static moments.

A procedure is driven through the ``Rig`` interface one tick at a time (``step(reading)
-> command``), so the same object runs from the CLI (:func:`run_procedure`, on the
virtual clock for the emulated rig, on the wall clock for the hardware) and from a loop
that ticks anyway (:class:`server.lab.LabCore`, for the teacher's page). The ball is put
on and taken off by ``hands``: on the simulated and emulated rigs :class:`EmulatedHands`
(``place_ball`` / ``remove_ball``); on the real rig ``None``, and
the procedure's :attr:`prompt` tells the teacher what to do and waits until the camera
sees it done.

- :class:`BallReleases`: the beam held at each tilt (position mode), the ball let go at
  rest near the high end, its camera track recorded until it nears the low end; gives
  the :class:`~server.rig.ball_friction.BallRun` list that
  :func:`~server.rig.ball_friction.fit_ball_friction` fits.
- :class:`StaticMoments`: the beam held level (a slow outer integrator on top of the
  position mode keeps the encoder at 0), first without the ball, then with the ball at
  each position; per
  position the mean reported torque and the camera's mean ball x; gives what
  :func:`~server.rig.torque_constant.fit_torque_ratio` fits.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from server.control.transforms import signed_distance
from server.rig.ball_friction import BallRun
from server.rig.torque_constant import Moment
from server.rig_io import CameraMeasurement, MotorCommand, RigReading

TICK = 0.005  # s between motor commands (the loop's 200 Hz)
HOLD_KP = 5.0  # N m/rad: the ball's moment (<= 0.03 N m) bends the hold by < 6 mrad
HOLD_KD = 0.1  # N m s/rad
HOLD_TORQUE = 0.3  # N m, largest torque of a hold
RAMP_RATE = 0.5  # rad/s, how fast the beam turns to a tilt
SETTLE = 0.5  # s the beam holds a new angle before the ball goes on
#: Default tilts of the releases, rad: both signs (a level offset cancels), two sizes.
DEFAULT_TILTS = (0.04, -0.04, 0.07, -0.07)
TILT_MIN, TILT_MAX = 0.01, 0.15  # rad, the size of a release's tilt (either sign)
MAX_TILTS = 8  # releases in one measurement
RELEASE_MARGIN = 0.015  # m from the face's end where the ball is let go
RECORD_LIMIT = 30.0  # s a release may take before it is cut off
NEAR = 0.02  # m: the teacher's ball is "at" a spot within this
LEVEL_KI = 20.0  # 1/s, the level hold's outer integrator
LEVEL_TRIM = 0.05  # rad, largest correction of the level hold's target
#: Default ball positions of the static moments, m (measured after the beam alone).
DEFAULT_POSITIONS = (-0.06, 0.0, 0.06)
MOMENT_SETTLE = 1.0  # s after the ball goes on before averaging
MOMENT_AVERAGE = 1.0  # s averaged per position


class Hands(Protocol):
    """Who puts the ball on the beam and takes it off."""

    def place(self, d: float) -> None: ...

    def lift(self) -> None: ...


class EmulatedHands:
    """The emulated (or simulated) rig's own: :meth:`place_ball` and :meth:`remove_ball`."""

    def __init__(self, rig: Any) -> None:
        self.rig = rig

    def place(self, d: float) -> None:
        self.rig.place_ball(d)

    def lift(self) -> None:
        self.rig.remove_ball()


def hold_command(angle: float, torque: float = 0.0, limit: float = HOLD_TORQUE) -> MotorCommand:
    """Position mode at ``angle`` (rad) with the measurements' stiff gains."""
    return MotorCommand(torque=torque, position=angle, kp=HOLD_KP, kd=HOLD_KD, max_torque=limit)


def ramp(angle: float, goal: float) -> float:
    """One tick of turning the hold's target from ``angle`` towards ``goal`` (rad)."""
    step = RAMP_RATE * TICK
    return goal if abs(goal - angle) <= step else angle + math.copysign(step, goal - angle)


def ball_d(cam: CameraMeasurement, theta: float) -> float:
    """The ball's d on the beam at angle ``theta`` (NaN without the ball), m."""
    return signed_distance(cam.x, cam.y, theta) if cam.found else math.nan


@dataclass
class _Record:
    t: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    torque: list[float] = field(default_factory=list)
    seen: set[int] = field(default_factory=set)
    t_cam: list[float] = field(default_factory=list)
    cam: list[CameraMeasurement] = field(default_factory=list)

    def add(self, r: RigReading) -> CameraMeasurement | None:
        """Append the reading; the camera measurement if it is a new frame."""
        self.t.append(r.t)
        self.theta.append(r.theta)
        self.torque.append(r.torque)
        cam = r.camera
        if cam is None or cam.seq in self.seen:
            return None
        self.seen.add(cam.seq)
        self.t_cam.append(cam.t_capture)
        self.cam.append(cam)
        return cam

    def theta_at(self, t: float) -> float:
        return float(np.interp(t, self.t, self.theta))


class BallReleases:
    """One release per tilt (see the module docstring); :attr:`runs` when :attr:`done`."""

    def __init__(
        self,
        d1: float,
        tilts: Sequence[float] = DEFAULT_TILTS,
        hands: Hands | None = None,
        torque_limit: float = HOLD_TORQUE,
    ) -> None:
        for tilt in tilts:
            if not (math.isfinite(tilt) and TILT_MIN <= abs(tilt) <= TILT_MAX):
                raise ValueError(
                    f"tilts: each must be within {TILT_MIN:g}..{TILT_MAX:g} rad in size, "
                    f"got {tilt!r}"
                )
        if not 1 <= len(tilts) <= MAX_TILTS:
            raise ValueError(f"tilts: need 1 to {MAX_TILTS}, got {len(tilts)}")
        self.tilts = tuple(tilts)
        self.hands = hands
        self.limit = min(HOLD_TORQUE, torque_limit)
        self.end = 0.5 * d1 - RELEASE_MARGIN  # release and stop at this |d|
        self.runs: list[BallRun] = []
        self.prompt = ""
        self.done = False
        self._k = 0  # the tilt under way
        self._phase = "lift"
        self._angle: float | None = None  # the hold's present target, rad
        self._since = 0.0
        self._rec = _Record()

    @property
    def phase(self) -> str:
        """The step under way: ``lift``, ``turn``, ``place`` or ``record``."""
        return self._phase

    @property
    def start(self) -> float:
        """Where the ball is let go on the present tilt: its high end, m."""
        return math.copysign(self.end, self.tilts[self._k])

    def step(self, r: RigReading) -> MotorCommand:
        """One tick: the command for the rig (position hold throughout)."""
        if self._angle is None:
            self._angle = r.theta
        tilt = self.tilts[min(self._k, len(self.tilts) - 1)]
        getattr(self, f"_{self._phase}")(r, tilt)
        return hold_command(self._angle, limit=self.limit)

    def _go(self, phase: str, t: float, prompt: str = "") -> None:
        self._phase, self._since, self.prompt = phase, t, prompt

    def _lift(self, r: RigReading, tilt: float) -> None:
        """Ball off before the beam turns (the teacher takes it: wait until it is gone)."""
        if self.hands is not None:
            self.hands.lift()
        elif r.camera is None or r.camera.found:  # no frame yet, or the ball in sight
            self.prompt = "Take the ball off the beam."
            return
        self._go("turn", r.t)

    def _turn(self, r: RigReading, tilt: float) -> None:
        """Ramp the beam to the tilt, then let it settle there."""
        if self._angle != tilt:
            self._angle = ramp(self._angle, tilt)
            self._since = r.t
            return
        if r.t - self._since >= SETTLE:
            self._rec = _Record()
            where = f"{1e3 * self.start:+.0f} mm"
            self._go("place", r.t, f"Hold the ball still at the high end (d = {where}), "
                     "then let it go without pushing.")  # fmt: skip

    def _place(self, r: RigReading, tilt: float) -> None:
        cam = self._rec.add(r)
        if self.hands is not None:
            self.hands.place(self.start)
            self._go("record", r.t)
            return
        if cam is None:
            return
        if abs(ball_d(cam, self._rec.theta_at(cam.t_capture)) - self.start) < NEAR:
            self._go("record", r.t, "Recording: let the ball go; it rolls to the low end.")

    def _record(self, r: RigReading, tilt: float) -> None:
        cam = self._rec.add(r)
        if cam is not None:
            d = ball_d(cam, self._rec.theta_at(cam.t_capture))
            past = math.isfinite(d) and d * math.copysign(1.0, tilt) < -self.end
            if not past and r.t - self._since < RECORD_LIMIT:
                return
        elif r.t - self._since < RECORD_LIMIT:
            return
        rec = self._rec
        ds = [ball_d(c, rec.theta_at(c.t_capture)) for c in rec.cam]
        self.runs.append(BallRun(np.array(rec.t), np.array(rec.theta), np.array(rec.t_cam),
                                 np.array(ds)))  # fmt: skip
        self._k += 1
        if self._k == len(self.tilts):
            if self.hands is not None:
                self.hands.lift()
            self.done, self.prompt = True, "Take the ball off the beam: done."
            return
        self._go("lift", r.t)


class StaticMoments:
    """The level beam with the ball at each position (see the module docstring)."""

    def __init__(
        self,
        positions: Sequence[float] = DEFAULT_POSITIONS,
        hands: Hands | None = None,
        torque_limit: float = HOLD_TORQUE,
    ) -> None:
        for d in positions:
            if not (math.isfinite(d) and abs(d) <= 0.07):
                raise ValueError(f"positions: each must be within [-0.07, 0.07] m, got {d!r}")
        if len(positions) < 2:
            raise ValueError("positions: need at least two ball positions")
        self.positions: tuple[float | None, ...] = (None, *positions)  # None: the beam alone
        self.hands = hands
        self.limit = min(HOLD_TORQUE, torque_limit)
        self.moments: list[Moment] = []
        self.prompt = ""
        self.done = False
        self._k = 0
        self._level: float | None = None  # the ramp's target on the way to level, rad
        self._trim = 0.0  # the integrator's correction of the level target, rad
        self._since = 0.0
        self._placed = False
        self._rec = _Record()

    def step(self, r: RigReading) -> MotorCommand:
        """One tick: turn the beam level, then hold it there and measure."""
        if self._level is None:
            self._level = r.theta
        if self._level != 0.0:
            self._level = ramp(self._level, 0.0)
            return hold_command(self._level, limit=self.limit)
        # outer integrator: the target is trimmed until the encoder reads level
        trim = self._trim - LEVEL_KI * r.theta * TICK
        self._trim = min(max(trim, -LEVEL_TRIM), LEVEL_TRIM)
        if not self.done:
            self._position(r)
        return hold_command(self._trim, limit=self.limit)

    def _position(self, r: RigReading) -> None:
        d = self.positions[self._k]
        if not self._placed:
            if self.hands is not None and d is None:
                self.hands.lift()
            elif self.hands is not None:
                self.hands.place(d)
            elif not self._teacher_done(r, d):
                return
            self._placed, self._since, self._rec = True, r.t, _Record()
            self.prompt = "Measuring: keep hands off the beam."
            return
        if r.t - self._since < MOMENT_SETTLE:
            return
        self._rec.add(r)
        if r.t - self._since < MOMENT_SETTLE + MOMENT_AVERAGE:
            return
        self.moments.append(self._moment(d))
        self._k += 1
        self._placed = False
        if self._k == len(self.positions):
            self.done, self.prompt = True, "Done."

    def _teacher_done(self, r: RigReading, d: float | None) -> bool:
        cam = r.camera
        if d is None:
            self.prompt = "Take the ball off the beam."
            return cam is not None and not cam.found
        self.prompt = f"Put the ball on the beam at d = {1e3 * d:+.0f} mm and let it rest there."
        return cam is not None and cam.found and abs(ball_d(cam, r.theta) - d) < NEAR

    def _moment(self, d: float | None) -> Moment:
        tau = np.asarray(self._rec.torque, float)
        xs = np.array([c.x for c in self._rec.cam if c.found])
        sem = float(np.std(tau) / math.sqrt(len(tau))) if len(tau) > 1 else math.inf
        x = float(np.mean(xs)) if d is not None and len(xs) else math.nan
        return Moment(d, float(np.mean(tau)), sem, x, len(xs))


class Procedure(Protocol):
    prompt: str
    done: bool

    def step(self, r: RigReading) -> MotorCommand: ...


def run_procedure(
    rig: Any,
    procedure: Procedure,
    *,
    realtime: bool,
    timeout: float = 600.0,
    say: Callable[[str], None] = print,
) -> None:
    """Tick ``procedure`` on ``rig`` until done: on the rig's own virtual clock (the
    emulated rig) or paced by the wall clock (``realtime``, the hardware). Each new
    prompt is passed to ``say``. The motor is stopped at the end, whatever happens."""
    t, said = 0.0, ""
    start = time.perf_counter()
    try:
        while not procedure.done:
            if t > timeout:
                raise RuntimeError(f"not done within {timeout:g} s ({procedure.prompt!r})")
            if realtime:
                delay = start + t - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            r = rig.read(t)
            if not r.motor_ok:
                raise RuntimeError(f"the motor stopped: {r.fault}")
            cmd = procedure.step(r)
            if procedure.prompt and procedure.prompt != said:
                said = procedure.prompt
                say(said)
            rig.command(cmd)
            rig.advance(t + TICK)
            t += TICK
    finally:
        rig.safe_stop()
