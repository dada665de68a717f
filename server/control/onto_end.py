"""From flat balancing onto the tip of the right rounded end (issue 16), then tip balancing.

:class:`OntoEndBehaviour` runs three phases on the supervisor's raw estimate with its own
:class:`~server.control.model_predictor.ModelPredictor` (it follows the ball across the
face/end edge): ``approach`` (the face LQR parks the ball :data:`CORNER_GAP` from the
right corner), ``carry`` (:class:`CarryTracker`: the beam turns from 0 to pi/2 on a fixed
profile while the ball stays at the top of the end's circle, ``psi = theta + alpha -
pi/2 = 0``, i.e. the ball's arc from the corner ``u = -theta R``), then ``balance_round``
(:class:`~server.control.round_balance.RoundBalanceBehaviour`) from the profile's end,
its filters started from the carry's estimate of the ball (alpha and its rate, with
:data:`HANDOVER_STD`), not from a stale frame at rest. In the carry the predictor's
alpha-beta step runs with :data:`CARRY_GAINS`, fast enough for the ball's unstable mode
on the end.

Why the beam does not turn slowly (``docs/manoeuvres.md``, "Onto the end"): with the
beam still, the ball's unstable mode on the end has no input near theta = 0.1 rad (its
modal input gain crosses zero there: fact 3 of the rounded end, and static LQR gains
blow up and change sign). Turning at 1-2 rad/s restores it at every angle (the
centrifugal field), but the beam must start from rest, so it crosses the singular
region once, fast: the profile ramps to :data:`CRUISE_RATE` in :data:`RAMP_UP` s with the
beam tracked alone (the ball, still on the face or just over the corner, is carried by
the beam's acceleration), and the ball's feedback (a time-varying LQR along ``u = -theta
R``, clipped to :data:`CARRY_FEEDBACK`) starts at :data:`FEEDBACK_FROM`. The torque is
clipped to keep the model's normal force above the revolve's margin
(:func:`~server.control.revolve.torque_bounds`). Everything is computed from the nominal
model at a fixed step, with no optimization and nothing on disk (:func:`carry_tracker`
keeps one per parameter set in memory: building it takes about 0.2 s).
"""

from __future__ import annotations

import math

import numpy as np

from server.control import designs
from server.control.behaviour import Action, Estimate
from server.control.discrete import dlqr, zoh
from server.control.face_balancer import FaceBalancer
from server.control.model_predictor import ModelPredictor
from server.control.path_linearization import linearize_at
from server.control.revolve import CORNER_GAP as PARK_GAP
from server.control.revolve import torque_bounds
from server.control.round_balance import ALPHA_LIMIT, CONTROLLERS, RoundBalanceBehaviour
from server.control.timing import LOOP_PERIOD
from sim import Params, Plant
from sim.model import dynamics
from sim.sensors import Frame
from sim.state import State

