"""Commands on their way to the loop: the error that names a refused command's field, and
the heavy computing a command needs before the loop may apply it between two ticks (a
throw's plan, a preset's throws and revolve, the controller designs of a mode request or
a gains apply), done on the web side."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

from server.control import designs
from server.control.manoeuvres import PredictedThrow, manoeuvre_factories, throw_key
from server.control.modes import Mode
from server.control.revolve import final_balancer
from server.control.supervisor import Supervisor, balance_behaviour
from server.control.turn_plan import PlanNotFound
from server.control.turn_tracker import TrackerFamily
from server.plans import Progress, family_for
from server.presets import Preset
from sim.params import Params


@dataclass(frozen=True)
class LoopView:
    """What the web side knows of the loop for :func:`prepare`: the exercise's pipeline,
    its gains now (the last status's) and the loop's period, s."""

    pipeline: str
    gains: dict[str, Any]
    period: float


class CommandError(ValueError):
    """A command the lab refuses; ``field`` names what is wrong."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def throw_plans(preset: Preset, params: Params) -> dict[tuple[float, float], Any]:
    """The throws of a preset's program, planned ahead (keyed by release and target)."""
    from server.control.throw import ThrowPlanner

    planner = ThrowPlanner(params)
    keys = {throw_key(e.release, e.target) for e in preset.program if e.mode == "throw"}
    return {key: planner.plan(*key) for key in keys}


def warm_revolve(
    preset: Preset, params: Params, progress: Progress | None = None
) -> TrackerFamily | PlanNotFound | None:
    """Plan a revolve preset's turn now rather than when the revolve is requested.

    Returns the preset's :class:`~server.control.turn_tracker.TrackerFamily` (one
    tracker per ball friction the approach may fit, from :func:`server.plans.family_for`:
    shipped, cached or solved in a worker), the :class:`PlanNotFound` that says why there
    is none (the preset then runs with the revolve disabled), or None for a preset
    without the revolve. The web side pays this at preset load and sends the family with
    the preset, so the loop process builds no trackers (0.1 s) between two ticks.
    """
    if "revolve" not in preset.modes:
        return None
    try:
        return family_for(params, progress)
    except PlanNotFound as exc:
        return exc


def exercise_supervisor(
    preset: Preset,
    params: Params,
    period: float,
    revolve: TrackerFamily | PlanNotFound | None,
) -> Supervisor:
    """The supervisor that runs ``preset`` on a loop of ``period`` s: the loop's
    (:meth:`server.lab.LabCore.configure`) and the web side's design pass's."""
    return Supervisor(
        preset.pipeline,
        preset.gain_values(),
        params,
        period,
        camera_period=preset.sensor["frame_period"],
        modes={Mode(m) for m in preset.modes},
        behaviours=manoeuvre_factories(params, period, revolve),
    )


def exercise_requests(
    preset: Preset, plans: dict[tuple[float, float], Any]
) -> list[tuple[Mode, dict[str, Any]]]:
    """The mode requests ``preset`` may make whose designs are known before they come:
    each mode with its defaults, the carry onto the end, the program's throws (``plans``)
    and revolves (their target on either face: the frame mirrors it)."""
    modes = [Mode(m) for m in preset.modes if m != "throw"]  # a throw needs its plan
    requests: list[tuple[Mode, dict[str, Any]]] = [(m, {}) for m in modes]
    if {"balance", "balance_round"} <= set(preset.modes):  # the carry onto the end
        requests.append((Mode.BALANCE_ROUND, {"entered_from": "balance"}))
    for (release, target), plan in plans.items():
        requests.append((Mode.THROW, {"release": release, "target": target, "plan": plan}))
    for ev in preset.program:
        if ev.mode == "revolve" and ev.target is not None:
            requests += [(Mode.REVOLVE, {"target": s * ev.target}) for s in (1.0, -1.0)]
    return requests


def prepare(
    command: dict[str, Any],
    params: Params,
    progress: Progress | None = None,
    loop: LoopView | None = None,
) -> dict[str, Any]:
    """Do a command's heavy computing before it goes to the loop (the web side calls this
    in a worker thread): a throw is planned, a preset's program throws and revolve are
    planned (``progress`` hears how the revolve's planning goes), and the controller
    designs a request makes (:mod:`server.control.designs`) go with it as ``designs``:
    a throw's, a revolve's at its target, a gains apply's, and a preset's every mode as
    the loop's configure builds them (``loop``: the exercise's pipeline and gains now, the
    loop's period), which the loop learns instead of designing them between two ticks.

    A throw that cannot be planned raises :class:`CommandError` naming the field.
    """
    from server.control.throw import ThrowPlanner

    if command.get("type") == "mode" and command.get("mode") == "throw":
        key = throw_key(command.get("release"), command.get("target"))
        try:
            plan = ThrowPlanner(params).plan(*key)
        except ValueError as exc:
            field = str(exc).split(":", 1)[0].removesuffix("_d") or "mode"
            raise CommandError(field, str(exc)) from exc
        with designs.recording() as made:
            PredictedThrow(params, *key, plan)
        return {**command, "plan": plan, "designs": made}
    if command.get("type") == "mode" and command.get("mode") == "revolve":
        target = command.get("target")
        if not isinstance(target, float | int) or isinstance(target, bool):
            return command  # the default target's design is made at the preset's start
        with designs.recording() as made, contextlib.suppress(ValueError):
            for side in (1.0, -1.0):  # the frame of the face up mirrors it, or not
                final_balancer(params).design(side * float(target))
        return {**command, "designs": made}
    if command.get("type") == "gains" and loop is not None:
        with designs.recording() as made, contextlib.suppress(KeyError, TypeError, ValueError):
            gains = {**loop.gains, **command.get("values", {})}
            balance_behaviour(loop.pipeline, gains, params, loop.period)
        return {**command, "designs": made}
    if command.get("type") == "preset":
        preset = Preset.from_dict(command["preset"])
        revolve = warm_revolve(preset, params, progress)
        plans = throw_plans(preset, params)
        with designs.recording() as made:  # every mode it may request, as the loop will
            if loop is not None:
                supervisor = exercise_supervisor(preset, params, loop.period, revolve)
                supervisor.prepare(exercise_requests(preset, plans))
        return {**command, "plans": plans, "revolve": revolve, "designs": made}
    return command
