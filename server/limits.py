"""The fixed ranges of every number the API and the preset files accept: one table.

The API's request models (``server.api.models``), the preset-file checks
(``server.presets``), the loop's own checks of a command (``server.lab``), the page's
limits in ``/api/state`` and the OpenAPI schema are all built from these, so a range
is written once and every path refuses a value outside it with the same words
(:meth:`Limit.refusal`). The active preset narrows some of them (its gains' and
reference's ranges); the mode names come from :data:`server.control.modes.USER_MODES`, the
gains' widest ranges from ``server.control.gains``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from server.control.gains import PIPELINE_GAINS, Gain
from server.control.modes import USER_MODES
from sim.params import Params


@dataclass(frozen=True)
class Limit:
    """A closed range ``[lo, hi]`` in ``unit`` (SI), and what the number is."""

    lo: float
    hi: float
    unit: str = ""
    what: str = ""

    @property
    def bounds(self) -> tuple[float, float, str]:
        return (self.lo, self.hi, self.unit)

    def words(self, value: Any) -> str:
        """The range as a refusal says it: ``must be within [0, 0.3] s, got 0.4``."""
        unit = f" {self.unit}" if self.unit else ""
        return f"must be within [{self.lo:g}, {self.hi:g}]{unit}, got {value!r}"

    def refusal(self, value: Any) -> str | None:
        """Why ``value`` is refused (not a number, not finite, out of range); None if fine."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"must be a number, got {value!r}"
        if not (math.isfinite(value) and self.lo <= value <= self.hi):
            return self.words(value)
        return None

    def table(self) -> dict[str, Any]:
        """The range for the page and the docs: ``{"min", "max", "unit"}``."""
        return {"min": self.lo, "max": self.hi, "unit": self.unit}


#: Every mode a preset may allow and a command may ask for (not calibrate: only the
#: calibration page enters it).
MODES: tuple[str, ...] = tuple(m.value for m in USER_MODES)

#: Every gain's widest range, whichever pipeline has it (a preset narrows it; the two
#: pipelines share the cascade's gains).
GAINS: dict[str, Gain] = {k: g for gains in PIPELINE_GAINS.values() for k, g in gains.items()}

#: Half the flat face: where the ball may be put on the beam (the rounded ends begin there).
HALF_BEAM = Params.thesis().d1 / 2
BALL = Limit(-HALF_BEAM, HALF_BEAM, "m", "ball position on the beam")
#: |d| a reference (or a throw's release and target) may ever ask for; a preset narrows it.
REFERENCE = Limit(-0.08, 0.08, "m", "ball reference position along the beam")
PUSH = Limit(-0.5, 0.5, "m/s", "velocity added to the ball")
#: Where the open-loop drop (thesis Fig. 5.6: 30 mm) starts the ball: within a face,
#: clear of the ends, so the camera sees the whole roll's start.
DROP = Limit(-0.06, 0.06, "m", "where the ball rests on the level beam before the drop")
#: Where the simulated or emulated rig's hand puts the ball on the presented tip (the
#: round entry's placement; within the entry's PLACE_WINDOW of 0.1 rad).
TIP_PLACE = Limit(-0.05, 0.05, "rad", "the ball's angle on the right end where it is placed")

#: The simulated camera, as a preset's ``[sensor]`` and the sensor command set it.
SENSOR = {
    "frame_period": Limit(0.001, 0.2, "s", "camera frame period"),
    "latency": Limit(0.0, 0.3, "s", "camera latency, exposure to measurement"),
    "noise": Limit(0.0, 0.01, "m", "standard deviation of the ball position"),
    "drop_rate": Limit(0.0, 0.9, "fraction", "fraction of frames lost"),
}
#: The thesis saw the ball's d fluctuate +-0.5 mm at rest (section 7.2): sigma 0.25 mm.
SENSOR_DEFAULTS = {"frame_period": 0.03, "latency": 0.03, "noise": 0.00025, "drop_rate": 0.0}
#: The sensor settings a command may change (drop_rate only through a preset).
SENSOR_COMMAND = ("latency", "noise", "frame_period")

#: A preset file's times and figures.
DURATION = Limit(0.0, 3600.0, "s", "run duration (0: the program's length)")
EVENT_TIME = Limit(0.0, 3600.0, "s", "time of a program event")
STEP_DURATION = Limit(0.1, 600.0, "s", "time between the program's steps")
CRITERION = Limit(0.0, 1e6, "", "a success criterion's threshold")

#: The teacher's setting of the driver lease.
LEASE_IDLE = Limit(1.0, 240.0, "min", "idle time before the lease ends")
#: A recording's name (the server adds the date and time before it).
RECORDING_NAME = r"^[A-Za-z0-9_-]{1,40}$"
#: A recording's id: its name with the date and time (server.api.recordings checks it).
RECORDING_ID = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,79}$"
#: A lab page's random name for its own 3D view (128 bits; server.viz reads it).
VIEWER_ID = r"^[0-9a-f]{32}$"
#: Where a lab page's replay shows its 3D view (clamped to the recording's end after).
REPLAY_TIME = Limit(0.0, 86400.0, "s", "time from the recording's start")


def page_limits() -> dict[str, Any]:
    """The fixed ranges as ``/api/state`` gives them to the page (SI units)."""
    return {
        "ball": BALL.table(),
        "reference": REFERENCE.table(),
        "push": PUSH.table(),
        "drop": DROP.table(),
        "place_tip": TIP_PLACE.table(),
        "sensor": {k: SENSOR[k].table() for k in SENSOR_COMMAND},
        "lease_idle": LEASE_IDLE.table(),
    }
