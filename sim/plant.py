"""The hybrid plant: contact dynamics, lift-off, flight, impact and loss as one stepper.

:class:`Plant` advances exactly ``dt`` per :meth:`Plant.step` with the torque held
constant. Inside, contact motion is integrated with classic Runge-Kutta 4 in sub-steps
of at most ``max_step``; flight is solved exactly (a parabola for the ball, the
closed-form first-order rotor for the beam). Events are located inside a sub-step
(the step is cut at the event and the rest integrated after the transition):

- ``edge``: the ball passes between a flat face and a rounded end;
- ``liftoff``: the normal force reaches zero (never with ``Params.bilateral``);
- ``impact``: a ball in flight reaches the beam surface. The impulse conserves the
  angular momentum of ball + beam about the pivot, restores rolling and reverses the
  normal relative velocity times ``restitution``; a rebound slower than
  ``bounce_speed`` ends in contact, a faster one is a ``bounce`` back into flight;
- ``lost``: a ball in flight falls ``lost_depth`` below the pivot.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from typing import Any

from scipy.optimize import brentq

from sim.geometry import FLAT_SEGMENTS, SEGMENT_NAMES
from sim.model import dynamics, rk4
from sim.params import Params
from sim.state import NAN, Event, State, make_state

#: How a step in contact runs: the closures of sim.model, or the same formulas compiled
#: with numba (sim.batch_kernel; three times faster, for the lab's simulated rig).
KERNELS = ("python", "numba")

_MAX_EVENTS_PER_STEP = 64
_FACE_SEG = {"top": 0, "bottom": 2}
_END_SEG = {"right": 3, "left": 1}


class Plant:
    """The ball and beam as a stepping object for the control loop and ``simulate``."""

    def __init__(
        self,
        params: Params | None = None,
        model: str = "exact",
        x0: State | Mapping[str, Any] | None = None,
        max_step: float = 1e-3,
        kernel: str = "python",
    ) -> None:
        if not (max_step > 0 and math.isfinite(max_step)):
            raise ValueError(f"max_step: must be a positive number of seconds, got {max_step!r}")
        if kernel not in KERNELS:
            raise ValueError(f"kernel: must be one of {', '.join(KERNELS)}, got {kernel!r}")
        self.params = params or Params.thesis()
        self.dyn = dynamics(self.params, model)
        self.path = self.dyn.path
        self.max_step = max_step
        self._bounds = self.path.bounds
        if kernel == "numba":  # numba is imported here, not with sim
            from sim.batch_kernel import scalar_steps

            self._rk4s, self._normals = scalar_steps(self.dyn)
        else:
            self._rk4s = [functools.partial(rk4, acc) for acc in self.dyn.seg_accel]
            self._normals = list(self.dyn.seg_normal)
        self._torque_limit = self.params.torque_limit
        self._bilateral = self.params.bilateral
        self.events: list[Event] = []
        self.reset(
            x0 or {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
        )

    # -- state ----------------------------------------------------------------------------
    def reset(self, x0: State | Mapping[str, Any], t: float = 0.0) -> None:
        """Put the plant in state ``x0`` at time ``t`` and clear the event list."""
        st = x0 if isinstance(x0, State) else State.from_mapping(dict(x0))
        self.t = t
        self.tau = 0.0
        self.events = []
        self._state: State | None = None
        self.th, self.thd = st.theta, st.theta_dot
        self.contact = st.contact
        self._departing = False
        half = 0.5 * self.params.d1
        if st.contact == "flat":
            if not -half <= st.d <= half:
                raise ValueError(f"state.d: must be within [-{half:g}, {half:g}] m, got {st.d!r}")
            self.seg = _FACE_SEG[st.face]
            self.s, self.sd = self.path.from_thesis(self.seg, st.d, st.d_dot)
        elif st.contact == "rounded":
            if not -0.5 * math.pi <= st.alpha <= 0.5 * math.pi:
                raise ValueError(f"state.alpha: must be within [-pi/2, pi/2] rad, got {st.alpha!r}")
            self.seg = _END_SEG[st.end]
            self.s, self.sd = self.path.from_thesis(self.seg, st.alpha, st.alpha_dot)
        elif st.contact == "flight":
            self.bx, self.by, self.bvx, self.bvy = st.x, st.y, st.x_dot, st.y_dot
            self.w = 0.0 if math.isnan(st.spin) else st.spin
            if self._gap(self.th, self.bx, self.by) < 0:
                raise ValueError("state: the ball in flight is inside the beam")
        if st.contact in ("flat", "rounded"):
            self.contact = "contact"

    @property
    def state(self) -> State:
        """The current state in the thesis's coordinates (see :class:`sim.State`)."""
        if self._state is None:
            self._state = self._make_state()
        return self._state

    def _make_state(self) -> State:
        th, thd = self.th, self.thd
        if self.contact == "contact":
            seg, s, sd = self.seg, self.s, self.sd
            q, qd = self.path.to_thesis(seg, s, sd)
            x, y, vx, vy, w = self.dyn.ball_world(seg, th, thd, s, sd)
            if seg == 0 or seg == 2:
                return make_state(
                    {"contact": "flat", "theta": th, "theta_dot": thd, "d": q, "d_dot": qd,
                     "alpha": NAN, "alpha_dot": NAN, "x": x, "y": y, "x_dot": vx, "y_dot": vy,
                     "spin": w, "face": SEGMENT_NAMES[seg], "end": "right"}
                )  # fmt: skip
            return make_state(
                {"contact": "rounded", "theta": th, "theta_dot": thd, "d": NAN, "d_dot": NAN,
                 "alpha": q, "alpha_dot": qd, "x": x, "y": y, "x_dot": vx, "y_dot": vy,
                 "spin": w, "face": "top", "end": SEGMENT_NAMES[seg]}
            )  # fmt: skip
        if self.contact == "flight":
            return make_state(
                {"contact": "flight", "theta": th, "theta_dot": thd, "d": NAN, "d_dot": NAN,
                 "alpha": NAN, "alpha_dot": NAN, "x": self.bx, "y": self.by, "x_dot": self.bvx,
                 "y_dot": self.bvy, "spin": self.w, "face": "top", "end": "right"}
            )  # fmt: skip
        return State("lost", th, thd)

    @property
    def contact_label(self) -> str:
        if self.contact == "contact":
            return "flat" if self.seg in FLAT_SEGMENTS else "rounded"
        return self.contact

    def normal_force(self) -> float:
        """Normal force on the ball under the last applied torque; 0 off the beam."""
        if self.contact != "contact":
            return 0.0
        thdd, _ = self.dyn.accel(self.seg, self.th, self.thd, self.s, self.sd, self.tau)
        return self.dyn.normal_force(self.seg, self.th, self.thd, self.s, self.sd, thdd)

    def energy(self) -> float:
        """Total mechanical energy of the model (co-energy plus potential), J."""
        if self.contact == "contact":
            return self.dyn.contact_energy(self.seg, self.th, self.thd, self.s, self.sd)
        if self.contact == "flight":
            d = self.dyn
            return d.flight_energy(self.th, self.thd, self.bx, self.by, self.bvx, self.bvy, self.w)
        return 0.5 * self.params.I1 * self.thd**2

    def angular_momentum(self) -> float:
        """Angular momentum of ball + beam about the pivot, kg m^2/s."""
        p = self.params
        st = self.state
        if st.contact == "lost":
            return p.I1 * self.thd
        return p.I1 * self.thd + p.m2 * (st.x * st.y_dot - st.y * st.x_dot) + p.I2 * st.spin

    # -- stepping -------------------------------------------------------------------------
    def step(self, tau: float, dt: float) -> State:
        """Advance exactly ``dt`` seconds with motor torque ``tau`` (clipped to the limit)."""
        self.advance(tau, dt)
        return self.state

    def advance(self, tau: float, dt: float) -> None:
        """:meth:`step` without building the state it returns (the simulated rig's hot
        path reads the beam every tick and the ball only at camera frames)."""
        if not 0.0 < dt < math.inf:
            raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
        if not -math.inf < tau < math.inf:
            raise ValueError(f"tau: must be a finite torque in N m, got {tau!r}")
        lim = self._torque_limit
        self.tau = tau = float(min(max(tau, -lim), lim))
        self._state = None
        t_end = self.t + dt
        if dt <= self.max_step and self.contact == "contact":
            # the common case: one sub-step in contact; events fall back to the loop
            done = self._advance_contact(tau, dt, True)
            if done == dt:
                self.t = t_end
                return
            self.t += done
            remaining, events = dt - done, 1
        else:
            remaining, events = dt, 0
        while remaining > 1e-12:
            h = min(remaining, self.max_step)
            if self.contact == "contact":
                done = self._advance_contact(tau, h, events < _MAX_EVENTS_PER_STEP)
            elif self.contact == "flight":
                done = self._advance_flight(tau, h)
            else:
                self.th, self.thd = self.dyn.free_beam(self.th, self.thd, tau, h)
                done = h
            if done < h:
                events += 1
            remaining -= done
            self.t += done
        self.t = t_end

    def _rk4(self, seg: int, y: tuple[float, float, float, float], tau: float, h: float):
        return self._rk4s[seg](*y, tau, h)

    def _normal(self, seg: int, y: tuple[float, float, float, float], tau: float) -> float:
        return self._normals[seg](*y, tau)

    def _advance_contact(self, tau: float, h: float, events_allowed: bool) -> float:
        """Integrate up to ``h`` on the current segment; stop at the first event."""
        seg = self.seg
        y0 = (self.th, self.thd, self.s, self.sd)
        y1 = self._rk4s[seg](*y0, tau, h)
        lo, hi = self._bounds[seg], self._bounds[seg + 1]
        s1 = y1[2]
        if not events_allowed or (
            lo <= s1 <= hi and (self._bilateral or self._normals[seg](*y1, tau) >= 0.0)
        ):
            self.th, self.thd, self.s, self.sd = y1
            return h
        found: list[tuple[float, str]] = []
        if s1 > hi:
            found.append((self._locate(lambda y: hi - y[2], y0, seg, tau, h), "up"))
        elif s1 < lo:
            found.append((self._locate(lambda y: y[2] - lo, y0, seg, tau, h), "down"))
        if not self._bilateral and self._normal(seg, y1, tau) < 0:
            found.append(
                (self._locate(lambda y: self._normal(seg, y, tau), y0, seg, tau, h), "lift")
            )
        if not found:
            self.th, self.thd, self.s, self.sd = y1
            return h
        h_event, kind = min(found)
        self.th, self.thd, self.s, self.sd = self._rk4(seg, y0, tau, h_event) if h_event else y0
        t_event = self.t + h_event
        if kind == "lift":
            self._lift_off(t_event)
        else:
            self._cross_edge(kind == "up", t_event)
        return h_event

    def _locate(self, g: Callable, y0: tuple, seg: int, tau: float, h: float) -> float:
        """Earliest sub-step length in ``(0, h]`` at which ``g`` of the RK4 state is zero."""
        if g(y0) <= 0.0:
            return 0.0

        def along(hh: float) -> float:
            return g(self._rk4(seg, y0, tau, hh))

        return brentq(along, 0.0, h, xtol=1e-15, rtol=1e-15)

    def _cross_edge(self, upward: bool, t: float) -> None:
        old = self.contact_label
        bounds, seg = self.path.bounds, self.seg
        self.s = bounds[seg + 1] if upward else bounds[seg]
        seg = seg + 1 if upward else seg - 1
        if seg == 4:
            seg, self.s = 0, 0.0
        elif seg == -1:
            seg, self.s = 3, self.path.perimeter
        self.seg = seg
        self.events.append(Event(t, "edge", old, self.contact_label, {"segment": float(seg)}))

    def _lift_off(self, t: float) -> None:
        x, y, vx, vy, w = self.dyn.ball_world(self.seg, self.th, self.thd, self.s, self.sd)
        old = self.contact_label
        self.contact = "flight"
        self.bx, self.by, self.bvx, self.bvy, self.w = x, y, vx, vy, w
        self._departing = True
        self.events.append(Event(t, "liftoff", old, "flight", {"x": x, "y": y, "vx": vx, "vy": vy}))

    # -- flight ---------------------------------------------------------------------------
    def _gap(self, th: float, x: float, y: float) -> float:
        c, s = math.cos(th), math.sin(th)
        return self.path.core_distance(c * x + s * y, -s * x + c * y)

    def _flight_at(self, tau: float, hh: float) -> tuple[float, float, float, float]:
        th, thd = self.dyn.free_beam(self.th, self.thd, tau, hh)
        g = self.params.g
        return th, thd, self.bx + self.bvx * hh, self.by + self.bvy * hh - 0.5 * g * hh * hh

    def _advance_flight(self, tau: float, h: float) -> float:
        def gap(hh: float) -> float:
            th, _, x, y = self._flight_at(tau, hh)
            return self._gap(th, x, y)

        found: list[tuple[float, str]] = []
        g0 = gap(0.0)
        if self._departing and g0 > 1e-9:
            self._departing = False
        if not self._departing:
            for a, b in ((0.0, 0.5 * h), (0.5 * h, h)):
                if gap(b) < 0.0:
                    found.append((brentq(gap, a, b, xtol=1e-15) if gap(a) > 0 else a, "impact"))
                    break
        depth = self.params.lost_depth

        def height(hh: float) -> float:
            return self._flight_at(tau, hh)[3] + depth

        if height(h) < 0.0:
            found.append((brentq(height, 0.0, h, xtol=1e-15) if height(0.0) > 0 else 0.0, "lost"))
        if not found:
            self._commit_flight(tau, h)
            return h
        h_event, kind = min(found)
        self._commit_flight(tau, h_event)
        if kind == "lost":
            self.contact = "lost"
            self.events.append(Event(self.t + h_event, "lost", "flight", "lost", {"x": self.bx}))
        else:
            self._impact(self.t + h_event)
        return h_event

    def _commit_flight(self, tau: float, hh: float) -> None:
        self.th, self.thd, self.bx, self.by = self._flight_at(tau, hh)
        self.bvy -= self.params.g * hh

    def _impact(self, t: float) -> None:
        """Impulsive contact: angular momentum about the pivot kept, rolling restored."""
        p = self.params
        th, thd, x, y, vx, vy, w = self.th, self.thd, self.bx, self.by, self.bvx, self.bvy, self.w
        c, sn = math.cos(th), math.sin(th)
        seg, s, _ = self.path.closest(c * x + sn * y, -sn * x + c * y)
        px, py, tbx, tby, _ = self.path.frame(seg, s)
        # snap the centre onto the path; tangent and normal in the world frame
        x, y = c * px - sn * py, sn * px + c * py
        tx, ty = c * tbx - sn * tby, sn * tbx + c * tby
        nx, ny = ty, -tx
        qx, qy = x - p.r2 * nx, y - p.r2 * ny
        qn, qt = qx * ny - qy * nx, qx * ty - qy * tx
        ct = x * ty - y * tx
        rr = p.rr
        v_n = vx * nx + vy * ny - thd * qn  # relative normal velocity, < 0 approaching
        v_t = vx * tx + vy * ty

        def solve(e: float) -> tuple[float, float]:
            a11, a12 = 1 / p.m2 + qn * qn / p.I1, qt * qn / p.I1
            a21 = -(rr - ct) * qn / p.I1
            a22 = 1 / p.m2 - (rr - ct) * qt / p.I1 + rr * p.r2 / p.I2
            r1 = -(1 + e) * v_n
            r2 = -(v_t + (rr - ct) * thd - rr * w)
            det = a11 * a22 - a12 * a21
            return (r1 * a22 - a12 * r2) / det, (a11 * r2 - a21 * r1) / det

        bounce = p.restitution * -v_n > p.bounce_speed
        Pn, Pt = solve(p.restitution if bounce else 0.0)
        vx += (Pn * nx + Pt * tx) / p.m2
        vy += (Pn * ny + Pt * ty) / p.m2
        w -= p.r2 * Pt / p.I2
        thd -= (Pn * qn + Pt * qt) / p.I1
        self.thd = thd
        detail = {"normal_speed": -v_n, "impulse": Pn, "x": x, "y": y}
        if bounce:
            self.bx, self.by, self.bvx, self.bvy, self.w = x, y, vx, vy, w
            self._departing = True
            self.events.append(Event(t, "bounce", "flight", "flight", detail))
            return
        self.contact, self.seg, self.s = "contact", seg, s
        self.sd = (vx + thd * y) * tx + (vy - thd * x) * ty
        self.events.append(Event(t, "impact", "flight", self.contact_label, detail))
