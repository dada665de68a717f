"""Request models shared by REST and the WebSocket, so both validate the same way.

These check types, finiteness and fixed physical bounds; the active preset's ranges are
checked after (``server.presets.Preset.check_*``). Every failure becomes HTTP 422 (or a
WebSocket ``error``) naming the field.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

MODES = ("balance", "balance_round", "throw", "revolve", "hold", "stop")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class GainsCommand(_Strict):
    type: Literal["gains"] = "gains"
    values: dict[str, bool | float] = Field(
        description="gain name -> value, SI units; an on/off gain (kalman) is true or false"
    )


class ReferenceCommand(_Strict):
    type: Literal["reference"] = "reference"
    d: float = Field(description="ball reference position along the beam, m")


class ModeCommand(_Strict):
    type: Literal["mode"] = "mode"
    mode: Literal["balance", "balance_round", "throw", "revolve", "hold", "stop"]
    release: float | None = Field(None, description="throw: release point on the beam, m")
    target: float | None = Field(None, description="throw: landing point on the beam, m")


class StopCommand(_Strict):
    type: Literal["stop"] = "stop"
    reason: str = Field("stop pressed", max_length=200)


class SimResetCommand(_Strict):
    type: Literal["sim_reset"] = "sim_reset"
    d: float = Field(0.0, ge=-0.085, le=0.085, description="ball position after reset, m")


class SimPushCommand(_Strict):
    type: Literal["sim_push"] = "sim_push"
    velocity: float = Field(ge=-0.5, le=0.5, description="velocity added to the ball, m/s")


class SensorCommand(_Strict):
    type: Literal["sensor"] = "sensor"
    latency: float | None = Field(None, ge=0.0, le=0.5, description="camera latency, s")
    noise: float | None = Field(None, ge=0.0, le=0.01, description="position noise, m")
    frame_period: float | None = Field(None, ge=0.001, le=0.5, description="camera period, s")


Command = Annotated[
    GainsCommand
    | ReferenceCommand
    | ModeCommand
    | StopCommand
    | SimResetCommand
    | SimPushCommand
    | SensorCommand,
    Field(discriminator="type"),
]


class LoginBody(_Strict):
    password: str = Field(max_length=256)


class RecordingStart(_Strict):
    name: str | None = Field(None, pattern=r"^[A-Za-z0-9_-]{1,40}$")


class AuthMessage(_Strict):
    """WebSocket: present a driver or teacher token for this connection."""

    type: Literal["auth"]
    id: str | int | None = None
    token: str | None = Field(None, max_length=200)


class CommandMessage(_Strict):
    """WebSocket: one command; the ``ack`` or ``error`` echoes ``id``."""

    type: Literal["command"]
    id: str | int | None = None
    command: Command


WsMessage = Annotated[AuthMessage | CommandMessage, Field(discriminator="type")]


class LeaseIdle(_Strict):
    """Teacher: how long a driver may hold the lease without sending a command."""

    minutes: float = Field(ge=1.0, le=240.0, description="idle time before the lease ends, min")
