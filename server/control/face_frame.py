"""The beam as its top face at theta = 0, whichever face is up and whichever end is meant.

The beam is symmetric under a half turn (top face <-> bottom face, right end <-> left
end) and the world under the mirror ``x -> -x`` (``theta -> -theta``, torque -> -torque).
So one controller written for the top face and the right end (the face balancers, the
revolve and its one planned family) runs on any face and over either end once the
estimate is taken into its frame, and its action back out (:class:`FaceFrame`).

In the controller's frame the world point ``(x, y)`` is ``(sign x, y)`` and the beam
angle ``sign (theta - level)``; a point of the beam at beam-frame ``(bx, by)`` is at
``(sign face bx, face by)``, ``face`` being +1 with the top face up and -1 with the
bottom face up. ``d`` everywhere outside this frame (telemetry, references, the page) is
the beam-frame x of :mod:`sim.geometry` (thesis eq. 5.27): on the turned beam a ball at
``d > 0`` is towards the beam's original right end, which is then on the viewer's left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from server.control.behaviour import Action, Estimate
from server.control.transforms import ENDS, end_angle, signed_distance
from sim.state import State

_OTHER = {"top": "bottom", "bottom": "top", "right": "left", "left": "right"}


def level_near(theta: float) -> float:
    """The level angle (a multiple of pi, rad) nearest to ``theta``."""
    return math.pi * round(theta / math.pi)


@dataclass(frozen=True)
class FaceFrame:
    """A face's level angle ``level`` (rad, a multiple of pi) and ``sign`` (+1, or -1
    for the mirror image: the left end seen as the right one)."""

    level: float = 0.0
    sign: float = 1.0

    @classmethod
    def at(cls, theta: float, end: str = "right") -> FaceFrame:
        """The frame of the face up nearest ``theta``, the controller's right end being
        the one on the viewer's ``end`` (world x > 0 for ``"right"``)."""
        if end not in ENDS:
            raise ValueError(f"end: must be one of {', '.join(ENDS)}, got {end!r}")
        return cls(level_near(theta), 1.0 if end == "right" else -1.0)

    @property
    def face(self) -> str:
        """The beam's face that is up at ``level``: ``"top"`` or ``"bottom"``."""
        return "top" if round(self.level / math.pi) % 2 == 0 else "bottom"

    @property
    def d_sign(self) -> float:
        """The controller's ``d`` over the beam-frame ``d`` (+1 or -1)."""
        return self.sign * (1.0 if self.face == "top" else -1.0)

    @property
    def identity(self) -> bool:
        return self.level == 0.0 and self.sign == 1.0

    def theta(self, theta: float) -> float:
        """A beam angle in the controller's frame, rad."""
        return self.sign * (theta - self.level)

    def estimate(self, est: Estimate, theta_capture: float) -> Estimate:
        """The supervisor's raw estimate ``est`` in the controller's frame;
        ``theta_capture``: the beam angle when the newest frame was exposed (the frame's
        ``d`` and ``alpha`` are recomputed there; the raw estimate has no filtered
        ``alpha``, and the end it would be on may be another one here, so it is NaN)."""
        if self.identity:
            return est
        s, k = self.sign, self.d_sign
        x = s * est.x
        d_m, a_m = est.d_measured, est.alpha_measured
        if math.isfinite(x) and math.isfinite(est.y):
            th_c = self.theta(theta_capture)
            d_m, a_m = signed_distance(x, est.y, th_c), end_angle(x, est.y, th_c)
        return replace(
            est, theta=self.theta(est.theta), theta_dot=s * est.theta_dot,
            d=k * est.d, d_dot=k * est.d_dot, alpha=math.nan, alpha_dot=math.nan,
            x=x, x_dot=s * est.x_dot, d_measured=d_m, alpha_measured=a_m,
        )  # fmt: skip

    def state(self, st: State) -> State:
        """A hybrid state in the controller's frame (its model estimator's) in the
        world's: the beam about ``level``, ``d`` beam-frame on the beam's own face, the
        end the beam's own (the half turn and the mirror each swap them) with ``alpha``
        counter-clockwise on it (the mirror turns it round), flight in world x."""
        if self.identity:
            return st
        s, k = self.sign, self.d_sign
        out = {"contact": st.contact, "theta": self.level + s * st.theta,
               "theta_dot": s * st.theta_dot}  # fmt: skip
        if st.contact == "flat":
            face = st.face if self.face == "top" else _OTHER[st.face]
            out |= {"d": k * st.d, "d_dot": k * st.d_dot, "face": face}
        elif st.contact == "rounded":
            end = st.end if k > 0 else _OTHER[st.end]
            out |= {"alpha": s * st.alpha, "alpha_dot": s * st.alpha_dot, "end": end}
        elif st.contact == "flight":
            out |= {"x": s * st.x, "y": st.y, "x_dot": s * st.x_dot, "y_dot": st.y_dot}
        if math.isfinite(st.spin):
            out["spin"] = s * st.spin
        return State.from_mapping(out)

    def reference(self, d: float) -> float:
        """A beam-frame ``d`` (m) as the controller's, or the controller's as beam-frame."""
        return self.d_sign * d

    def action(self, a: Action) -> Action:
        """The controller's action ``a`` in the world: angles about ``level``, torques
        mirrored with ``sign``, ball positions in the beam frame."""
        if self.identity:
            return a
        s, k = self.sign, self.d_sign
        return replace(
            a, theta_ref=None if a.theta_ref is None else self.level + s * a.theta_ref,
            theta_dot_ref=s * a.theta_dot_ref,
            torque=None if a.torque is None else s * a.torque, torque_ff=s * a.torque_ff,
            d_ref=k * a.d_ref, d_est=k * a.d_est, d_dot_est=k * a.d_dot_est,
            d_estimator=k * a.d_estimator,
        )  # fmt: skip
