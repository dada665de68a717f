"""The supervisor: from a rig reading to a motor command, through the current mode.

Each tick it turns the camera's newest frame into the thesis's coordinates (d on the
top face, alpha on the right end) using the beam angle *at the frame's capture time*
(from a short encoder history), measures the camera's frame period from the frames'
capture times (so T_c is the camera's, not the preset's nominal one), hands an
:class:`Estimate` to the current mode's behaviour, and turns the behaviour's
:class:`Action` into a :class:`MotorCommand`: a beam-angle reference through the cascade
motor loop of section 7.1, or a torque.
It also runs the mode state machine and the ball-lost safety rule.

The ball modes run in the :class:`~server.control.face_frame.FaceFrame` of the face that
is up when they are entered (the revolve's also of the end it goes over): balance after
a revolve balances the turned beam about its level angle, pi, with the preset's
pipeline and gains, and the revolve goes over either end from either face.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import statistics
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

from server.control.balance import Hold, ThesisBalance
from server.control.behaviour import Action, Behaviour, Estimate
from server.control.calibration_move import CalibrationMove
from server.control.cascade import CascadeController, CascadeGains, position_mode_gains
from server.control.face_frame import FaceFrame, level_near
from server.control.modes import Mode, ModeMachine, Transition
from server.control.timing import CAMERA_PERIOD, LOOP_PERIOD
from server.control.transforms import end_angle, signed_distance
from server.rig_io import MotorCommand, RigReading
from sim.params import Params
from sim.state import State

#: The modes that run in the frame of the face up (the others: in the world's).
FRAMED_MODES = (Mode.BALANCE, Mode.THROW, Mode.REVOLVE)
#: A ball-controlling mode that has had no frame with the ball for this long (counted
#: from the frame's arrival, whatever the camera's latency) levels the beam.
BALL_TIMEOUT = 0.2
_HISTORY = 0.5  # s of encoder history kept for capture-time lookups
_PERIODS = 15  # frame intervals whose median is the camera's measured period


@dataclass(frozen=True)
class Tick:
    """What the supervisor decided at one tick (for telemetry)."""

    command: MotorCommand
    action: Action
    estimate: Estimate
    theta_ref: float
    mode: Mode


def cascade_gains(gains: dict[str, Any], params: Params) -> CascadeGains:
    """The cascade's gains for a preset's gain values (defaults where one is not set)."""
    base = CascadeGains.default(params)
    return replace(
        base,
        kp_angle=gains.get("angle_kp", base.kp_angle),
        kd_angle=gains.get("angle_kd", base.kd_angle),
        kp_velocity=gains.get("rate_kp", base.kp_velocity),
        kd_velocity=gains.get("rate_kd", base.kd_velocity),
    )


def position_mode_command(
    gains: CascadeGains, theta_ref: float, theta_dot_ref: float, torque_ff: float
) -> MotorCommand:
    """The cascade as the motor controller's own position loop (``position_mode``)."""
    pm = position_mode_gains(gains)
    return MotorCommand(
        torque=torque_ff, position=theta_ref, velocity=pm.velocity_scale * theta_dot_ref,
        kp=pm.kp, kd=pm.kd, max_torque=gains.torque_limit,
    )  # fmt: skip


def balance_behaviour(
    pipeline: str, gains: dict[str, Any], params: Params, period: float
) -> Behaviour:
    """The flat balance of ``pipeline`` with ``gains`` at the loop's ``period`` (s)."""
    if pipeline == "thesis":
        return ThesisBalance(gains, period)
    from server.control.lqr_balance import LqrBalance

    return LqrBalance(gains, params, period)


