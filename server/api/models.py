"""Request models shared by REST and the WebSocket, so both validate the same way.

These check types strictly (a JSON boolean is not a number, a string is not a number,
NaN and infinities are refused), finiteness and the fixed ranges of ``server.limits``,
which the OpenAPI schema shows; the active preset's ranges are checked after
(``server.presets.Preset.check_*``). Every failure becomes HTTP 422 (or a WebSocket
``error``) naming the field: :func:`field_error` turns pydantic's errors into that field
and a message in words, :func:`field_range` into the range the page shows in its units.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import (
    AllowInfNan,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    ValidatorFunctionWrapHandler,
    WithJsonSchema,
    WrapValidator,
)
from pydantic_core import PydanticCustomError

from server import limits
from server.control.transforms import ENDS
from server.limits import Limit

#: A finite JSON number (an integer is taken as a float); never a boolean or a string.
Number = Annotated[float, Strict(), AllowInfNan(False)]


def bounded(limit: Limit, check: bool = True) -> Any:
    """A :data:`Number` within ``limit``: refused in the limit's words, shown in the schema.

    ``check=False`` only shows it: a range the active preset narrows (the reference) is
    refused in the preset's words, with the preset's range.
    """

    def within(value: Any, number: ValidatorFunctionWrapHandler) -> float:
        checked = number(value)  # a strict finite number, or pydantic's own error
        if check and limit.refusal(checked) is not None:
            ctx = {"lo": limit.lo, "hi": limit.hi, "unit": limit.unit}
            raise PydanticCustomError("out_of_range", limit.words(value), ctx)  # as sent: 300
        return checked

    extra = {"minimum": limit.lo, "maximum": limit.hi}
    return Annotated[Number, WrapValidator(within), Field(json_schema_extra=extra)]


def _described(limit: Limit) -> str:
    return f"{limit.what}, {limit.unit}" if limit.unit else limit.what


def _gains_schema() -> dict[str, Any]:
    """The gains object as the schema shows it: each gain's widest range (the active
    preset's narrower one, its gain names and locks are checked after)."""
    props: dict[str, Any] = {}
    for name, gain in limits.GAINS.items():
        prop: dict[str, Any] = {"type": "boolean" if gain.is_switch else "number"}
        if not gain.is_switch:
            prop.update(minimum=gain.min, maximum=gain.max)
        prop["description"] = f"{gain.help}, {gain.unit}" if gain.unit else gain.help
        props[name] = prop
    return {"type": "object", "properties": props, "additionalProperties": False}


#: A gain update: each gain's new value, a number or (for a switch) true/false.
GainValues = Annotated[dict[str, Number | StrictBool], WithJsonSchema(_gains_schema())]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class GainsCommand(_Strict):
    type: Literal["gains"] = "gains"
    values: GainValues = Field(description="gain name -> value (SI units) or true/false")


class ReferenceCommand(_Strict):
    type: Literal["reference"] = "reference"
    d: bounded(limits.REFERENCE, check=False) = Field(description=_described(limits.REFERENCE))


class ModeCommand(_Strict):
    type: Literal["mode"] = "mode"
    mode: Literal[limits.MODES]
    release: bounded(limits.REFERENCE, check=False) | None = Field(
        None, description="throw: release point on the beam, m"
    )
    target: bounded(limits.REFERENCE, check=False) | None = Field(
        None, description="throw: landing point on the beam, m"
    )
    end: Literal[ENDS] | None = Field(
        None,
        description="revolve: the end the ball goes over, as the beam is seen now (default right)",
    )


class DropCommand(_Strict):
    """The open-loop drop of thesis Fig. 5.6: from hold, the ball at rest at ``d`` on the
    level beam, the motor off; the model runs from the same measured start beside it."""

    type: Literal["drop"] = "drop"
    d: bounded(limits.DROP) = Field(0.03, description=_described(limits.DROP))


class PlaceTipCommand(_Strict):
    """The simulated or emulated rig's hand puts the ball on the tip the beam presents
    (balance_round entered from hold, phase ``wait_ball``); on a real rig a person does."""

    type: Literal["place_tip"] = "place_tip"
    alpha: bounded(limits.TIP_PLACE) = Field(0.0, description=_described(limits.TIP_PLACE))


class StopCommand(_Strict):
    type: Literal["stop"] = "stop"
    reason: str = Field("stop pressed", max_length=200)


class SimResetCommand(_Strict):
    type: Literal["sim_reset"] = "sim_reset"
    d: bounded(limits.BALL) = Field(0.0, description="ball position after reset, m")


class SimPushCommand(_Strict):
    type: Literal["sim_push"] = "sim_push"
    velocity: bounded(limits.PUSH) = Field(description=_described(limits.PUSH))


class SensorCommand(_Strict):
    type: Literal["sensor"] = "sensor"
    latency: bounded(limits.SENSOR["latency"]) | None = Field(
        None, description=_described(limits.SENSOR["latency"])
    )
    noise: bounded(limits.SENSOR["noise"]) | None = Field(
        None, description=_described(limits.SENSOR["noise"])
    )
    frame_period: bounded(limits.SENSOR["frame_period"]) | None = Field(
        None, description=_described(limits.SENSOR["frame_period"])
    )


