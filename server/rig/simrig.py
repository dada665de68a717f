"""SimRig: the simulated ball and beam behind the ``Rig`` interface.

The physics (:class:`sim.Plant`) runs in lockstep with the loop: ``advance(t)`` steps
it to ``t``, cutting the interval at every camera exposure and every time a delayed
command takes effect, so each frame samples the ball exactly at its capture time and
each command acts exactly from its arrival (see the timing contract in
:mod:`server.rig.base`). In position mode the controller's law is re-evaluated every
``substep`` seconds, as the motor controller's own fast loop would. Otherwise the plant
takes RK4 steps of up to ``physics_step`` (2.5 ms: a closed-loop thesis-pid run agrees
with 1 ms steps within 1e-4 mm), ``compiled`` with numba (``sim.Plant``'s
``kernel="numba"``), as the physics is most of a tick on the virtual clock (figures in
docs/model.md, "Speed"), at 0.5 s more start-up and 100 MB more memory (numba's
compiler): the wall-clock server, which needs 0.1 ms of a 5 ms tick, turns it off.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from server.rig.motor_config import MotorConfig
from server.rig_io import MotorCommand, RigReading
from sim.params import Params
from sim.plant import Plant
from sim.sensors import Actuator, CameraSensor, Encoder, SensorSettings
from sim.state import Event, State


class SimRig:
    """A deterministic (per seed) simulated rig."""

    kind = "sim"

    def __init__(
        self,
        params: Params | None = None,
        settings: SensorSettings | None = None,
        seed: int = 0,
        x0: State | Mapping[str, Any] | None = None,
        model: str = "exact",
        substep: float = 1e-3,
        physics_step: float = 2.5e-3,
        compiled: bool = True,
    ) -> None:
        self.params = params or Params.thesis()
        self.settings = settings or SensorSettings(torque_limit=self.params.torque_limit)
        #: the default moteus motor's limits, so the simulation refuses what it would
        self.limits = MotorConfig().command_limits()
        self.rng = np.random.default_rng(seed)
        self.compiled = compiled  # numba's kernel (its first use compiles it, seconds)
        self._plant_options = {
            "max_step": physics_step,
            "kernel": "numba" if compiled else "python",
        }
        self.plant = Plant(self.params, model=model, x0=x0, **self._plant_options)
        self.substep = substep
        self.camera = CameraSensor(self.settings, self.rng)
        self.encoder = Encoder(self.settings.encoder_counts)
        self.actuator = Actuator(self.settings)
        self.t = 0.0
        self.tau = 0.0
        self.events: list[Event] = []

    # -- Rig interface ----------------------------------------------------------------------
    def read(self, t: float) -> RigReading:
        plant = self.plant
        theta, theta_dot = self.encoder.read(plant.th, plant.thd)
        cam = self.camera.read(t)
        return RigReading(t=t, theta=theta, theta_dot=theta_dot, torque=self.tau, camera=cam)

    def command(self, cmd: MotorCommand) -> None:
        self.actuator.command(self.t, cmd)

    def advance(self, t: float) -> None:
        """Run the physics (and the sensors) up to time ``t``."""
        plant, cam, act = self.plant, self.camera, self.actuator
        while self.t < t - 1e-12:
            if cam.due(self.t):
                cam.capture(self.t, self._ball_xy())
            t_next = min(t, cam.next_capture, act.next_change())
            active = act.active
            if active is not None and active.position is not None and not active.stop:
                t_next = min(t_next, self.t + self.substep)
            if t_next <= self.t:  # a due item at this very instant
                t_next = min(t, self.t + self.substep)
            self.tau = act.torque(self.t, plant.th, plant.thd)
            plant.advance(self.tau, t_next - self.t)
            self.t = t_next
        if cam.due(self.t):
            cam.capture(self.t, self._ball_xy())
        self._collect_events()

    def safe_stop(self) -> None:
        self.actuator = Actuator(self.settings)
        self.actuator.active = MotorCommand(stop=True)

    def close(self) -> None:
        """Nothing to release for a simulation."""

    # -- simulation-only controls -----------------------------------------------------------
    def truth(self) -> State:
        return self.plant.state

    def normal_force(self) -> float:
        return self.plant.normal_force()

    def reset_ball(self, d: float = 0.0, theta: float | None = None) -> None:
        """Put the ball at rest at ``d`` on the face up with the beam still at ``theta``
        (default: the level nearest the beam now, so a beam a revolve turned over stays
        turned and the mode balancing it keeps its face)."""
        half = 0.5 * self.params.d1
        if not (math.isfinite(d) and -half <= d <= half):
            raise ValueError(f"d: must be within [-{half:g}, {half:g}] m, got {d!r}")
        if theta is None:
            theta = math.pi * round(self.plant.th / math.pi)
        face = "top" if math.cos(theta) >= 0 else "bottom"
        self.reset({"contact": "flat", "theta": theta, "theta_dot": 0.0, "d": d, "d_dot": 0.0,
                    "face": face})  # fmt: skip

    def reset(self, x0: State | Mapping[str, Any]) -> None:
        """Put the physics in state ``x0`` now. The clock and the sensors go on, but the
        frames exposed before (in transit for the camera's latency) are discarded: they
        show a world that is gone, and a new exercise's controller would act on them."""
        self._collect_events()
        self.plant.reset(x0, t=self.t)
        self.camera.discard()

    def remove_ball(self) -> None:
        """Take the ball off the beam, as a hand would (the beam turns on as it was)."""
        self.reset(State("lost", self.plant.th, self.plant.thd))

    def place_ball(self, d: float) -> None:
        """Put the ball at rest at ``d`` (m) on the face that is up now (as a hand
        would, as the emulated rig's :meth:`~server.rig.emulated.EmulatedRig.place_ball`)."""
        th = self.plant.th
        face = "top" if math.cos(th) >= 0 else "bottom"
        self.reset({"contact": "flat", "theta": th, "theta_dot": self.plant.thd, "d": d,
                    "d_dot": 0.0, "face": face})  # fmt: skip

    def place_on_tip(self, alpha: float = 0.0) -> None:
        """Put the ball at rest at ``alpha`` (rad) on the right end, as a hand would."""
        plant = self.plant
        self.reset(State("rounded", plant.th, plant.thd, alpha=alpha, alpha_dot=0.0))

    @property
    def model(self) -> str:
        """The equations the simulated world runs: ``exact`` or the thesis's."""
        return self.plant.dyn.model

    def set_model(self, model: str) -> None:
        """Run the world on other equations (``sim.model.MODELS``) from its state now."""
        if model != self.model:
            self._collect_events()
            state = self.plant.state
            self.plant = Plant(self.params, model=model, x0=state, **self._plant_options)
            self.plant.t = self.t

    def push(self, velocity: float) -> None:
        """A disturbance: add ``velocity`` (m/s, along the beam) to a ball on a face."""
        st = self.plant.state
        if st.contact != "flat":
            raise ValueError("push: the ball must be on a flat face")
        if not (math.isfinite(velocity) and abs(velocity) <= 1.0):
            raise ValueError(f"velocity: must be within [-1, 1] m/s, got {velocity!r}")
        self._collect_events()
        self.plant.reset(dataclasses.replace(st, d_dot=st.d_dot + velocity), t=self.t)

    def set_sensor(self, **changes: Any) -> SensorSettings:
        """Change sensor settings (``frame_period``, ``latency``, ``noise``, ...)."""
        self.settings = self.settings.replace(**changes)
        self.camera.reconfigure(self.settings)
        self.actuator.settings = self.settings
        return self.settings

    def _ball_xy(self) -> tuple[float, float] | None:
        st = self.plant.state
        return None if st.contact == "lost" else (st.x, st.y)

    def _collect_events(self) -> None:
        if self.plant.events:
            self.events.extend(self.plant.events)
            self.plant.events.clear()
