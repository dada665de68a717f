"""Exercise presets: what a run or a class session may do, read from TOML files.

A preset names the control pipeline, the modes a student may use, every gain with
its initial value, range and lock, the reference range, the simulated sensor, the
reference program (a timeline of reference and mode changes), the duration and the
success criteria. ``lab_exercises/*.toml`` hold the shipped ones; a teacher's live in
the server's data directory. Everything is validated on load, and the same checks
guard every command the web side sends (:meth:`Preset.check_gains` and friends).
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from server import limits, tomlio
from server.control.gains import PIPELINE_GAINS, Gain
from server.limits import MODES, SENSOR, SENSOR_DEFAULTS, Limit
from sim.model import MODELS

NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
CRITERIA = {
    # name: (unit, what is compared)
    "settling_time": ("s", "max"),
    "overshoot": ("fraction", "max"),
    "steady_state_error": ("m", "max"),
    "rms_error": ("m", "max"),
    "peak_torque": ("N m", "max"),
    "throw_error": ("m", "max"),
    "ball_lost": ("bool", "equal"),
    "throw_caught": ("bool", "equal"),
    "revolve_completed": ("bool", "equal"),
    "round_held_time": ("s", "min"),
}
#: The shipped presets' reference solutions (server/headless.py), not a preset.
SOLUTIONS_FILE = "solutions.toml"


class PresetError(ValueError):
    """A preset or a command breaks a rule; ``field`` names what is wrong."""

    def __init__(
        self, field: str, message: str, bounds: tuple[float, float, str] | None = None
    ) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message
        self.bounds = bounds  # (min, max, unit) when a number is out of its range


@dataclass(frozen=True)
class ProgramEvent:
    """At time ``t`` set the reference ``d`` and/or enter ``mode`` (with its arguments)."""

    t: float
    d: float | None = None
    mode: str | None = None
    release: float | None = None
    target: float | None = None


@dataclass(frozen=True)
class Preset:
    name: str
    title: str
    pipeline: str
    modes: tuple[str, ...]
    initial_mode: str
    gains: dict[str, Gain]
    d_min: float = -0.07
    d_max: float = 0.07
    d_initial: float = 0.0
    ball_initial: float = 0.0  # where the simulated ball starts, m
    sensor: dict[str, float] = field(default_factory=lambda: dict(SENSOR_DEFAULTS))
    program: tuple[ProgramEvent, ...] = ()
    duration: float = 0.0  # 0: the program's length
    criteria: dict[str, float | bool] = field(default_factory=dict)
    handout: str = ""
    description: str = ""
    source: str = ""  # file the preset came from
    #: the simulated world's equations: "exact" or "thesis" (chapter 5's energies, its
    #: simplifications kept), so an exercise can compare the two in closed loop; the
    #: controllers are the same either way. Only the simulated rig has a choice.
    model: str = "exact"
    #: the lab's model run beside the rig in every mode (server.twin: the telemetry's
    #: *_twin columns, the 3D view's ghost, the residual's events); false turns it off
    #: (a python model step per tick less in the loop: benchmarks/twin_cost.py)
    twin: bool = True

    # -- loading ------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> Preset:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise PresetError(path.name, f"cannot read the file: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise PresetError(path.name, f"not valid TOML: {exc}") from exc
        except RecursionError:  # tomllib recurses per nesting level (~500 is too many)
            raise PresetError(path.name, "not valid TOML: nested too deep") from None
        data.setdefault("name", path.stem)
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "") -> Preset:
        """Validate a mapping in the TOML layout (see ``lab_exercises/README.md``)."""
        known = {
            "name", "title", "pipeline", "modes", "initial_mode", "gains", "reference",
            "sensor", "program", "duration", "criteria", "handout", "description", "model",
            "twin",
        }  # fmt: skip
        _no_unknown("preset", data, known)
        name = data.get("name")
        if not isinstance(name, str) or not NAME_RE.fullmatch(name):
            raise PresetError("name", "must be 1-64 of a-z, 0-9, '-' and '_', starting alnum")
        pipeline = data.get("pipeline", "thesis")
        if pipeline not in PIPELINE_GAINS:
            raise PresetError("pipeline", f"must be one of {', '.join(PIPELINE_GAINS)}")
        modes = tuple(data.get("modes", ("hold", "balance", "stop")))
        for m in modes:
            if m not in MODES:
                raise PresetError("modes", f"unknown mode {m!r}; valid: {', '.join(MODES)}")
        modes = tuple(dict.fromkeys((*modes, "hold", "stop")))
        initial_mode = data.get("initial_mode", "balance" if "balance" in modes else "hold")
        if initial_mode not in modes:
            raise PresetError("initial_mode", f"must be one of the allowed modes {modes}")
        gains = _gains(pipeline, data.get("gains", {}))
        ref = data.get("reference", {})
        _no_unknown("reference", ref, {"d", "min", "max", "ball"})
        ref_limit = limits.REFERENCE
        d_min = _number("reference.min", ref.get("min", -0.07), ref_limit.lo, 0.0, "m")
        d_max = _number("reference.max", ref.get("max", 0.07), 0.0, ref_limit.hi, "m")
        d_initial = _number("reference.d", ref.get("d", 0.0), d_min, d_max, "m")
        ball = _within("reference.ball", ref.get("ball", d_initial), limits.BALL)
        sensor = dict(SENSOR_DEFAULTS)
        raw_sensor = data.get("sensor", {})
        _no_unknown("sensor", raw_sensor, set(SENSOR))
        for key, value in raw_sensor.items():
            sensor[key] = _within(f"sensor.{key}", value, SENSOR[key])
        program = _program(data.get("program", {}), modes, d_min, d_max)
        duration = _within("duration", data.get("duration", 0.0), limits.DURATION)
        criteria = {}
        raw_criteria = data.get("criteria", {})
        _no_unknown("criteria", raw_criteria, set(CRITERIA))
        for key, value in raw_criteria.items():
            if CRITERIA[key][0] == "bool":
                if not isinstance(value, bool):
                    raise PresetError(f"criteria.{key}", "must be true or false")
                criteria[key] = value
            else:
                criteria[key] = _within(f"criteria.{key}", value, limits.CRITERION)
        for key in ("title", "handout", "description"):
            if not isinstance(data.get(key, ""), str):
                raise PresetError(key, "must be a string")
        handout = data.get("handout", "")
        if handout and not re.fullmatch(r"[\w.-]+\.md", handout):
            raise PresetError("handout", "must be a Markdown file name in lab_exercises/")
        model = data.get("model", "exact")
        if model not in MODELS:
            raise PresetError("model", f"must be one of {', '.join(MODELS)}, got {model!r}")
        twin = data.get("twin", True)
        if not isinstance(twin, bool):
            raise PresetError("twin", f"must be true or false, got {twin!r}")
        return cls(
            name=name, title=data.get("title", name), pipeline=pipeline, modes=modes,
            initial_mode=initial_mode, gains=gains, d_min=d_min, d_max=d_max,
            d_initial=d_initial, ball_initial=ball, sensor=sensor, program=program,
            duration=duration, criteria=criteria, handout=handout,
            description=data.get("description", ""), source=source, model=model,
            twin=twin,
        )  # fmt: skip

    # -- derived ------------------------------------------------------------------------
    @property
    def length(self) -> float:
        """Run duration: ``duration`` if set, else the program's length."""
        if self.duration:
            return self.duration
        return self.program_length

    @property
    def program_length(self) -> float:
        if not self.program:
            return 10.0
        times = [e.t for e in self.program]
        gaps = [b - a for a, b in itertools.pairwise(times)] or [6.0]
        return times[-1] + max(gaps)

    def gain_values(self) -> dict[str, float | bool]:
        return {k: g.value for k, g in self.gains.items()}

    # -- checks used by the API and the loop ---------------------------------------------
    def check_gains(self, values: dict[str, Any], teacher: bool = False) -> dict[str, Any]:
        """Validate a partial gain update; returns it with numbers as floats."""
        if not isinstance(values, dict) or not values:
            raise PresetError("gains", "expected an object of gain names to values")
        out: dict[str, Any] = {}
        for key, value in values.items():
            spec = self.gains.get(key)
            if spec is None:
                raise PresetError(
                    f"gains.{key}", f"unknown gain; valid: {', '.join(sorted(self.gains))}"
                )
            if spec.locked and not teacher:
                raise PresetError(f"gains.{key}", "locked by the teacher for this exercise")
            if spec.is_switch:
                if not isinstance(value, bool):
                    raise PresetError(f"gains.{key}", "must be true or false")
                out[key] = value
            else:
                out[key] = _number(f"gains.{key}", value, spec.min, spec.max, spec.unit)
        return out

    def check_reference(self, d: Any) -> float:
        return _number("d", d, self.d_min, self.d_max, "m")

    def check_mode(self, mode: Any) -> str:
        if mode not in self.modes:
            raise PresetError("mode", f"must be one of {', '.join(self.modes)} in this exercise")
        return mode

    # -- output -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The TOML layout (round-trips through :meth:`from_dict`)."""
        out: dict[str, Any] = {
            "name": self.name, "title": self.title, "pipeline": self.pipeline,
            "modes": list(self.modes), "initial_mode": self.initial_mode,
        }  # fmt: skip
        for key in ("handout", "description"):
            if getattr(self, key):
                out[key] = getattr(self, key)
        if self.duration:
            out["duration"] = self.duration
        if self.model != "exact":
            out["model"] = self.model
        if not self.twin:
            out["twin"] = False
        out["gains"] = {
            k: {kk: vv for kk, vv in asdict(g).items() if vv not in ("", math.inf, -math.inf)}
            for k, g in self.gains.items()
        }
        out["reference"] = {
            "d": self.d_initial, "min": self.d_min, "max": self.d_max, "ball": self.ball_initial
        }  # fmt: skip
        out["sensor"] = dict(self.sensor)
        if self.program:
            out["program"] = {
                "events": [
                    {k: v for k, v in asdict(e).items() if v is not None} for e in self.program
                ]
            }
        if self.criteria:
            out["criteria"] = dict(self.criteria)
        return out

    def to_toml(self) -> str:
        """The preset as a TOML document (:meth:`load` reads it back)."""
        return tomlio.dumps(self.to_dict())


