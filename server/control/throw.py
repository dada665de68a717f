"""Throw (thesis section 7.4): approach, wind-up, launch, flight, catch, balance.

:class:`ThrowPlanner` computes the launch on the model (at the 5 ms ticks of the 200 Hz
loop, the one rate a throw runs at: ``manoeuvres.check_rate``): a piecewise-linear beam-angle
waveform (the thesis's ``create_FF_wav``: wind-up tilt away from the target, a fast
ramp that throws, a ramp back to level) whose launch amplitude is found by
simulating ``sim.Plant`` with the tracking law until lift-off and solving for the
amplitude that lands the ball's parabola on the target (``brentq``). The plan also
carries the predicted flight (parabola points, landing point and time) and the catch:
the beam moves down with the falling ball at ``catch_fraction`` of its vertical speed
at the landing point, so the impact's relative normal speed (restitution 0.2) is cut
and the ball does not bounce.

:class:`ThrowBehaviour` executes a plan with feedback: face balancing (LQR) for the
approach and after the catch; during the flight the landing point and time are
re-predicted every tick from the estimate, so the catch follows the ball actually
thrown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.optimize import brentq

from server.control.behaviour import Action, Estimate
from server.control.face_balancer import FaceBalancer
from server.control.ramp import Ramp
from server.control.timing import LOOP_PERIOD
from server.control.tracking import TrackingPD
from sim import Params, Plant

#: Largest |d| for release and target points, m (the ends start at d1/2 = 85 mm).
MAX_POINT = 0.07
#: Wind-up: a small tilt towards the target, reached after WIND_TIME and held until LAUNCH_AT.
WIND_ANGLE, WIND_TIME, LAUNCH_AT = 0.04, 0.08, 0.12
#: Launch ramp duration and the ramp back to the catch pose, s.
LAUNCH_TIME, RETURN_TIME = 0.03, 0.08
#: Beam speed at the catch as a fraction of the ball's speed, and the catch ramp, s. With
#: 0.7 the ball rolled at most 59 mm after touching down at ~48 mm (20 seeds through the
#: lab, benchmarks/throw_success.py); 0.6 let it roll to 74 mm, 0.4 to 83 mm, 0.9 to 62 mm
#: (the rounded end starts at 85 mm).
CATCH_FRACTION, CATCH_TIME = 0.7, 0.03
#: Acceleration of the approach's set point, m/s^2 (see ThrowBehaviour).
APPROACH_ACCEL = 0.5
#: Ticks fall on the waveform's breakpoints; it is read this much after a tick, s, so the
#: planner and the loop take the same segment whatever the rounding of their clocks (a
#: tick read on the earlier segment delays the launch by one tick and throws 25 mm long).
TICK_EPS = 1e-6


@dataclass(frozen=True)
class ThrowPlan:
    """A planned throw: the launch waveform and the predicted flight (SI units)."""

    release_d: float
    target_d: float
    waveform: Ramp  # beam-angle reference from the start of the wind-up, rad
    launch_amplitude: float  # beam angle at the end of the launch ramp, rad
    liftoff_time: float  # s after the start of the wind-up
    liftoff: tuple[float, float, float, float]  # ball x, y, vx, vy at lift-off
    landing_x: float  # where the parabola meets the level beam, m
    landing_time: float  # s after the start of the wind-up
    flight: list[tuple[float, float]]  # parabola points (x, y) for the 3D view
    catch_rate: float  # beam rate the catch reaches at landing, rad/s


def predict_landing(x: float, y: float, vx: float, vy: float, height: float, g: float):
    """``(dt, x_land, vy_land)`` of a ball at ``(x, y)`` meeting ``y = height``; None if never."""
    # height = y + vy t - g t^2 / 2, later root
    disc = vy * vy + 2 * g * (y - height)
    if disc < 0:
        return None
    t = (vy + math.sqrt(disc)) / g
    if t < 0:
        return None
    return t, x + vx * t, vy - g * t


class ThrowPlanner:
    """Plans throws on the model with parameters ``params`` (the nominal set)."""

    def __init__(self, params: Params | None = None) -> None:
        self.params = params or Params.thesis()
        self.tracking = TrackingPD()

    def waveform(self, direction: float, amplitude: float) -> Ramp:
        """The reference: wind-up tilt, then the launch ramp to ``-direction * amplitude``.

        The wind-up tilts the beam the way the launch will turn it (thesis: "so that
        d theta is negative" for a throw from the left): the ball starts rolling towards
        the target, which adds to the horizontal speed the launch gives it.
        """
        t1 = LAUNCH_AT + LAUNCH_TIME
        return Ramp(
            [0.0, WIND_TIME, LAUNCH_AT, t1, t1 + RETURN_TIME],
            [0.0, -direction * WIND_ANGLE, -direction * WIND_ANGLE, -direction * amplitude, 0.0],
        )

    def _liftoff(self, release_d: float, wave: Ramp):
        plant = Plant(
            self.params,
            x0={"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": release_d, "d_dot": 0.0},
        )
        for k in range(round(wave.times[-1] / LOOP_PERIOD)):
            ref, rate = wave(k * LOOP_PERIOD + TICK_EPS)
            st = plant.state
            plant.step(self.tracking.torque(ref, rate, st.theta, st.theta_dot), LOOP_PERIOD)
            for ev in plant.events:
                if ev.kind == "liftoff":
                    dd = ev.detail
                    return ev.t, (dd["x"], dd["y"], dd["vx"], dd["vy"])
        return None

    def _landing(self, release_d: float, direction: float, amplitude: float):
        found = self._liftoff(release_d, self.waveform(direction, amplitude))
        if found is None:
            return None
        t_lift, (x, y, vx, vy) = found
        hit = predict_landing(x, y, vx, vy, self.params.R, self.params.g)
        if hit is None:
            return None
        return t_lift, (x, y, vx, vy), hit

    def plan(self, release_d: float, target_d: float) -> ThrowPlan:
        """The throw from ``release_d`` to ``target_d`` (m on the top face)."""
        for name, value in (("release_d", release_d), ("target_d", target_d)):
            if not (math.isfinite(value) and abs(value) <= MAX_POINT):
                raise ValueError(
                    f"{name}: must be within [-{MAX_POINT:g}, {MAX_POINT:g}] m, got {value!r}"
                )
        if abs(release_d) < 0.02 or abs(target_d - release_d) < 0.02:
            raise ValueError(
                "release_d: must be at least 0.02 m from the pivot and from target_d, got "
                f"release_d={release_d!r}, target_d={target_d!r}"
            )
        direction = math.copysign(1.0, target_d - release_d)
        if direction * release_d > 0:
            raise ValueError(
                "target_d: a beam rotation throws the ball towards the pivot, so the target "
                f"must lie on the pivot's side of release_d; got release_d={release_d!r}, "
                f"target_d={target_d!r}"
            )

        def miss(amplitude: float) -> float:
            found = self._landing(release_d, direction, amplitude)
            if found is None:
                return -1.0  # no lift-off: counts as short
            return direction * (found[2][1] - target_d)

        lo, hi = 0.05, 1.2
        if miss(lo) > 0 or miss(hi) < 0:
            raise ValueError(
                f"target_d: {target_d!r} m is out of reach from release_d {release_d!r} m"
            )
        amplitude = brentq(miss, lo, hi, xtol=1e-5)
        t_lift, (x, y, vx, vy), (t_fly, x_land, vy_land) = self._landing(
            release_d, direction, amplitude
        )
        g = self.params.g
        flight = [
            (x + vx * t, y + vy * t - 0.5 * g * t * t) for t in (t_fly * i / 30 for i in range(31))
        ]
        return ThrowPlan(
            release_d=release_d,
            target_d=target_d,
            waveform=self.waveform(direction, amplitude),
            launch_amplitude=-direction * amplitude,
            liftoff_time=t_lift,
            liftoff=(x, y, vx, vy),
            landing_x=x_land,
            landing_time=t_lift + t_fly,
            flight=flight,
            catch_rate=CATCH_FRACTION * vy_land / x_land,
        )


class ThrowBehaviour:
    """Executes a :class:`ThrowPlan` with feedback; phases as in section 7.4."""

    SETTLE_TOL, SETTLE_SPEED, SETTLE_TIME = 0.0015, 0.005, 0.2
    DONE_TOL, DONE_TIME = 0.003, 0.5
    APPROACH_TIMEOUT, FLIGHT_TIMEOUT = 8.0, 1.0

    def __init__(self, plan: ThrowPlan, params: Params | None = None) -> None:
        self.plan = plan
        self.params = params or Params.thesis()
        self.tracking = TrackingPD()
        # The approach takes over a ball another controller holds near the release point:
        # its set point's rate ramps up (a step to 80 mm/s would be a 0.16 N m kick that
        # lifts the ball off for a few ms). After the catch the ball rolls at 0.3 m/s and
        # the set point starts at full rate.
        self.approach = FaceBalancer(self.params, "top", ref_accel=APPROACH_ACCEL)
        self.balancer = FaceBalancer(self.params, "top")
        self.approach.design(plan.release_d)  # now, not in the tick that starts the phase
        self.balancer.design(plan.target_d)

    def start(self, est: Estimate) -> None:
        self.phase = "approach"
        self.t0 = est.t
        self.t_phase = est.t
        self.still = 0.0
        self.approach.reset()
        d0 = est.d if math.isfinite(est.d) else 0.0
        self.approach.set_reference(self.plan.release_d, ramp_from=d0)
        self.catch_rate = self.plan.catch_rate

    def _enter(self, phase: str, t: float) -> None:
        self.phase, self.t_phase = phase, t
        self.still = 0.0

    def update(self, est: Estimate, dt: float) -> Action:
        if self.phase == "approach":
            return self._approach(est, dt)
        if self.phase in ("wind-up", "launch"):
            return self._launch(est)
        if self.phase in ("flight", "catch"):
            return self._flight(est, dt)
        return self._balance(est, dt)

    def _approach(self, est: Estimate, dt: float) -> Action:
        p = self.plan
        tau = self.approach.torque(est, dt)
        near = abs(est.d - p.release_d) < self.SETTLE_TOL and abs(est.d_dot) < self.SETTLE_SPEED
        self.still = self.still + dt if near else 0.0
        if self.still >= self.SETTLE_TIME:
            self._enter("wind-up", est.t)
        elif est.t - self.t_phase > self.APPROACH_TIMEOUT:
            return Action(torque=tau, phase=self.phase, failed="release point not reached")
        return Action(torque=tau, d_ref=p.release_d, phase="approach")

    def _launch(self, est: Estimate) -> Action:
        tw = est.t - self.t_phase + TICK_EPS
        if math.isnan(est.d) and math.isnan(est.alpha) and est.ball_found:
            self.t_launch = self.t_phase
            self._enter("flight", est.t)
            return self._flight(est, 0.0)
        if tw > self.plan.waveform.times[-1] + 0.1:
            return Action(torque=0.0, phase=self.phase, failed="the ball did not lift off")
        if tw >= LAUNCH_AT:
            self.phase = "launch"
        ref, rate = self.plan.waveform(tw)
        tau = self.tracking.torque(ref, rate, est.theta, est.theta_dot)
        return Action(torque=tau, theta_ref=ref, theta_dot_ref=rate, phase=self.phase)

    def _flight(self, est: Estimate, dt: float) -> Action:
        if math.isfinite(est.d):  # landed
            self._enter("balance", est.t)
            self.balancer.reset()
            self.balancer.set_reference(self.plan.target_d, ramp_from=est.d)
            return self._balance(est, dt)
        if est.t - self.t_phase > self.FLIGHT_TIMEOUT or not math.isfinite(est.x):
            return Action(torque=0.0, phase=self.phase, failed="the ball was not caught")
        hit = predict_landing(est.x, est.y, est.x_dot, est.y_dot, self.params.R, self.params.g)
        if hit is not None and abs(hit[1]) > 0.01:
            t_to, x_land, vy_land = hit
            self.catch_rate = CATCH_FRACTION * vy_land / x_land
        else:
            t_to = 0.0
        w = self.catch_rate
        lead = min(max(-t_to, -CATCH_TIME), 0.0)
        ref, rate = w * lead, (w if -CATCH_TIME < lead < 0.0 else 0.0)
        if t_to <= CATCH_TIME:
            self.phase = "catch"
        elif est.t - self.t_launch < self.plan.waveform.times[-1]:  # finish the launch ramp
            ref = min(ref, self.plan.waveform(est.t - self.t_launch + TICK_EPS)[0], key=abs)
        tau = self.tracking.torque(ref, rate, est.theta, est.theta_dot)
        return Action(torque=tau, theta_ref=ref, theta_dot_ref=rate, phase=self.phase)

    def _balance(self, est: Estimate, dt: float) -> Action:
        target = self.plan.target_d
        if not est.ball_found and est.ball_age > 0.3:
            return Action(torque=0.0, phase="balance", failed="ball lost after the catch")
        tau = self.balancer.torque(est, dt)
        near = abs(est.d - target) < self.DONE_TOL and abs(est.d_dot) < 2 * self.SETTLE_SPEED
        self.still = self.still + dt if near else 0.0
        return Action(torque=tau, d_ref=target, phase="balance", done=self.still >= self.DONE_TIME)