#: Where the approach parks the ball, m from the right corner (the carry holds the ball
#: from 0 to 2 mm there with the state known).
CORNER_GAP = 0.001
#: The approach first parks the ball where the revolve's does (the face LQR's lag lets a
#: ball at full set-point speed overshoot by 3 mm), then creeps on at CREEP_ACCEL, m/s^2.
CREEP_ACCEL = 0.005
#: The carry's beam rate between its ramps, rad/s, and the ramps' durations, s.
CRUISE_RATE, RAMP_UP, RAMP_DOWN = 2.0, 0.1, 0.6
#: Beam angle of the profile from which the ball's feedback acts, rad.
FEEDBACK_FROM = 0.1
#: A ball still this far on the face (m from the corner) when its feedback starts was
#: left behind (a push): the carry stops there, the beam at FEEDBACK_FROM and slow.
BEHIND = 0.001
#: Bryson maxima of the carry's LQR: theta, theta_dot (rad, rad/s), arc u, u_dot (m,
#: m/s), torque (N m).
CARRY_MAXIMA = (0.05, 1.0, 0.002, 0.02, 0.05)
#: Largest feedback torque of the carry, N m (a larger step throws the ball off).
CARRY_FEEDBACK = 0.1
#: The beam's tracking before the ball's feedback: angle and rate gains, 1/s^2 and 1/s.
BEAM_KP, BEAM_KD = 400.0, 40.0
#: The ball's reference moves from where the beam alone carried it onto the top of the
#: end's circle in this long, s.
BLEND = 0.15
#: The error of the carry's estimate of the ball when the tip balancing takes over, rms
#: alpha (rad) and alpha_dot (rad/s): 0.085 and 1.9 measured with the approach's gains
#: (8 seeds of the simulated rig), kept as a wide prior: with CARRY_GAINS the error is
#: 0.013 and 0.39 (20 seeds), and seeding with that changed nothing measured (held 96 %).
HANDOVER_STD = (0.08, 2.0)
#: The carry's gains of its ModelPredictor's alpha-beta step (position, rate per frame
#: period; the approach keeps the predictor's defaults, with which the face LQR parks the
#: ball). On the end the ball's unstable mode (15.7 rad/s with the identified b2) grows
#: 1.6 times a 30 ms frame: with the default rate gain 0.15 the estimate's rate was up to
#: 3.5 rad/s off the ball's, the carry's feedback drove the beam along the balanced family
#: (the ball on top of the circle, the beam as far off upright) and handed the ball over up
#: to 0.7 rad off the tip, now 0.02-0.32 rad (benchmarks/carry_handover.py, seeds 0-19 of
#: the simulated rig). Held 5 s (benchmarks/onto_end_success.py, 50 seeds): 36 % before,
#: 96 % for rate gains 0.25 to 0.45; the emulated rig, 8 seeds: 62 % before, 100 %.
CARRY_GAINS = (0.6, 0.3)
#: The carry starts from the top face up: the beam within this of level, rad.
LEVEL_TOL = 0.1


def beam_profile(t: float) -> tuple[float, float, float]:
    """The carry's beam ``(theta, theta_dot, theta_ddot)`` at ``t`` s: cosine ramps up to
    :data:`CRUISE_RATE` and back down, ending at rest at pi/2."""
    w, up, down = CRUISE_RATE, RAMP_UP, RAMP_DOWN
    cruise = (0.5 * math.pi - 0.5 * w * (up + down)) / w
    if t <= 0:
        return 0.0, 0.0, 0.0
    if t < up:
        x = math.pi * t / up
        th = 0.5 * w * (t - up / math.pi * math.sin(x))
        return th, 0.5 * w * (1 - math.cos(x)), 0.5 * w * math.pi / up * math.sin(x)
    th0 = 0.5 * w * up
    if t < up + cruise:
        return th0 + w * (t - up), w, 0.0
    tt = t - up - cruise
    if tt < down:
        x = math.pi * tt / down
        th = th0 + w * cruise + 0.5 * w * (tt + down / math.pi * math.sin(x))
        return th, 0.5 * w * (1 + math.cos(x)), -0.5 * w * math.pi / down * math.sin(x)
    return 0.5 * math.pi, 0.0, 0.0


def carry_duration() -> float:
    """How long the carry's profile takes, s."""
    return (
        RAMP_UP
        + RAMP_DOWN
        + (0.5 * math.pi - 0.5 * CRUISE_RATE * (RAMP_UP + RAMP_DOWN)) / (CRUISE_RATE)
    )