def load_presets(folder: str | Path) -> tuple[dict[str, Preset], list[str]]:
    """Every ``*.toml`` preset in ``folder``; broken files are reported, not fatal."""
    presets: dict[str, Preset] = {}
    errors: list[str] = []
    shipped = Path(folder).resolve() == shipped_presets_dir()
    for path in sorted(Path(folder).glob("*.toml")):
        if shipped and path.name == SOLUTIONS_FILE:
            continue
        try:
            preset = Preset.load(path)
        except PresetError as exc:
            errors.append(f"{path.name}: {exc}")
            continue
        presets[preset.name] = preset
    return presets, errors


def shipped_presets_dir() -> Path:
    return Path(__file__).resolve().parent.parent / "lab_exercises"


# -- helpers ------------------------------------------------------------------------------
def _no_unknown(where: str, data: Any, known: set[str]) -> None:
    if not isinstance(data, dict):
        raise PresetError(where, "must be a table")
    unknown = sorted(set(data) - known)
    if unknown:
        raise PresetError(
            f"{where}.{unknown[0]}" if where != "preset" else unknown[0],
            f"unknown key; valid: {', '.join(sorted(known))}",
        )


def _number(name: str, value: Any, lo: float, hi: float, unit: str = "") -> float:
    return _within(name, value, Limit(lo, hi, unit))