Command = Annotated[
    GainsCommand
    | ReferenceCommand
    | ModeCommand
    | StopCommand
    | SimResetCommand
    | SimPushCommand
    | SensorCommand
    | DropCommand
    | PlaceTipCommand,
    Field(discriminator="type"),
]


class LoginBody(_Strict):
    password: str = Field(max_length=256)


class RecordingStart(_Strict):
    name: str | None = Field(None, pattern=limits.RECORDING_NAME)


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


class ViewReplay(_Strict):
    """What a lab page's own 3D view shows: a recording at a time, or live again."""

    viewer: str = Field(
        pattern=limits.VIEWER_ID,
        description="the page's random name for its view (32 hex digits, in the view's URL)",
    )
    recording: str | None = Field(
        pattern=limits.RECORDING_ID, description="the recording to show; null: live again"
    )
    t: bounded(limits.REPLAY_TIME) = Field(0.0, description=_described(limits.REPLAY_TIME))


class DriverRequest(_Strict):
    """Who asks for the lease: the name the class sees while they drive (optional; without
    one the page says "a student at" their address)."""

    name: str | None = Field(
        None, min_length=1, max_length=40, pattern=r"^[^\x00-\x1f\x7f]*\S[^\x00-\x1f\x7f]*$",
        description="1-40 printable characters, not only spaces",
    )  # fmt: skip


class LeaseIdle(_Strict):
    """Teacher: how long a driver may hold the lease without sending a command."""

    minutes: bounded(limits.LEASE_IDLE) = Field(description=_described(limits.LEASE_IDLE))


#: pydantic's names of a union's members, which it appends to an error's location
_UNION_MEMBERS = {"float", "bool", "int", "str", "none"}
_WORDS = {
    "float_type": "must be a number",
    "float_parsing": "must be a number",
    "finite_number": "must be a finite number (not NaN or infinity)",
    "bool_type": "must be true or false",
    "string_type": "must be text",
    "int_type": "must be a whole number",
    "dict_type": "must be an object",
    "model_type": "must be an object",
    "model_attributes_type": "must be an object",
    "missing": "is required",
    "extra_forbidden": "unknown field",
    "json_invalid": "not valid JSON",
}


def field_error(errors: Sequence[dict[str, Any]], whole: str = "body") -> tuple[str, str]:
    """The field and a message in words for pydantic's ``errors()`` (the first error).

    The field is the API's name: ``d``, ``release``, ``gains.kp`` whether it came in a
    REST body (``body.kp``) or a WebSocket command (``command.gains.values.kp``). A union
    (number or true/false) is one field, so its members' errors merge into one message.
    ``whole`` names the message itself (its type is wrong, it is not an object).
    """
    if not errors:
        return whole, "invalid request"
    first = errors[0]
    loc = [str(p) for p in first.get("loc", ())]
    if loc[:1] == ["body"]:
        loc = loc[1:]
    if loc[:1] in (["command"], ["auth"]):
        loc = loc[1:]  # a WebSocket message's type tag
    if loc[:1] == ["command"]:
        loc = loc[2:] if len(loc) > 2 else loc  # the command and its type tag
    if loc[:1] == ["values"]:
        loc[0] = "gains"
    union = bool(loc) and loc[-1] in _UNION_MEMBERS
    while loc and loc[-1] in _UNION_MEMBERS:
        loc = loc[:-1]
    field = ".".join(loc) or whole
    kinds = {e.get("type") for e in errors}
    kind = first.get("type", "")
    ctx = first.get("ctx") or {}
    if union and kinds <= {"float_type", "bool_type"}:
        words = "must be a number, or true/false for a switch"
    elif kind == "out_of_range":
        words = str(first.get("msg"))
    elif kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        words = f"must be {_BOUND[kind]} {ctx.get(_CTX[kind])}"
    elif kind == "literal_error":
        words = f"must be one of {ctx.get('expected')}"
    elif kind == "union_tag_invalid":
        words = f"unknown type; valid: {ctx.get('expected_tags')}"
    elif kind == "union_tag_not_found":
        words = f"give the {ctx.get('discriminator')} field"
    elif kind == "string_too_long":
        words = f"must be at most {ctx.get('max_length')} characters"
    elif kind == "too_short":
        words = f"must have at least {ctx.get('min_length')} items, got {ctx.get('actual_length')}"
    elif kind == "too_long":
        words = f"must have at most {ctx.get('max_length')} items, got {ctx.get('actual_length')}"
    elif kind == "string_pattern_mismatch":
        words = f"must match {ctx.get('pattern')}"
    else:
        words = _WORDS.get(kind, "is not valid")
    return field, words


def field_range(errors: Sequence[dict[str, Any]]) -> tuple[float, float, str] | None:
    """The allowed range ``(min, max, unit)`` when the first error is a number out of it."""
    ctx = (errors[0].get("ctx") or {}) if errors else {}
    if errors and errors[0].get("type") == "out_of_range":
        return (ctx["lo"], ctx["hi"], ctx["unit"])
    return None


_BOUND = {"greater_than_equal": ">=", "less_than_equal": "<=", "greater_than": ">",
          "less_than": "<"}  # fmt: skip
_CTX = {"greater_than_equal": "ge", "less_than_equal": "le", "greater_than": "gt",
        "less_than": "lt"}  # fmt: skip
