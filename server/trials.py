"""Closed-loop trials of one mode on the simulated rig, through the one loop.

A trial is :class:`~server.lab.LabCore` on :class:`~server.rig.simrig.SimRig`, ticked by
:func:`server.loop.run_virtual`: the supervisor's estimate, cascade and torque path, and
SimRig's camera, command latency and encoder quantization, exactly as the lab runs them.
The controller may be designed on other parameters than the simulated plant's (a model
error). Tests and benchmarks (the rounded-end delay margin, the revolve's friction fit)
read the :class:`Trial`: the telemetry columns per tick, whether the mode finished or
failed and why, and the plant's final state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.control.behaviour import Behaviour
from server.control.modes import TRANSITIONS, Mode
from server.control.round_balance import TIP_START
from server.control.turn_tracker import TrackerFamily
from server.lab import LabCore
from server.loop import run_virtual
from server.presets import Preset
from server.rig.emulated import CameraEffects, build_emulated_rig
from server.rig.simrig import SimRig
from sim import Params, State
from sim.sensors import SensorSettings
from sim.state import Event


@dataclass
class Trial:
    """What a trial recorded; ``trial["alpha"]`` is a telemetry column (SI units)."""

    samples: list[dict[str, Any]] = field(default_factory=list)
    failed: str = ""  # the first safety event's message ("" if none)
    notes: list[str] = field(default_factory=list)  # the mode's findings (control events)
    done: bool = False  # the mode said it finished
    behaviour: Behaviour | None = None  # the mode's controller (its fitted values)
    events: list[Event] = field(default_factory=list)  # the plant's physics events
    final: State | None = None  # the plant's state when the trial ended

    def __getitem__(self, column: str) -> np.ndarray:
        return np.array([s[column] for s in self.samples])


def run_trial(
    core: LabCore,
    mode: str,
    duration: float,
    stop_when_done: bool = False,
    **kwargs: Any,
) -> Trial:
    """Enter ``mode`` (``kwargs`` go to its behaviour) and run ``duration`` s of loop time,
    until the mode fails (a safety event: the supervisor leaves the mode) or, with
    ``stop_when_done``, finishes. Closes ``core``."""
    out = Trial()
    core.supervisor.request_mode(mode, core.t, "trial", **kwargs)
    out.behaviour = core.supervisor.behaviour

    def collect(sample: dict[str, Any]) -> None:
        out.samples.append(sample)
        for e in core.drain_events():
            if e["kind"] == "safety" and not out.failed:
                out.failed = e["message"]
            if e["kind"] == "control":
                out.notes.append(e["message"])
            out.done |= e["kind"] == "mode" and "finished" in e["message"]

    def ended(_: dict[str, Any]) -> bool:
        return bool(out.failed) or (stop_when_done and out.done)

    try:
        run_virtual(core, duration, collect, until=ended)
        out.events, out.final = list(core.rig.events), core.rig.truth()
    finally:
        core.close()
    return out


def sim_core(
    mode: str,
    params: Params,
    x0: dict[str, Any],
    seed: int = 0,
    plant: Params | None = None,
    sensor: dict[str, float] | None = None,
    revolve: TrackerFamily | None = None,
) -> LabCore:
    """A LabCore for a trial of ``mode``: the controller designed on ``params``, SimRig
    simulating ``plant`` (default: the same) from ``x0`` with the preset ``sensor``
    settings (default: the sensor model's defaults), starting in hold (in balance for a
    manoeuvre that starts from balancing: the throw, the revolve)."""
    sensor = sensor or {}
    start = "hold" if Mode(mode) in TRANSITIONS[Mode.HOLD] else "balance"
    preset = Preset.from_dict(
        {"name": f"{mode}-trial", "modes": ["hold", start, mode], "initial_mode": start,
         "sensor": sensor}
    )  # fmt: skip
    plant = plant or params
    settings = SensorSettings(torque_limit=plant.torque_limit, **sensor)
    rig = SimRig(plant, settings, seed=seed, x0=x0)
    return LabCore(preset, rig=rig, seed=seed, params=params, revolve=revolve)


def tip_trial(
    params: Params,
    controller: str,
    latency: float,
    seed: int,
    duration: float,
    noise: float = 0.00025,
    alpha0: float = TIP_START,
    plant: Params | None = None,
) -> Trial:
    """The ball started ``alpha0`` rad from the tip of the vertical beam, balanced for
    ``duration`` s with the default camera at ``latency`` s and ``noise`` m (the
    delay-margin trial); the controller is designed on ``params`` and runs on ``plant``
    (default: the same)."""
    x0 = {"contact": "rounded", "theta": 0.5 * math.pi, "theta_dot": 0.0, "alpha": alpha0,
          "alpha_dot": 0.0}  # fmt: skip
    sensor = {"latency": latency, "noise": noise}
    core = sim_core("balance_round", params, x0, seed, plant, sensor)
    return run_trial(core, "balance_round", duration, controller=controller)


#: How long the onto-end trial balances on the face before requesting balance_round, s.
ONTO_END_BALANCE = 2.0


def onto_end_trial(
    params: Params,
    seed: int,
    duration: float,
    controller: str = "lqr",
    sensor: dict[str, float] | None = None,
    push: tuple[float, float] | None = None,
    after_failure: float = 0.0,
    rig: str = "sim",
    watch: Callable[[LabCore], None] | None = None,
) -> Trial:
    """The ball balanced at d = 0 on the level beam (the LQR pipeline) for
    :data:`ONTO_END_BALANCE` s, then ``balance_round`` requested from ``balance`` (the carry
    onto the tip, then tip balancing with ``controller``), for ``duration`` s in all, or
    until ``after_failure`` s after the first safety event. ``sensor``: the preset's
    sensor settings (default: the sensor model's); ``push``: ``(delay s, velocity m/s)``,
    the rig's push of the simulated ball that long after the carry starts; ``rig``:
    ``"sim"`` or ``"emulated"`` (the real moteus driver, the rendered camera and its
    detector: ``sensor``'s ``noise`` is then the camera's shake, no push); ``watch``: called
    with the lab after each tick (to read the rig's truth beside the behaviour's state)."""
    x0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
    preset = Preset.from_dict(
        {"name": "onto-end-trial", "pipeline": "lqr", "initial_mode": "balance",
         "modes": ["hold", "balance", "balance_round"], "sensor": sensor or {}}
    )  # fmt: skip
    if rig == "emulated":
        shake = (sensor or {}).get("noise", CameraEffects.shake)
        the_rig = build_emulated_rig(params, seed=seed, x0=x0, effects=CameraEffects(shake=shake))
    else:
        settings = SensorSettings(torque_limit=params.torque_limit, **(sensor or {}))
        the_rig = SimRig(params, settings, seed=seed, x0=x0)
    core = LabCore(preset, rig=the_rig, seed=seed, params=params)
    out = Trial()
    push_at = [math.inf]  # when the push is due (set as the carry starts)
    failed_at = [math.inf]

    def collect(sample: dict[str, Any]) -> None:
        t = sample["t"]
        if out.behaviour is None and t >= ONTO_END_BALANCE - 1e-9:
            core.supervisor.request_mode("balance_round", t, "trial", controller=controller)
            out.behaviour = core.supervisor.behaviour
        if push and push_at[0] == math.inf and sample["phase"] == "carry":
            push_at[0] = t + push[0]
        if push and math.isfinite(push_at[0]) and t >= push_at[0] - 1e-9:
            core.rig.push(push[1])
            push_at[0] = -math.inf  # pushed once
        out.samples.append(sample)
        if watch is not None:
            watch(core)
        for e in core.drain_events():
            if e["kind"] == "safety" and not out.failed:
                out.failed, failed_at[0] = e["message"], t

    try:
        run_virtual(core, duration, collect, until=lambda s: s["t"] >= failed_at[0] + after_failure)
        out.events, out.final = list(core.rig.events), core.rig.truth()
    finally:
        core.close()
    return out