def _within(name: str, value: Any, limit: Limit) -> float:
    """``value`` as a float, or a :class:`PresetError` in the limit's words."""
    refusal = limit.refusal(value)
    if refusal is not None:
        number = isinstance(value, int | float) and not isinstance(value, bool)
        bounds = limit.bounds if number else None
        raise PresetError(name, refusal, bounds)
    return float(value)


def _gains(pipeline: str, raw: Any) -> dict[str, Gain]:
    defaults = PIPELINE_GAINS[pipeline]
    _no_unknown("gains", raw, set(defaults))
    gains: dict[str, Gain] = {}
    for key, default in defaults.items():
        spec = raw.get(key, {})
        if not isinstance(spec, dict):
            spec = {"value": spec}
        _no_unknown(f"gains.{key}", spec, {"value", "min", "max", "unit", "locked", "help"})
        merged = {**asdict(default), **spec}
        if default.is_switch:
            if not isinstance(merged["value"], bool):
                raise PresetError(f"gains.{key}.value", "must be true or false")
            gains[key] = Gain(**{**merged, "min": 0.0, "max": 1.0})
            continue
        lo = _number(f"gains.{key}.min", merged["min"], default.min, default.max)
        hi = _number(f"gains.{key}.max", merged["max"], lo, default.max)
        value = _number(f"gains.{key}.value", merged["value"], lo, hi, default.unit)
        if not isinstance(merged["locked"], bool):
            raise PresetError(f"gains.{key}.locked", "must be true or false")
        gains[key] = Gain(value, lo, hi, default.unit, merged["locked"], default.help)
    return gains


def _program(raw: Any, modes: tuple[str, ...], d_min: float, d_max: float):
    if not isinstance(raw, dict):
        raise PresetError("program", "must be a table")
    _no_unknown("program", raw, {"steps", "step_duration", "events"})
    events: list[ProgramEvent] = []
    if "steps" in raw:
        step = _within("program.step_duration", raw.get("step_duration", 6.0),
                       limits.STEP_DURATION)  # fmt: skip
        steps = raw["steps"]
        if not isinstance(steps, list) or not steps:
            raise PresetError("program.steps", "must be a non-empty list of positions in m")
        for i, d in enumerate(steps):
            events.append(ProgramEvent(i * step, d=_number(f"program.steps[{i}]", d, d_min, d_max)))
    for i, ev in enumerate(raw.get("events", [])):
        where = f"program.events[{i}]"
        _no_unknown(where, ev, {"t", "d", "mode", "release", "target"})
        t = _within(f"{where}.t", ev.get("t"), limits.EVENT_TIME)
        mode = ev.get("mode")
        if mode is not None and mode not in modes:
            raise PresetError(f"{where}.mode", f"must be one of the allowed modes {modes}")
        vals = {
            k: _number(f"{where}.{k}", ev[k], d_min, d_max, "m")
            for k in ("d", "release", "target")
            if k in ev
        }
        events.append(ProgramEvent(t, mode=mode, **vals))
    events.sort(key=lambda e: e.t)
    return tuple(events)
