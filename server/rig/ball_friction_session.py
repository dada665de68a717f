"""The teacher page's ball-friction (b2) measurement, the loop's side.

The loop process owns the rig, so :class:`~server.rig.measure.BallReleases` runs inside
:meth:`server.lab.LabCore.tick` (``step(reading) -> command``) with the supervisor in its
calibrate mode (no ball rules; its own command is replaced by the procedure's). The
loop's safety rules stay: STOP, a motor fault and the command limits act as in any mode,
and the lab leaving calibrate (a stop, hold) cancels the measurement. On the simulated
and emulated rigs the rig's own hands place and lift the ball; on a real rig the prompt
tells the teacher, and the procedure waits until the camera sees it done.

The fit (a second or so of least squares) runs on the web side, never in a tick: the
recorded runs go there as plain lists (:meth:`BallFrictionSession.runs`,
:func:`runs_from_lists`), and :func:`result_figures` is what the page shows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from server.rig.ball_friction import BallFrictionResult, BallRun
from server.rig.measure import BallReleases, EmulatedHands
from server.rig_io import MotorCommand, RigReading
from sim.params import Params

#: the run's arrays, in :class:`~server.rig.ball_friction.BallRun`'s order
RUN_FIELDS = ("t_beam", "theta", "t_camera", "d")


class BallFrictionSession:
    """One measurement started on the page: its releases, prompt and end."""

    def __init__(self, rig: Any, params: Params, tilts: Sequence[float], number: int) -> None:
        hands = EmulatedHands(rig) if hasattr(rig, "place_ball") else None
        self.procedure = BallReleases(params.d1, tilts, hands, params.torque_limit)
        self.number = number  # which measurement of this lab (the web side's fit keys on it)
        self.lab_hands = hands is not None
        self.ended = ""  # why it stopped before its last release ("" otherwise)

    @property
    def running(self) -> bool:
        return not (self.procedure.done or self.ended)

    def step(self, r: RigReading) -> MotorCommand:
        return self.procedure.step(r)

    def cancel(self, why: str) -> None:
        if self.running:
            self.ended = why

    def status(self) -> dict[str, Any]:
        """What the page shows of the measurement (JSON-able)."""
        p = self.procedure
        n = len(p.tilts)
        return {
            "active": self.running,
            "number": self.number,
            "done": p.done,
            "ended": self.ended,
            "hands": "lab" if self.lab_hands else "teacher",
            "prompt": "" if self.lab_hands else p.prompt,
            "phase": p.phase if self.running else "",
            "tilts": list(p.tilts),
            "release": min(len(p.runs) + 1, n),
            "recorded": len(p.runs),
        }

    def runs(self) -> list[dict[str, list[float]]]:
        """The recorded releases as lists (NaN: the ball not found in that frame)."""
        return [{k: np.asarray(getattr(run, k), float).tolist() for k in RUN_FIELDS}
                for run in self.procedure.runs]  # fmt: skip


def runs_from_lists(runs: Sequence[dict[str, Sequence[float]]]) -> list[BallRun]:
    """:meth:`BallFrictionSession.runs` back as :class:`BallRun` (on the web side)."""
    return [BallRun(*(np.asarray(run[k], float) for k in RUN_FIELDS)) for run in runs]


def result_figures(result: BallFrictionResult, tilts: Sequence[float]) -> dict[str, Any]:
    """The fit as the page shows it: b2, its interval and fit quality, per release."""
    releases = [
        {"release": k + 1, "tilt": tilts[k], "frames": frames, "rms_residual": rms,
         "t_release": result.releases[i][0], "d_release": result.releases[i][1]}
        for i, (k, frames, rms) in enumerate(result.release_fits)
    ]  # fmt: skip
    return {
        "b2": result.b2,
        "b2_ci": result.b2_ci,
        "rms_residual": result.rms_residual,
        "r_squared": result.r_squared,
        "level_offset": result.level_offset,
        "frames": result.frames,
        "releases": releases,
        "summary": result.summary(),
    }