class CarryTracker:
    """The carry's torque law per loop tick ``k``: the reference ``(theta, theta_dot,
    theta_ddot, u, u_dot, torque)`` and a time-varying LQR (backward Riccati from the
    tip's stationary solution) along ``u = -theta R``.

    ``u`` is the ball's arc from the right corner (positive on the top face, negative
    round the end), in :mod:`sim.geometry`'s path coordinates.
    """

    def __init__(self, params: Params, period: float = LOOP_PERIOD) -> None:
        self.params = params
        self.dyn = dyn = dynamics(params)
        self.period = period
        q = np.diag([1 / m**2 for m in CARRY_MAXIMA[:4]])
        r = np.array([[1 / CARRY_MAXIMA[4] ** 2]])
        steps = round(carry_duration() / period) + 1
        beam = [beam_profile(k * period) for k in range(steps)]
        self.first = next(k for k, b in enumerate(beam) if b[0] >= FEEDBACK_FROM)
        # the ball's reference: first where the beam alone carries it from the corner gap
        # (the nominal plant, stepped as the loop does), then onto the top of the circle
        plant = Plant(params, max_step=1e-3)
        plant.reset(State("flat", 0.0, 0.0, d=0.5 * params.d1 - CORNER_GAP, d_dot=0.0))
        self.ref: list[tuple[float, ...]] = []
        for k in range(self.first):
            th, thd, thdd = beam[k]
            u = plant.s if plant.seg == 0 else plant.s - plant.path.perimeter
            tau = self._beam_alone(beam[k], plant.th, plant.thd, plant.seg, plant.s, plant.sd)
            self.ref.append((th, thd, thdd, u, plant.sd, tau))
            plant.step(tau, period)
        u0 = plant.s if plant.seg == 0 else plant.s - plant.path.perimeter
        # off the top of the circle (m, m/s), blended away with a cubic that keeps both
        lag = u0 + beam[self.first][0] * params.R
        lag_rate = plant.sd + beam[self.first][1] * params.R
        for k in range(self.first, steps):
            th, thd, thdd = beam[k]
            x = min((k - self.first) * period / BLEND, 1.0)
            off = lag * (2 * x**3 - 3 * x**2 + 1) + BLEND * lag_rate * (x**3 - 2 * x**2 + x)
            off_rate = lag * (6 * x**2 - 6 * x) / BLEND + lag_rate * (3 * x**2 - 4 * x + 1)
            u, ud = -th * params.R + off, -thd * params.R + off_rate
            seg, s = self.segment(u)
            self.ref.append((th, thd, thdd, u, ud, self.beam_torque(seg, th, thd, s, ud, thdd)))
        self.gains: list[np.ndarray] = [np.zeros(4)] * steps
        S = None
        for k in range(steps - 1, self.first - 1, -1):
            th, thd, _, u, ud, tau = self.ref[k]
            seg, s = self.segment(u)
            Phi, Gam = zoh(*linearize_at(dyn, seg, (th, thd, s, ud), tau), period)
            if S is None:
                S = dlqr(Phi, Gam, q, r)[1]
            K = np.linalg.solve(r + Gam.T @ S @ Gam, Gam.T @ S @ Phi)
            self.gains[k] = K[0]
            S = q + Phi.T @ S @ (Phi - Gam @ K)
            S = 0.5 * (S + S.T)

    def __getstate__(self) -> dict:
        """Pickled without its model (closures): the web side sends the tracker to the
        loop with a command, which takes its own shared model of the parameters."""
        return {k: v for k, v in self.__dict__.items() if k != "dyn"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, dyn=dynamics(state["params"]))

    @property
    def steps(self) -> int:
        return len(self.ref)

    def segment(self, u: float) -> tuple[int, float]:
        """The path's segment and arc length ``s`` of the arc ``u`` from the corner."""
        return (0, u) if u >= 0 else (3, self.dyn.path.perimeter + u)

    def beam_torque(
        self, seg: int, th: float, thd: float, s: float, sd: float, thdd: float
    ) -> float:
        """The torque that gives the beam ``thdd`` in this state (accel is affine in it)."""
        a0 = self.dyn.accel(seg, th, thd, s, sd, 0.0)[0]
        a1 = self.dyn.accel(seg, th, thd, s, sd, 1.0)[0]
        return (thdd - a0) / (a1 - a0)

    def _beam_alone(
        self, beam: tuple[float, ...], th: float, thd: float, seg: int, s: float, sd: float
    ) -> float:
        """The torque that tracks the profile's beam, whatever the ball does."""
        th_r, thd_r, thdd_r = beam
        thdd = thdd_r + BEAM_KP * (th_r - th) + BEAM_KD * (thd_r - thd)
        return self.beam_torque(seg, th, thd, s, sd, thdd)

    def torque(self, k: int, th: float, thd: float, seg: int, s: float, sd: float) -> float:
        """The carry's torque at tick ``k`` for the estimated state (seg 0 or 3), N m."""
        k = min(k, self.steps - 1)
        th_r, thd_r, _, u_r, ud_r, tau_r = self.ref[k]
        if k < self.first:  # the beam alone: the ball's mode has no input yet
            tau = self._beam_alone(self.ref[k][:3], th, thd, seg, s, sd)
        else:
            u = s if seg == 0 else s - self.dyn.path.perimeter
            e = np.array([th - th_r, thd - thd_r, u - u_r, sd - ud_r])
            fb = -float(self.gains[k] @ e)
            tau = tau_r + min(max(fb, -CARRY_FEEDBACK), CARRY_FEEDBACK)
        lo, hi = torque_bounds(self.dyn, seg, th, thd, s, sd, self.dyn.params.torque_limit)
        return min(max(tau, lo), hi)


