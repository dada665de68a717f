"""LabCore: one exercise on one rig, as the loop runs it tick by tick.

It builds the supervisor from a preset (the rig comes from :mod:`server.rigs`), plays
the preset's reference program, applies validated commands between ticks, keeps the
safety rules and turns every tick into a telemetry sample (:mod:`server.telemetry`).
The server's loop process and ``flyingball run`` both drive it through
:mod:`server.loop`.
"""

from __future__ import annotations

import math
from typing import Any

from server import limits
from server.commands import (
    CommandError,
    exercise_requests,
    exercise_supervisor,
    throw_plans,
    warm_revolve,
)
from server.control import designs
from server.control.behaviour import Estimate
from server.control.face_frame import level_near
from server.control.manoeuvres import manoeuvre_factories, rate_refusal, throw_key
from server.control.modes import Mode, ModeError
from server.control.supervisor import Supervisor
from server.control.tip_entry import TIP_WINDOW, tip_angle
from server.control.transforms import ENDS
from server.control.turn_plan import PlanNotFound
from server.control.turn_tracker import TrackerFamily
from server.metrics import BALL_FELL_OFF
from server.presets import Preset, PresetError
from server.rig.ball_friction_session import BallFrictionSession
from server.rig.base import Rig
from server.rig.measure import DEFAULT_TILTS
from server.rig.simrig import SimRig
from server.rig.torque_constant import TorqueCheck, commands_torque, torque_modes
from server.rig_io import CommandRefused, MotorCommand
from server.rigs import initial_state, make_rig
from server.telemetry import make_sample
from server.twin import NO_PREDICTION, Twin
from sim.params import Params

#: Beyond this beam angle from the level of the face that is up (0 for the top face, pi
#: for the bottom one after a revolve) the rig stops in balance, rad.
ANGLE_LIMIT = 1.2
#: The open-loop drop: the ball rests this long on the held beam before the motor goes
#: off (its frames reach the estimate), and the model runs beside the rig this long, s;
#: on a real rig the camera must see the ball within DROP_PLACEMENT (m) of its place.
DROP_SETTLE = 0.3
DROP_DURATION = 0.8
DROP_PLACEMENT = 0.005


#: commands refused while the teacher calibrates the camera (stop and hold still work;
#: either leaves the calibrate mode and cancels the step)
_BLOCKED_WHILE_CALIBRATING = ("mode", "reference", "gains", "preset", "sim_reset", "sim_push")