class Supervisor:
    """Mode machine + behaviours + cascade for one pipeline and gain set."""

    def __init__(
        self,
        pipeline: str,
        gains: dict[str, Any],
        params: Params | None = None,
        period: float = LOOP_PERIOD,
        camera_period: float = CAMERA_PERIOD,
        modes: set[Mode] | None = None,
        initial: Mode = Mode.HOLD,
        behaviours: dict[Mode, Callable[..., Behaviour]] | None = None,
    ) -> None:
        self.params = params or Params.thesis()
        self.pipeline = pipeline
        self.period = period
        self._intervals: deque[float] = deque(maxlen=_PERIODS)
        self._period_frame = (-1, math.nan)  # (seq, t_capture) of the newest frame
        self.camera_period = camera_period
        self.gains = dict(gains)
        self.d_ref = 0.0
        self.factories: dict[Mode, Callable[..., Behaviour]] = {
            Mode.HOLD: lambda **_: Hold(),
            Mode.BALANCE: lambda **_: self._balance(),
            Mode.CALIBRATE: lambda **_: CalibrationMove(),
            **(behaviours or {}),
        }
        available = set(self.factories) | {Mode.STOP}
        self.machine = ModeMachine(Mode.HOLD, (modes or set(Mode)) & available)
        self._history: deque[tuple[float, float]] = deque()
        self._last_found_capture = -math.inf
        #: when the newest frame with the ball reached the loop: the ball-not-seen rule
        #: counts from it, so a camera latency beyond BALL_TIMEOUT does not trip it
        self._last_found_arrival = -math.inf
        self._frame_seq = -1
        self._frame_coords = (math.nan, math.nan)
        self._theta_capture = 0.0  # the beam angle at the newest frame's exposure, rad
        #: the current mode's frame (the face up when it was entered; see FaceFrame)
        self.frame = FaceFrame()
        self._mode_since = 0.0
        self._revolve_done = False
        self._build()
        self.behaviour: Behaviour = Hold()
        self.events: list[dict[str, Any]] = []
        self._pending_start = True
        if initial != Mode.HOLD:
            self.request_mode(initial.value, 0.0, "initial mode of the exercise")

    # -- configuration ----------------------------------------------------------------------
    @property
    def camera_period(self) -> float:
        """The camera's nominal frame period, s: ``frame_period`` until it is measured."""
        return self._camera_period

    @camera_period.setter
    def camera_period(self, value: float) -> None:
        """A new nominal period (the simulated camera was changed): measure afresh."""
        self._camera_period = self.frame_period = value
        self._intervals.clear()

    def _build(self) -> None:
        self.cascade = CascadeController(cascade_gains(self.gains, self.params))

    def position_command(self, gains: dict[str, Any] | None = None) -> MotorCommand | None:
        """The position-mode command ``gains`` (default: the current ones, updated with
        ``gains``) make at a level reference, or None when they are not in position mode:
        the command whose gains a rig's limits must take before the gains may run."""
        merged = {**self.gains, **(gains or {})}
        if not merged.get("position_mode"):
            return None
        return position_mode_command(cascade_gains(merged, self.params), 0.0, 0.0, 0.0)

    def _balance(self) -> Behaviour:
        return balance_behaviour(self.pipeline, self.gains, self.params, self.period)

    def prepare(self, requests: Iterable[tuple[Mode, dict[str, Any]]]) -> None:
        """Build the behaviour of each ``(mode, kwargs)`` request once and drop it: the
        designs it makes are then taken from memory (:mod:`server.control.designs`) when
        the mode is requested, not made in the tick. A request that would be refused
        (a rate, the torque constant, a missing plan) is skipped: it designs nothing."""
        for mode, kwargs in requests:
            if mode in self.factories and mode in self.machine.enabled:
                with contextlib.suppress(ValueError):
                    self.factories[mode](**kwargs)

    def _build_behaviour(self, mode: Mode, frame: FaceFrame, kwargs: dict[str, Any]) -> Behaviour:
        """``mode``'s behaviour in ``frame``: ball positions (the reference, a revolve's
        ``target``) taken from the beam frame into the controller's."""
        if "target" in kwargs:
            kwargs = {**kwargs, "target": frame.reference(kwargs["target"])}
        behaviour = self.factories[mode](**kwargs)
        if hasattr(behaviour, "d_ref"):
            behaviour.d_ref = frame.reference(self.d_ref)
        return behaviour

    def set_gains(self, values: dict[str, Any], t: float) -> None:
        """Apply validated gains; the current mode restarts with them."""
        self.gains.update(values)
        self._build()
        if self.machine.mode in (Mode.BALANCE, Mode.HOLD):
            self.behaviour = self._build_behaviour(self.machine.mode, self.frame, {})
            self._pending_start = True

    def set_reference(self, d: float) -> None:
        self.d_ref = d
        if hasattr(self.behaviour, "d_ref"):
            self.behaviour.d_ref = self.frame.reference(d)

    @property
    def mode(self) -> Mode:
        return self.machine.mode

    def request_mode(self, mode: str, t: float, reason: str, **kwargs: Any) -> Transition:
        """Enter ``mode`` (raises :class:`~server.control.modes.ModeError` if illegal or
        not a user's mode)."""
        return self._enter(self.machine.check(mode), t, reason, **kwargs)

    def calibrate(self, t: float, reason: str) -> Transition:
        """Enter calibrate, the camera calibration's mode (from hold, else
        :class:`~server.control.modes.ModeError`): the beam stays level until a step."""
        return self._enter(self.machine.check(Mode.CALIBRATE, by_lab=True), t, reason)

    def turn_beam(self, angle: float, t: float, reason: str) -> None:
        """Turn the beam to ``angle``, rad, at :data:`~server.control.calibration_move.
        RAMP_RATE` in calibrate mode (entered from hold first)."""
        if self.machine.mode != Mode.CALIBRATE:
            self.calibrate(t, reason)
        assert isinstance(self.behaviour, CalibrationMove)
        self.behaviour.turn_to(angle)

    def _frame_for(self, mode: Mode, end: str) -> FaceFrame:
        """The frame ``mode`` runs in from the beam's angle now (ValueError for an ``end``
        that is not one, or a throw off the top face)."""
        if mode not in FRAMED_MODES:
            return FaceFrame()
        theta = self._history[-1][1] if self._history else 0.0
        frame = FaceFrame.at(theta, end if mode == Mode.REVOLVE else "right")
        if mode == Mode.THROW and frame.face != "top":
            raise ValueError("the throw is planned for the top face up: revolve the beam back")
        return frame

    def _enter(self, entering: Mode, t: float, reason: str, /, **kwargs: Any) -> Transition:
        # build first: a manoeuvre that cannot be planned leaves the mode unchanged
        frame = self._frame_for(entering, kwargs.pop("end", "right"))
        if entering == Mode.BALANCE_ROUND and self.machine.mode == Mode.BALANCE:
            kwargs = {**kwargs, "entered_from": "balance"}  # the carry onto the end
        if entering == Mode.STOP:
            behaviour: Behaviour = Hold()
        else:
            behaviour = self._build_behaviour(entering, frame, kwargs)
        tr = self.machine.request(entering, t, reason, by_lab=True)  # checked by the caller
        self.frame = frame
        self._mode_since = t
        self._revolve_done = False
        self.behaviour = behaviour
        self._pending_start = True
        self.cascade.reset()
        self.events.append(
            {"kind": "mode", "t": t, "mode": tr.after.value, "before": tr.before.value,
             "message": f"{tr.before.value} -> {tr.after.value}: {reason}"}
        )  # fmt: skip
        return tr

    def _settle_frame(self, theta: float) -> None:
        """The level of the face up as the mode starts: a mode entered before the first
        reading (the exercise's initial one, on a beam left turned) took 0."""
        level = level_near(theta)
        if self.machine.mode in FRAMED_MODES and level != self.frame.level:
            self.frame = replace(self.frame, level=level)
            self.set_reference(self.d_ref)

    # -- the tick ---------------------------------------------------------------------------
    def estimate(self, r: RigReading) -> Estimate:
        """The raw measurement in the thesis's coordinates, at the capture-time angle."""
        self._history.append((r.t, r.theta))
        while self._history and self._history[0][0] < r.t - _HISTORY:
            self._history.popleft()
        cam = r.camera
        if cam is None:
            return Estimate(r.t, r.theta, r.theta_dot, frame_period=self.frame_period)
        self._measure_period(cam.seq, cam.t_capture)
        if not cam.found:
            return Estimate(
                r.t, r.theta, r.theta_dot, frame_seq=cam.seq, t_capture=cam.t_capture,
                ball_age=r.t - self._last_found_capture, frame_period=self.frame_period,
            )  # fmt: skip
        self._last_found_capture = cam.t_capture
        self._last_found_arrival = cam.t_available
        if self._frame_seq != cam.seq:  # coordinates of a frame are computed once
            theta_c = self._theta_capture = self._theta_at(cam.t_capture, r.theta)
            self._frame_seq = cam.seq
            self._frame_coords = (
                signed_distance(cam.x, cam.y, theta_c),
                end_angle(cam.x, cam.y, theta_c),
            )
        d, alpha = self._frame_coords
        return Estimate(
            r.t, r.theta, r.theta_dot, x=cam.x, y=cam.y, ball_found=True,
            ball_age=r.t - cam.t_capture, d_measured=d, alpha_measured=alpha,
            frame_seq=cam.seq, t_capture=cam.t_capture, frame_period=self.frame_period,
        )  # fmt: skip

    def _measure_period(self, seq: int, t_capture: float) -> None:
        """On a new frame: the median of the last frame intervals, each over the frames
        counted between two arrivals (a dropped frame does not double it)."""
        last_seq, last_t = self._period_frame
        if seq == last_seq:
            return
        if last_seq >= 0 and seq > last_seq and t_capture > last_t:
            self._intervals.append((t_capture - last_t) / (seq - last_seq))
            self.frame_period = statistics.median(self._intervals)
        self._period_frame = (seq, t_capture)

    def _theta_at(self, t: float, default: float) -> float:
        h = self._history
        if not h or t < h[0][0]:
            return h[0][1] if h else default
        i = bisect.bisect_right(h, t, key=lambda p: p[0])
        if i >= len(h):
            return h[-1][1]
        (t0, a0), (t1, a1) = h[i - 1], h[i]
        return a0 + (a1 - a0) * (t - t0) / (t1 - t0) if t1 > t0 else a1

    def step(self, r: RigReading) -> Tick:
        est = self.estimate(r)
        mode = self.machine.mode
        if mode == Mode.STOP:
            return Tick(MotorCommand(stop=True), Action(phase="stopped"), est, math.nan, mode)
        if self._pending_start:
            self._settle_frame(est.theta)
            self.behaviour.start(self.frame.estimate(est, self._theta_capture))
            self._pending_start = False
        # before the camera's first frame (a latency of up to 0.3 s) no mode has seen the
        # ball, and each behaviour keeps the beam level without one
        unseen = r.t - max(self._last_found_arrival, self._mode_since)
        ball_modes = mode not in (Mode.HOLD, Mode.THROW, Mode.CALIBRATE)  # calibrate: ball off
        if r.camera is not None and ball_modes and unseen > BALL_TIMEOUT:
            self.request_mode("hold", r.t, f"ball not seen for more than {BALL_TIMEOUT * 1e3:g} ms")
            self.events.append(
                {"kind": "safety", "t": r.t, "message": "ball not found: beam level"}
            )
            self.behaviour.start(est)
            self._pending_start = False
        view = self.frame.estimate(est, self._theta_capture)  # the behaviour's frame
        action = self.frame.action(self.behaviour.update(view, self.period))
        if action.ball_off:  # waiting for a person to place the ball: none to see yet
            self._mode_since = r.t
        if action.note:
            self.events.append({"kind": "control", "t": r.t, "message": action.note})
        if action.failed:
            self.request_mode("hold", r.t, f"{mode.value} failed: {action.failed}")
            self.events.append({"kind": "safety", "t": r.t, "message": action.failed})
        elif action.done and mode == Mode.REVOLVE:
            if not self._revolve_done:  # it goes on balancing on the other face
                self._revolve_done = True
                message = "revolve finished: balancing on the other face"
                self.events.append({"kind": "mode", "t": r.t, "mode": mode.value,
                                    "finished": mode.value, "message": message})  # fmt: skip
        elif action.done:
            self.request_mode("balance", r.t, f"{mode.value} finished")
            self.events[-1]["finished"] = mode.value  # the manoeuvre's end (grading keys on it)
        if action.torque is not None:
            tau = action.torque + action.torque_ff
            theta_ref = math.nan if action.theta_ref is None else action.theta_ref
        elif self.gains.get("position_mode"):  # the motor controller closes the angle loop
            theta_ref = self.frame.level if action.theta_ref is None else action.theta_ref
            cmd = position_mode_command(
                self.cascade.gains, theta_ref, action.theta_dot_ref, action.torque_ff
            )
            return Tick(cmd, action, est, theta_ref, mode)
        else:
            theta_ref = self.frame.level if action.theta_ref is None else action.theta_ref
            tau = self.cascade.update(
                theta_ref, r.theta, r.theta_dot, self.period,
                theta_dot_ref=action.theta_dot_ref, torque_ff=action.torque_ff,
            )  # fmt: skip
        return Tick(MotorCommand(torque=tau), action, est, theta_ref, mode)

    def state_estimate(self) -> State | None:
        """The running behaviour's estimate of the whole hybrid state now, in the world's
        frame (the manoeuvres' model estimators, the tip's filter: the twin starts from
        it); None for a mode without one."""
        own = getattr(self.behaviour, "state_estimate", None)
        st = own() if own is not None else None
        return None if st is None else self.frame.state(st)

    def drain_events(self) -> list[dict[str, Any]]:
        out, self.events = self.events, []
        return out
