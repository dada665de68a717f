"""The rigs an exercise runs on: which there are, where a simulated exercise starts, how
each is built from a preset, and the model parameters each rig's controllers use."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from server.presets import Preset
from server.rig.base import Rig
from server.rig.simrig import SimRig
from sim.params import Params
from sim.sensors import SensorSettings

RIGS = ("sim", "emulated")


def initial_state(preset: Preset) -> dict[str, Any]:
    """Where a simulated exercise starts: the ball at rest at ``reference.ball`` on the
    top face, or on the tip of the right end (beam vertical) for rounded-end balancing."""
    if preset.initial_mode == "balance_round":
        return {"contact": "rounded", "theta": 0.5 * math.pi, "theta_dot": 0.0,
                "alpha": 0.0, "alpha_dot": 0.0}  # fmt: skip
    return {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": preset.ball_initial,
            "d_dot": 0.0}  # fmt: skip


def make_rig(
    kind: str,
    preset: Preset,
    params: Params,
    seed: int = 0,
    compiled: bool = True,
    config: str | Path | None = None,
) -> Rig:
    """The simulated rig, the emulated one (real driver code on a virtual CAN bus), or
    the hardware described by a rig config file. ``compiled``: the simulated rig's
    physics compiled with numba (faster on the virtual clock; see :class:`SimRig`);
    ``config``: with the emulated rig, the rig config whose motor, camera and model it
    emulates (``params`` should then be :func:`rig_params`'s for it)."""
    if config is not None and kind != "emulated":
        raise ValueError(f"config: only with the emulated rig, not with rig {kind!r}")
    x0 = initial_state(preset)
    if kind == "sim":
        settings = SensorSettings(torque_limit=params.torque_limit, **preset.sensor)
        return SimRig(params, settings, seed=seed, x0=x0, compiled=compiled)
    if kind == "emulated":
        from server.rig.emulated import CameraEffects, build_emulated_rig, config_options

        s = preset.sensor
        effects = CameraEffects(shake=s["noise"])  # the preset's noise of the ball position
        options = {"params": params, "frame_period": s["frame_period"], "latency": s["latency"],
                   "effects": effects}  # fmt: skip
        if config is not None:
            from server.rig.config import RigConfig

            options.update(config_options(RigConfig.load(config), effects))
        return build_emulated_rig(seed=seed, x0=x0, **options)
    if kind.endswith(".toml"):  # a rig config: the real motor and camera
        from server.rig.config import build_hardware_rig

        return build_hardware_rig(kind)
    raise ValueError(f"rig: must be one of {', '.join(RIGS)} or a rig config .toml, got {kind!r}")


def rig_params(rig: str, config: str | Path | None = None) -> Params:
    """The model parameters for a rig: the thesis's for the simulated and emulated rigs,
    the rig config's measured [model], identified I1, b1 and torque limit for real
    hardware and for the emulated rig that tries a ``config``."""
    path = config if rig == "emulated" and config is not None else rig
    if str(path).endswith(".toml"):
        from server.rig.config import RigConfig

        return RigConfig.load(path).params()
    return Params.thesis()


def rig_torque_check(rig: str, config: str | Path | None = None) -> Any:
    """The rig config's torque-constant check (``[torque]``, a
    :class:`~server.rig.torque_constant.TorqueCheck`) for the same rigs as
    :func:`rig_params`; None where there is no config or it has not been measured."""
    path = config if rig == "emulated" and config is not None else rig
    if str(path).endswith(".toml"):
        from server.rig.config import RigConfig

        return RigConfig.load(path).torque
    return None