class LabCore:
    """The loop side of the lab for one preset."""

    def __init__(
        self,
        preset: Preset,
        rig: str | Rig = "sim",
        seed: int = 0,
        rate_hz: float = 200.0,
        params: Params | None = None,
        revolve: TrackerFamily | PlanNotFound | None = None,
        torque: TorqueCheck | None = None,
    ) -> None:
        if not (50.0 <= rate_hz <= 1000.0):
            raise ValueError(f"rate_hz: must be within [50, 1000] Hz, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self.params = params or Params.thesis()
        self.seed = seed
        #: the rig config's torque-constant check: beyond its tolerance the modes that
        #: command torque through a model are refused with its reason
        self.torque_refusal = torque.refusal() if torque is not None else ""
        self._events: list[dict[str, Any]] = []
        self.t = 0.0
        self.t_next = 0.0  # loop time of the next tick, s
        self.safety = {"ok": True, "reason": ""}
        if isinstance(rig, str):
            rig = make_rig(rig, preset, self.params, seed)
        self.rig = rig
        if not isinstance(rig, SimRig):  # a camera rig: the calibration's procedure is
            import server.rig.calibration_session  # noqa: F401  imported now, not in a tick
        #: a simulated or emulated rig knows the true state (telemetry shows it)
        self._truth = rig if hasattr(rig, "truth") else None
        self._physics_seen = 0
        #: the lab's model run forward beside the rig (prediction, residual, events)
        self.twin = self._new_twin(self.params)
        #: an open-loop drop under way: loop time of its release (None: none)
        self._drop_release: float | None = None
        #: what the supervisor measured at the last tick (None: no tick yet)
        self._seen: Estimate | None = None
        #: the lab's own hands took the ball off (to present the rounded end's tip): a
        #: ball off the simulated beam is then not one that fell
        self._ball_off = False
        self.calibration: Any = None  # a CalibrationSession while the teacher calibrates
        #: the page's ball-friction measurement (a BallFrictionSession), running or the
        #: last one finished (its runs wait for the web side's fit)
        self.ball_friction: Any = None
        self._measurements = 0  # ball-friction measurements started
        #: the last tick's mode and manoeuvre phase (status and telemetry agree)
        self._phase: tuple[Mode | None, str] = (None, "")
        self.configure(preset, revolve=revolve)

    # -- configuration ----------------------------------------------------------------------
    def configure(
        self,
        preset: Preset,
        plans: dict | None = None,
        revolve: TrackerFamily | PlanNotFound | None = None,
    ) -> None:
        """(Re)build the supervisor for ``preset`` and restart its program.

        ``plans`` (the throws) and ``revolve`` (the revolve's trackers, or why there are
        none) come from the web side's :func:`prepare`; without them they are computed
        here. A revolve with no plan is disabled: requesting it says why.

        On the simulated rig the preset's sensor settings apply and the ball is put
        back where the exercise starts it (so activating an exercise starts it afresh).
        Gains the rig's motor could not run are refused (:class:`CommandError` naming the
        field) before anything changes. A manoeuvre planned for another loop rate is
        disabled: the event log says so, naming ``rate_hz``, and requesting it is refused
        with that reason.
        """
        if revolve is None:
            revolve = warm_revolve(preset, self.params)
        supervisor = exercise_supervisor(preset, self.params, self.period, revolve)
        self._check_rig_takes(supervisor)  # refused before anything changes
        if hasattr(self, "preset") and isinstance(self.rig, SimRig):
            self.rig.set_sensor(**preset.sensor)
            self.rig.set_model(preset.model)
            self.rig.reset(initial_state(preset))
            self.twin.forget()
            self.safety = {"ok": True, "reason": ""}
        elif isinstance(self.rig, SimRig):
            self.rig.set_model(preset.model)
        elif preset.model != "exact":
            self._events.append({
                "kind": "preset", "t": self.t,
                "message": f"model: {preset.model!r} applies to the simulated rig only; the "
                f"{self.rig.kind} rig is the real world (its physics are its own)",
            })  # fmt: skip
        if not preset.twin:  # a twin switched on again starts afresh
            self.twin.forget()
        self.preset = preset
        self.plans = throw_plans(preset, self.params) if plans is None else plans
        self.revolve = revolve
        if isinstance(revolve, PlanNotFound):
            self._events.append(
                {"kind": "error", "t": self.t, "message": f"{revolve}: the revolve is disabled"}
            )
        self.program = list(preset.program)
        self._program_start = self.t
        self.supervisor = supervisor
        self._check_rate(preset)
        self._guard_torque(preset)
        supervisor.prepare(exercise_requests(preset, self.plans))  # designed now, not in a tick
        supervisor.set_reference(preset.d_initial)
        if preset.initial_mode != "hold":
            try:
                supervisor.request_mode(preset.initial_mode, self.t, "exercise start")
            except ValueError as exc:  # refused for the torque constant: start in hold
                if str(exc) != self.torque_refusal:
                    raise

    def _check_rig_takes(self, supervisor: Supervisor, gains: dict[str, Any] | None = None) -> None:
        """Refuse gains whose position-mode command this rig's motor would refuse (the
        rig's :class:`~server.rig_io.CommandLimits`), naming the field, before they run."""
        probe = supervisor.position_command(gains)
        if probe is None:
            return
        try:
            self.rig.limits.check(probe)
        except CommandRefused as exc:
            how = {"kp": "angle_kp x rate_kp", "kd": "rate_kp x (1 + angle_kd)"}.get(exc.field)
            made = f" (position mode's {exc.field} = {how})" if how else ""
            raise CommandError(
                "gains.position_mode",
                f"this rig's motor cannot run these gains in position mode: {exc.field} "
                f"{exc.message}{made}; lower the gains or turn position mode off",
            ) from exc

    # -- the tick ---------------------------------------------------------------------------
    def tick(self, t: float) -> dict[str, Any]:
        self.t, self.t_next = t, t + self.period
        self._play_program(t)
        if self._drop_release is not None and t >= self._drop_release - 1e-9:
            self._release_drop(t)
        r = self.rig.read(t)
        if self.calibration is not None and self.calibration.observe(r, self.supervisor):
            self._end_calibration()
        sup = self.supervisor
        tk = sup.step(r)
        self._seen = tk.estimate
        cmd = tk.command
        if self._measuring():
            if sup.mode == Mode.CALIBRATE:  # the procedure commands, not the supervisor
                cmd = self.ball_friction.step(r)
                if not self.ball_friction.running:
                    self._end_ball_friction("ball-friction measurement: all releases recorded")
            else:
                self._end_ball_friction(f"ball-friction measurement cancelled ({sup.mode.value})")
        if not r.motor_ok and self.safety["ok"]:
            self._trip(f"motor: {r.fault or 'not responding'}")
            cmd = MotorCommand(stop=True)
        elif tk.mode == Mode.BALANCE and abs(r.theta - sup.frame.level) > ANGLE_LIMIT:
            tilt = math.degrees(r.theta - sup.frame.level)
            self._trip(f"beam angle {tilt:.0f} deg beyond the limit")
            cmd = MotorCommand(stop=True)
        try:  # the Rig contract: the same check before every rig commands
            self.rig.limits.check(cmd)
        except CommandRefused as exc:
            self._trip(f"the motor would refuse the command: {exc}")
            cmd = MotorCommand(stop=True)
        self.rig.command(cmd)
        self._phase = (sup.mode, tk.action.phase)
        truth = None
        if self._truth is not None:
            world = self._truth.truth()
            truth = {"contact": world.contact, "ball_x": world.x, "ball_y": world.y, "d": world.d,
                     "alpha": world.alpha, "normal_force": self.rig.normal_force()}  # fmt: skip
            self._ball_off = self._ball_off and world.contact == "lost"  # until it is back
            fell = world.contact == "lost" and not self._ball_off
            taken = self.calibration is not None or self._measuring()  # the ball taken off
            if fell and self.safety["ok"] and not taken:
                self._trip(BALL_FELL_OFF)
        d_ref = tk.action.d_ref if not math.isnan(tk.action.d_ref) else sup.d_ref
        sample = make_sample(t, tk.mode.value, r, tk.estimate, tk.action, tk.theta_ref, d_ref,
                             cmd, truth)  # fmt: skip
        if self.preset.twin:
            sample.update(self.twin.update(sample, cmd, tk.estimate, sup.state_estimate))
        else:  # switched off: no model run in the loop (its cost: benchmarks/twin_cost.py)
            sample.update(NO_PREDICTION)
        self.rig.advance(t + self.period)
        return sample

    def _play_program(self, t: float) -> None:
        while self.program and self.program[0].t <= t - self._program_start + 1e-9:
            ev = self.program.pop(0)
            try:
                if ev.d is not None:
                    self.supervisor.set_reference(ev.d)
                if ev.mode is not None and ev.mode != self.supervisor.mode.value:
                    kwargs = {k: getattr(ev, k) for k in ("release", "target")}
                    kwargs = {k: v for k, v in kwargs.items() if v is not None}
                    if ev.mode == "throw":
                        key = throw_key(kwargs.get("release"), kwargs.get("target"))
                        kwargs["plan"] = self.plans.get(key)
                    self.supervisor.request_mode(ev.mode, t, "reference program", **kwargs)
            except ValueError as exc:  # an illegal mode, or a manoeuvre with no plan
                self._events.append({"kind": "error", "t": t, "message": f"program: {exc}"})

    def _trip(self, reason: str) -> None:
        self.safety = {"ok": False, "reason": reason}
        if self.supervisor.mode != Mode.STOP:
            self.supervisor.request_mode("stop", self.t, reason)
        self._events.append({"kind": "safety", "t": self.t, "message": reason})

    def safe_stop(self, reason: str = "stop requested") -> None:
        """Beam to its safe state now (motor off), whatever the mode."""
        self.rig.safe_stop()
        self._trip(reason)

    def close(self) -> None:
        self.rig.safe_stop()
        self.rig.close()

    # -- commands ---------------------------------------------------------------------------
    def apply(self, command: dict[str, Any]) -> dict[str, Any]:
        """Apply one command between ticks; raises :class:`CommandError` if refused. The
        controller designs :func:`~server.commands.prepare` made for it are learnt first
        (the behaviours it builds take them from memory)."""
        designs.learn(command.get("designs") or {})
        kind = command.get("type")
        busy = (
            "the camera calibration is in progress: finish it"
            if self.calibration is not None
            else "the ball-friction measurement is in progress: cancel it (or wait)"
            if self._measuring()
            else ""
        )
        if (
            busy
            and kind in _BLOCKED_WHILE_CALIBRATING
            and not (kind == "mode" and command.get("mode") in ("hold", "stop"))
        ):
            raise CommandError(
                "mode" if kind == "mode" else "type", f"{busy} on the calibration page first"
            )
        if (
            kind in ("reference", "mode", "gains", "drop")
            and self.program
            and not command.get("program")
        ):
            self.program = []  # a person took over: the exercise's program stops here
            self._events.append(
                {"kind": "program", "t": self.t, "message": f"program stopped by a {kind} command"}
            )
        try:
            handler = getattr(self, f"_cmd_{kind}", None) if isinstance(kind, str) else None
            if handler is None:
                kinds = sorted(n[5:] for n in dir(self) if n.startswith("_cmd_"))
                raise CommandError("type", f"unknown command {kind!r}; valid: {', '.join(kinds)}")
            result = handler(command)
        except (PresetError, ModeError) as exc:
            field = getattr(exc, "field", "mode")
            raise CommandError(field, getattr(exc, "message", str(exc))) from exc
        except ValueError as exc:
            if isinstance(exc, CommandError):
                raise
            raise CommandError(kind or "command", str(exc)) from exc
        return {"ok": True, **(result or {})}

    def _cmd_gains(self, c: dict[str, Any]) -> dict[str, Any]:
        values = self.preset.check_gains(c.get("values"), teacher=bool(c.get("teacher")))
        self._check_rig_takes(self.supervisor, values)
        self.supervisor.set_gains(values, self.t)
        return {"gains": self.supervisor.gains}

    def _cmd_reference(self, c: dict[str, Any]) -> dict[str, Any]:
        d = self.preset.check_reference(c.get("d"))
        self.supervisor.set_reference(d)
        return {"d": d}

    def _cmd_mode(self, c: dict[str, Any]) -> dict[str, Any]:
        mode = self.preset.check_mode(c.get("mode"))
        kwargs = {}
        for key in ("release", "target"):
            if c.get(key) is not None:
                kwargs[key] = self.preset.check_reference(c[key])
        if c.get("end") is not None:
            if c["end"] not in ENDS:
                raise CommandError("end", f"must be one of {', '.join(ENDS)}, got {c['end']!r}")
            kwargs["end"] = c["end"]
        if mode == "stop":
            return self._cmd_stop({"reason": c.get("reason", "stop requested")})
        if mode == "throw" and c.get("plan") is not None:
            kwargs["plan"] = c["plan"]  # planned on the web side by prepare()
        if self.supervisor.mode == Mode.STOP and mode != "hold":
            raise CommandError("mode", "the rig is stopped: go to 'hold' first to re-arm it")
        if mode == "balance":
            self._check_tilt()
        if mode == "balance_round" and self.supervisor.mode == Mode.HOLD:
            self._clear_for_tip()
        if mode == "balance_round" and self.supervisor.mode == Mode.BALANCE:
            self._check_carry()
        if mode == "hold" and self._ball_off and isinstance(self.rig, SimRig):
            self._put_back("the ball was off the beam for the rounded end")
        if mode == "hold" and self.supervisor.mode == Mode.STOP:
            self.safety = {"ok": True, "reason": ""}
            if hasattr(self.rig, "clear_fault"):  # a latched motor fault is re-armed here
                self.rig.clear_fault()
            if isinstance(self.rig, SimRig) and self.rig.truth().contact == "lost":
                # the motor was off and the ball rolled away: hold would stop again at once
                self._put_back("the ball was off the beam")
                if self.preset.initial_mode == "balance_round":  # on the tip, beam upright:
                    mode = "balance_round"  # levelling it in hold would drop the ball
        reason = c.get("reason", "user request")
        if mode == "revolve":  # every page's event line names the end chosen
            reason += f" over the {kwargs.setdefault('end', ENDS[0])} end"
        self.supervisor.request_mode(mode, self.t, reason, **kwargs)
        return {"mode": mode}

    def _new_twin(self, params: Params) -> Twin:
        """The model beside this rig, on the simulated rig's kernel (a compiled one is
        ready: the twin then costs half as much)."""
        return Twin(params, self.period, compiled=getattr(self.rig, "compiled", False))

    def _put_back(self, why: str) -> None:
        """The simulator puts the ball (and the beam) back where the exercise starts."""
        self._sim().reset(initial_state(self.preset))
        self.twin.forget()
        self._events.append({"kind": "sim", "t": self.t, "message": f"{why}: the simulator "
                             "put it back where the exercise starts"})  # fmt: skip

    def _check_tilt(self) -> None:
        """Balance is refused with the beam beyond :data:`ANGLE_LIMIT` from the level of
        the face nearest up (a revolve half way through its turn, say): it would stop the
        rig in its first tick."""
        theta = self._seen.theta if self._seen is not None else 0.0
        tilt = theta - level_near(theta)
        if abs(tilt) > ANGLE_LIMIT:
            raise CommandError(
                "mode", f"balance works with the beam within {math.degrees(ANGLE_LIMIT):.0f} "
                f"deg of level and it is {math.degrees(tilt):+.0f} deg: wait for the turn to "
                "end, or press hold to level the beam first",
            )  # fmt: skip

    def _clear_for_tip(self) -> None:
        """Before ``balance_round`` turns the level beam upright to present the tip: the
        ball must be off the beam (it would roll off the end). The simulated and emulated
        rigs take it off themselves; on a real rig a person must (refused until then)."""
        seen = self._seen
        if (
            seen is None
            or not seen.ball_found
            or abs(seen.theta - tip_angle(seen.theta)) < TIP_WINDOW
        ):
            return  # no ball on the level beam (or the beam presents the tip already)
        if not hasattr(self.rig, "remove_ball"):
            raise CommandError(
                "mode", "take the ball off the beam first: balance_round turns the beam upright "
                f"to present the right end's tip (the camera sees the ball at "
                f"{1e3 * seen.d_measured:.0f} mm)",
            )  # fmt: skip
        self.rig.remove_ball()
        self._ball_off = True
        self.twin.forget()
        self._events.append({"kind": "sim", "t": self.t, "message": f"the {self.rig.kind} rig "
                             "took the ball off the beam: the beam turns upright to present the "
                             "right end's tip (then place the ball on the tip)"})  # fmt: skip

    def _check_carry(self) -> None:
        """The carry from balance onto the tip (:mod:`server.control.onto_end`) is measured
        on the simulated and emulated rigs only: refused on the real one until it is measured
        there, saying what to do instead."""
        if self.rig.kind in ("sim", "emulated"):
            return
        raise CommandError(
            "mode", "the carry from balance onto the end is not yet measured on the real rig "
            "(it runs on the simulated and emulated rigs); instead press hold, take the ball "
            "off and press balance_round: the beam presents the tip for the ball to be placed",
        )  # fmt: skip

    def _cmd_place_tip(self, c: dict[str, Any]) -> dict[str, Any]:
        """The simulated or emulated rig's hand puts the ball on the presented tip at
        ``alpha`` (rad); balance_round starts when the camera sees it there."""
        alpha = c.get("alpha", 0.0)
        if (refusal := limits.TIP_PLACE.refusal(alpha)) is not None:
            raise CommandError("alpha", refusal)
        if not hasattr(self.rig, "place_on_tip"):
            raise CommandError(
                "type", f"on the {self.rig.kind} rig a person puts the ball on the tip by hand: "
                "balancing starts when the camera sees it there",
            )  # fmt: skip
        if self._phase != (Mode.BALANCE_ROUND, "wait_ball"):
            mode, phase = self._phase
            now = f"{mode.value if mode else 'none'}{f' ({phase})' if phase else ''}"
            raise CommandError(
                "mode", "the ball goes on the tip when the beam presents it: press "
                f"balance_round from hold and wait for the beam to stand upright (now: {now})",
            )  # fmt: skip
        self.rig.place_on_tip(float(alpha))
        return {"alpha": float(alpha)}

    def _cmd_drop(self, c: dict[str, Any]) -> dict[str, Any]:
        """Thesis Fig. 5.6 on this rig: the ball at rest at ``d`` on the beam held level,
        then the motor off; the twin runs the model from the same measured start for
        :data:`DROP_DURATION` (the telemetry's ``theta_twin``/``d_twin`` beside the
        measurement) and reports the residual."""
        if not self.preset.twin:
            raise CommandError(
                "twin", "the drop runs the model beside the rig, and this exercise turns it "
                "off (twin = false in its preset)",
            )  # fmt: skip
        d = c.get("d", 0.03)
        if (refusal := limits.DROP.refusal(d)) is not None:
            raise CommandError("d", refusal)
        if self.supervisor.mode != Mode.HOLD:
            raise CommandError(
                "mode", "the drop starts from hold (the beam held level): press hold first "
                f"(the mode is {self.supervisor.mode.value})",
            )  # fmt: skip
        if self._drop_release is not None:
            raise CommandError("type", "a drop is under way")
        d = float(d)
        if isinstance(self.rig, SimRig):  # on the face up, the beam where hold holds it
            self.rig.reset_ball(d)
            self.twin.forget()
        elif hasattr(self.rig, "place_ball"):  # the emulated rig puts the ball itself
            self.rig.place_ball(d)
            self.twin.forget()
        else:  # a person put the ball there: the camera must agree
            seen = self._seen.d_measured if self._seen else math.nan  # the last tick's frame
            if not math.isfinite(seen) or abs(seen - d) > DROP_PLACEMENT:
                where = "does not see the ball" if not math.isfinite(seen) else (
                    f"sees it at {1e3 * seen:.0f} mm")  # fmt: skip
                raise CommandError(
                    "d", f"put the ball at rest at {1e3 * d:.0f} mm on the level beam (within "
                    f"{1e3 * DROP_PLACEMENT:.0f} mm): the camera {where}",
                )  # fmt: skip
        self._drop_release = self.t + DROP_SETTLE
        self._events.append({
            "kind": "drop", "t": self.t,
            "message": f"drop (Fig. 5.6): the ball at {1e3 * d:.0f} mm; the motor goes off in "
            f"{DROP_SETTLE:g} s and the model runs beside the rig for {DROP_DURATION:g} s",
        })  # fmt: skip
        return {"release": self._drop_release, "duration": DROP_SETTLE + DROP_DURATION}

    def _release_drop(self, t: float) -> None:
        """The drop's moment: motor off (not a trip: nothing went wrong), the twin follows."""
        self._drop_release = None
        if self.supervisor.mode != Mode.HOLD:  # someone pressed something meanwhile
            self._events.append({"kind": "drop", "t": t,
                                 "message": "drop: cancelled (the mode changed)"})  # fmt: skip
            return
        self.supervisor.request_mode("stop", t, "open-loop drop (Fig. 5.6): the motor off")
        self.twin.follow(DROP_DURATION)

    def _cmd_stop(self, c: dict[str, Any]) -> dict[str, Any]:
        reason = str(c.get("reason") or "stop requested")[:200]
        if self.supervisor.mode != Mode.STOP:
            self.supervisor.request_mode("stop", self.t, reason)
        return {"mode": "stop"}

    def _sim(self) -> SimRig:
        if not isinstance(self.rig, SimRig):
            raise CommandError("type", "only the simulated rig accepts this command")
        return self.rig

    def _cmd_sim_reset(self, c: dict[str, Any]) -> dict[str, Any]:
        d = c.get("d")
        if d is None or self.preset.initial_mode == "balance_round":
            # back to where the exercise starts (on the tip, the beam upright: no d there)
            self._sim().reset(initial_state(self.preset))
        elif (refusal := limits.BALL.refusal(d)) is not None:
            raise CommandError("d", refusal)
        else:
            self._sim().reset_ball(float(d))
        self.twin.forget()
        self.safety = {"ok": True, "reason": ""}
        if self.supervisor.mode == Mode.STOP:
            self.supervisor.request_mode("hold", self.t, "ball reset")
        if self.preset.initial_mode == "balance_round":  # hold would level the beam: drop it
            if self.supervisor.mode != Mode.BALANCE_ROUND:
                self.supervisor.request_mode("balance_round", self.t, "ball reset on the tip")
            return {"d": None, "mode": "balance_round"}
        return {"d": d}

    def _cmd_sim_push(self, c: dict[str, Any]) -> dict[str, Any]:
        v = c.get("velocity")
        if (refusal := limits.PUSH.refusal(v)) is not None:
            raise CommandError("velocity", refusal)
        try:
            self._sim().push(float(v))
        except ValueError as exc:
            raise CommandError("velocity", str(exc)) from exc
        return {"velocity": float(v)}

    def _cmd_sensor(self, c: dict[str, Any]) -> dict[str, Any]:
        changes = {}
        for key, value in c.items():
            if key in ("type", "id"):
                continue
            if key not in limits.SENSOR:
                raise CommandError(
                    key, f"unknown sensor setting; valid: {', '.join(limits.SENSOR)}"
                )
            if (refusal := limits.SENSOR[key].refusal(value)) is not None:
                raise CommandError(key, refusal)
            changes[key] = float(value)
        settings = self._sim().set_sensor(**changes)
        if "frame_period" in changes:
            self.supervisor.camera_period = changes["frame_period"]
        return {k: getattr(settings, k) for k in limits.SENSOR}

    def _cmd_calibration(self, c: dict[str, Any]) -> dict[str, Any]:
        """The calibration page's commands (see :mod:`server.rig.calibration_session`)."""
        from server.rig.calibration_session import CalibrationError, CalibrationSession

        action = c.get("action")
        try:
            if action == "start":
                if self._measuring():
                    raise CommandError(
                        "action", "the ball-friction measurement is in progress: cancel it first"
                    )
                if self.calibration is None:
                    CalibrationSession.check(self.rig)
                    mode = self.supervisor.mode
                    if mode not in (Mode.HOLD, Mode.STOP):
                        raise CommandError(
                            "mode", f"calibration starts in hold or stop (the lab is in "
                            f"{mode.value}): put the lab in hold first",
                        )  # fmt: skip
                    self.calibration = CalibrationSession(self.rig)
                    self.program = []  # the exercise's program must not move the beam
                    if mode == Mode.HOLD:  # stopped, the motor stays off until hold
                        self.supervisor.calibrate(self.t, "camera calibration started")
                    self._events.append(
                        {
                            "kind": "calibration",
                            "t": self.t,
                            "message": "camera calibration started",
                        }
                    )
                return self.calibration.status()
            if self.calibration is None:
                if action == "status":
                    return {"active": False}
                raise CommandError("action", "no calibration in progress: start one first")
            if action == "finish":
                if self.supervisor.mode in (Mode.HOLD, Mode.CALIBRATE):
                    self.calibration.finish(self.supervisor, self.t)  # ends once level
                elif hasattr(self.rig, "place_ball"):
                    raise CommandError(
                        "mode", "finish in hold: the beam goes level and the ball is put back"
                    )
                else:
                    self._end_calibration()
                return {"active": self.calibration is not None, "finishing": True}
            return self.calibration.apply(c, self.supervisor, self.t)
        except CalibrationError as exc:
            raise CommandError(exc.field, exc.message) from None

    def _measuring(self) -> bool:
        return self.ball_friction is not None and self.ball_friction.running

    def _cmd_ball_friction(self, c: dict[str, Any]) -> dict[str, Any]:
        """The calibration page's b2 measurement (see :mod:`server.rig.ball_friction_session`):
        ``action`` start (``tilts``, rad), status, runs (the finished one's), cancel (a
        running one; a finished one is forgotten)."""
        action = c.get("action")
        session = self.ball_friction
        if action == "start":
            if self._measuring():
                raise CommandError("action", "a ball-friction measurement is in progress")
            if self.calibration is not None:
                raise CommandError(
                    "action", "the camera calibration is in progress: finish it first"
                )
            mode = self.supervisor.mode
            if mode != Mode.HOLD:
                raise CommandError(
                    "mode", f"the measurement starts in hold (the lab is in {mode.value}): put "
                    "the lab in hold first",
                )  # fmt: skip
            tilts = c.get("tilts") or DEFAULT_TILTS
            if not isinstance(tilts, list | tuple) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in tilts
            ):
                raise CommandError("tilts", f"must be a list of numbers, rad, got {tilts!r}")
            try:
                session = BallFrictionSession(self.rig, self.params, tilts, self._measurements + 1)
            except ValueError as exc:
                raise CommandError("tilts", str(exc).removeprefix("tilts: ")) from None
            self._measurements += 1
            self.ball_friction = session
            self.program = []  # the exercise's program must not move the beam
            self.supervisor.calibrate(self.t, "ball-friction measurement started")
            tilts = ", ".join(f"{t:+g}" for t in session.procedure.tilts)
            self._events.append({"kind": "calibration", "t": self.t,
                                 "message": f"ball-friction measurement started: tilts {tilts} "
                                 "rad"})  # fmt: skip
            return session.status()
        if action == "status":
            return session.status() if session is not None else {"active": False}
        if action == "use":
            return self._use_b2(c)
        if session is None:
            raise CommandError("action", "no ball-friction measurement: start one first")
        if action == "runs":
            if not session.procedure.done:
                raise CommandError("action", "the measurement has not recorded all its releases")
            return {"number": session.number, "tilts": list(session.procedure.tilts),
                    "runs": session.runs()}  # fmt: skip
        if action == "cancel":
            if session.running:
                self._end_ball_friction("ball-friction measurement cancelled on the page")
            else:
                self.ball_friction = None
                return {"active": False}
            return session.status()
        raise CommandError(
            "action", f"unknown action {action!r}; valid: start, status, runs, cancel, use"
        )

    def _use_b2(self, c: dict[str, Any]) -> dict[str, Any]:
        """A saved ``b2`` (N m s/rad) in the running lab: the model, the twin and, through
        :meth:`configure`, the estimators, behaviours and plans (``plans``, ``revolve``:
        planned for it on the web side; ``preset``: the exercise they were planned for).

        Only in hold or stop, outside a camera calibration: a model swapped under a
        balancing or turning beam would jump its estimate and its plan mid-manoeuvre. The
        lab stays in its mode (a stop stays a stop) and the program does not restart."""
        mode = self.supervisor.mode
        if mode not in (Mode.HOLD, Mode.STOP):
            raise CommandError(
                "mode", f"a new b2 goes into use in hold or stop (the lab is in {mode.value}): "
                "press hold first, then save again",
            )  # fmt: skip
        if self.calibration is not None:
            raise CommandError("action", "the camera calibration is in progress: finish it first")
        if c.get("preset", self.preset.name) != self.preset.name:
            raise CommandError("action", "the exercise changed while b2 was planned: save again")
        try:
            params = self.params.replace(b2=c.get("b2"))
        except ValueError as exc:
            raise CommandError("b2", str(exc).removeprefix("Params.b2: ")) from None
        old, pending, start = (self.params, self.twin), bool(self.program), self._program_start
        self._events += self.supervisor.drain_events()  # the old supervisor's last news
        self.params, self.twin = params, self._new_twin(params)
        try:
            self.configure(self.preset, c.get("plans"), c.get("revolve"))
        except BaseException:
            self.params, self.twin = old
            raise
        self.supervisor.drain_events()  # the new supervisor's exercise start never ran
        self.program, self._program_start = [], start  # the run (and the plots' time) go on
        why = f"ball friction b2 = {params.b2:.4e} N m s/rad in use"
        if mode == Mode.STOP:
            self.supervisor.request_mode("stop", self.t, why)
        elif self.supervisor.mode != Mode.HOLD:
            self.supervisor.request_mode("hold", self.t, why)
        self.supervisor.drain_events()
        if pending:  # as a person's command: the exercise's program stops here
            self._events.append({"kind": "program", "t": self.t,
                                 "message": "program stopped by a new b2"})  # fmt: skip
        self._events.append({"kind": "calibration", "t": self.t, "message": why})
        return {"b2": params.b2, "mode": mode.value}

    def _end_ball_friction(self, why: str) -> None:
        """The measurement's end, done or not. From calibrate, hold levels the beam; in
        hold the simulated or emulated rig's ball goes back where the exercise starts it
        (taken off, it would count as fallen); after a stop nothing moves (hold re-arms as
        after any stop)."""
        self.ball_friction.cancel(why)
        if self.supervisor.mode == Mode.CALIBRATE:
            self.supervisor.request_mode("hold", self.t, why)
        if self.supervisor.mode == Mode.HOLD:
            if isinstance(self.rig, SimRig):
                self.rig.reset(initial_state(self.preset))
            elif hasattr(self.rig, "place_ball"):
                self.rig.place_ball(self.preset.ball_initial)
        self._events.append({"kind": "calibration", "t": self.t, "message": why})

    def _end_calibration(self) -> None:
        session, self.calibration = self.calibration, None
        if self.supervisor.mode == Mode.CALIBRATE:
            self.supervisor.request_mode("hold", self.t, "camera calibration finished")
        if hasattr(self.rig, "place_ball") and session.settled():  # emulated: ball back on
            self.rig.place_ball(self.preset.ball_initial)
        self._events.append(
            {"kind": "calibration", "t": self.t, "message": "camera calibration finished"}
        )

    def _cmd_preset(self, c: dict[str, Any]) -> dict[str, Any]:
        preset = c.get("preset")
        if not isinstance(preset, Preset):
            preset = Preset.from_dict(preset or {})
        if c.get("restart", True) or (preset.name, preset.pipeline) != (
            self.preset.name,
            self.preset.pipeline,
        ):
            self.configure(preset, c.get("plans"), c.get("revolve"))
            return {"preset": preset.name, "restarted": True}
        self._update(preset, c.get("plans"), c.get("revolve"))
        return {"preset": preset.name, "restarted": False}

    def _update(
        self, preset: Preset, plans: dict | None, revolve: TrackerFamily | PlanNotFound | None
    ) -> None:
        """The teacher's edit of the running exercise, without restarting it: changed gain
        values, the ranges, locks, modes and sensor apply; ball, mode and program run on."""
        old, sup = self.preset, self.supervisor
        changed = {k: g.value for k, g in preset.gains.items() if g.value != old.gains[k].value}
        self._check_rig_takes(sup, changed)
        self.preset = preset
        if changed:
            sup.set_gains(changed, self.t)
        sup.machine.enabled = {Mode(m) for m in preset.modes} & set(sup.factories)
        sup.set_reference(min(max(sup.d_ref, preset.d_min), preset.d_max))
        if isinstance(self.rig, SimRig) and preset.sensor != old.sensor:
            self.rig.set_sensor(**preset.sensor)
            sup.camera_period = preset.sensor["frame_period"]
        if isinstance(self.rig, SimRig):
            self.rig.set_model(preset.model)
        self.plans = throw_plans(preset, self.params) if plans is None else plans
        if revolve is not None:  # the revolve's trackers (or why there are none) as sent
            self.revolve = revolve
            factories = manoeuvre_factories(self.params, self.period, revolve)
            sup.factories[Mode.REVOLVE] = factories[Mode.REVOLVE]
        if set(preset.modes) != set(old.modes):
            self._check_rate(preset)
        if revolve is not None or set(preset.modes) != set(old.modes):
            self._guard_torque(preset, log=set(preset.modes) != set(old.modes))

    def _guard_torque(self, preset: Preset, log: bool = True) -> None:
        """Refuse the modes that command torque through a model when the rig's torque
        constant is off (:attr:`torque_refusal`): requesting one raises its reason, and
        the event log names them, as :meth:`_check_rate` does for the loop's rate."""
        refusal = self.torque_refusal
        refused = torque_modes(preset.pipeline, preset.modes)
        if not refusal or not refused:
            return
        sup = self.supervisor
        for mode, make in list(sup.factories.items()):
            if not isinstance(make, _TorqueGuard):
                sup.factories[mode] = _TorqueGuard(make, mode.value, preset.pipeline, refusal)
        if log:
            names = ", ".join(refused)
            self._events.append(
                {"kind": "error", "t": self.t, "message": f"{refusal}: {names} disabled"}
            )

    def _check_rate(self, preset: Preset) -> None:
        refusal = rate_refusal(preset.modes, self.period)
        if refusal:
            self._events.append({"kind": "error", "t": self.t, "message": f"{refusal}: disabled"})

    # -- views ------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        sup = self.supervisor
        mode, phase = self._phase  # a mode entered since the last tick has no phase yet
        return {
            "t": self.t, "mode": sup.mode.value, "phase": phase if mode == sup.mode else "",
            "gains": dict(sup.gains),
            "reference": {"d": sup.d_ref}, "preset": self.preset.name, "safety": dict(self.safety),
            "rig": self.rig.kind, "allowed_modes": sup.machine.allowed(),
            "model": self.rig.model if isinstance(self.rig, SimRig) else "",
            "calibrating": self.calibration is not None,
            "measuring": self._measuring(),  # the page's ball-friction measurement
            "b2": self.params.b2,  # the ball friction the model uses, N m s/rad
            "run_start": self._program_start,  # loop time the exercise (re)started, s
        }  # fmt: skip

    def drain_events(self) -> list[dict[str, Any]]:
        out = self.supervisor.drain_events() + self._events + self.twin.drain_events()
        self._events = []
        if self._truth is not None:
            new = self.rig.events[self._physics_seen :]
            self._physics_seen = len(self.rig.events)
            out += [
                {"kind": "physics", "t": e.t, "message": f"{e.kind}: {e.before} -> {e.after}"}
                for e in new
            ]
        return sorted(out, key=lambda e: e["t"])


class _TorqueGuard:
    """A mode's factory that raises ``ValueError(refusal)`` when the request would
    command torque through a model (:func:`commands_torque`)."""

    def __init__(self, make: Any, mode: str, pipeline: str, refusal: str) -> None:
        self.make, self.mode, self.pipeline, self.refusal = make, mode, pipeline, refusal

    def __call__(self, **request: Any) -> Any:
        if commands_torque(self.mode, self.pipeline, request):
            raise ValueError(self.refusal)
        return self.make(**request)