def carry_tracker(params: Params, period: float = LOOP_PERIOD) -> CarryTracker:
    """The :class:`CarryTracker` of ``params`` at the loop's ``period`` (s), built once
    (:mod:`~server.control.designs`: 60 ms, made on the web side for a new b2)."""
    return designs.cached(("carry_tracker", params, period), lambda: CarryTracker(params, period))


class OntoEndBehaviour:
    """Approach the right corner, carry the ball onto the tip, balance it there with
    ``controller`` (one of :data:`~server.control.round_balance.CONTROLLERS`)."""

    #: Approach: within PARK_TOL (parked) then CREEP_TOL (at the corner) m of the set point
    #: and slower than APPROACH_SPEED (m/s) for CALM s; it fails after APPROACH_TIMEOUT s.
    PARK_TOL, CREEP_TOL, APPROACH_SPEED, CALM, APPROACH_TIMEOUT = 0.002, 0.0007, 0.005, 0.2, 10.0

    def __init__(
        self,
        params: Params,
        controller: str = "lqr",
        period: float = LOOP_PERIOD,
    ) -> None:
        if controller not in CONTROLLERS:
            raise ValueError(
                f"controller: must be one of {', '.join(CONTROLLERS)}, got {controller!r}"
            )
        self.params = params
        self.tip = RoundBalanceBehaviour(params, controller, period=period)
        self.tracker = carry_tracker(params, period)
        self.faces = (
            FaceBalancer(params, "top", ref_accel=0.1, period=period),
            FaceBalancer(params, "top", ref_accel=CREEP_ACCEL, period=period),
        )
        self.face = self.faces[0]
        self.predictor = ModelPredictor(params, period)
        self.approach_gains = (self.predictor.gain, self.predictor.rate_gain)
        half = 0.5 * params.d1
        self.park_d, self.corner_d = half - PARK_GAP, half - CORNER_GAP
        self.faces[0].design(self.park_d)  # now, not in the ticks that move to them
        self.faces[1].design(self.corner_d)
        self.phase, self.since, self.good_since, self.k, self.tau = "approach", 0.0, 0.0, 0, 0.0
        self.off_level = False
        self.over = False  # the ball went over the corner in the carry

    def start(self, est: Estimate) -> None:
        d = est.d_measured if math.isfinite(est.d_measured) else 0.0
        self.off_level = abs(math.remainder(est.theta, 2 * math.pi)) > LEVEL_TOL
        self.predictor.start(State("flat", est.theta, est.theta_dot, d=d, d_dot=0.0), est.t)
        self.predictor.gain, self.predictor.rate_gain = self.approach_gains
        self.face = self.faces[0]
        self.face.set_reference(self.park_d, ramp_from=d)
        self.face.reset()
        self.phase, self.since, self.good_since, self.k, self.tau = (
            "approach",
            est.t,
            math.nan,
            0,
            0.0,
        )

    def update(self, est: Estimate, dt: float) -> Action:
        if self.off_level:
            why = "the carry onto the end starts from the top face up, the beam level"
            return Action(torque=0.0, phase="approach", failed=why)
        if self.phase == "balance_round":
            return self.tip.update(est, dt)
        frame = None
        if est.frame_seq >= 0:
            frame = Frame(est.frame_seq, est.t_capture, est.t, est.ball_found, est.x, est.y)
        e = self.predictor.update(
            est.t, est.theta, est.theta_dot, frame, self.tau, est.frame_period
        )
        action = self._approach(e, dt) if self.phase == "approach" else self._carry(e, est)
        limit = self.params.torque_limit
        self.tau = min(max(action.torque or 0.0, -limit), limit)
        self.predictor.applied(self.tau)
        return action

    def _approach(self, e: Estimate, dt: float) -> Action:
        tau = self.face.torque(e, dt)
        goal = self.face.d_ref
        tol = self.PARK_TOL if self.face is self.faces[0] else self.CREEP_TOL
        near = abs(e.d - goal) < tol and abs(e.d_dot) < self.APPROACH_SPEED
        if not near:
            self.good_since = math.nan
        elif math.isnan(self.good_since):
            self.good_since = e.t
        if near and e.t - self.good_since >= self.CALM:
            if self.face is self.faces[0]:  # parked: creep on to the corner
                self.face = self.faces[1]
                self.face.set_reference(self.corner_d, ramp_from=e.d)
                self.face.reset()
                self.good_since = math.nan
            else:
                self.phase, self.since, self.k, self.over = "carry", e.t, 0, False
                self.predictor.gain, self.predictor.rate_gain = CARRY_GAINS
        elif e.t - self.since > self.APPROACH_TIMEOUT:
            return Action(torque=0.0, phase="approach", failed="approach timed out")
        return Action(torque=tau, d_ref=goal, phase="approach")

    def _carry(self, e: Estimate, raw: Estimate) -> Action:
        pl = self.predictor.plant
        if pl.contact != "contact" or pl.seg not in (0, 3):
            return Action(torque=0.0, phase="carry", failed="ball left the end in the carry")
        if pl.seg == 3 and abs(pl.state.alpha - (0.5 * math.pi - e.theta)) > ALPHA_LIMIT:
            return Action(torque=0.0, phase="carry", failed="ball fell off the end")
        k, self.k = self.k, self.k + 1
        self.over = self.over or pl.seg == 3
        if k >= self.tracker.first and pl.seg == 0 and pl.s > BEHIND:
            # the beam alone did not take the ball over the corner (stop while it is slow),
            # or the feedback lost it back onto the face (the beam ran off its profile)
            why = (
                "rolled back onto the face in the carry"
                if self.over
                else "did not go over the corner"
            )
            return Action(torque=0.0, phase="carry", failed=f"ball {why}")
        tau = self.tracker.torque(k, e.theta, e.theta_dot, pl.seg, pl.s, pl.sd)
        if k * self.tracker.period >= carry_duration():  # the profile's end: hand over
            # at once: held on by the carry's last gain, the ball swung further off (0.03
            # to 0.54 rad on the emulated rig in 0.3 s)
            self._hand_over(raw)
        return Action(torque=tau, phase="carry")

    def _hand_over(self, raw: Estimate) -> None:
        """Start the tip balancing from the carry's own estimate of the ball, now (the
        newest frame is 30-60 ms old and says nothing of the ball's rate)."""
        st = self.predictor.plant.state
        if st.contact == "rounded":
            cov = np.diag([s**2 for s in HANDOVER_STD])
            self.tip.start(raw, ball=(st.alpha, st.alpha_dot), ball_cov=cov)
        else:
            self.tip.start(raw)
        self.phase = "balance_round"
