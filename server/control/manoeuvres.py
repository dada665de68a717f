"""The modes beyond flat balancing, by name, for the supervisor.

The throw is planned on the model (about 50 ms of computing: :func:`server.commands.prepare`
does it before a command reaches the loop, so the loop never waits for it) and runs with the
delay-compensating :class:`~server.control.model_predictor.ModelPredictor` as its estimator
(it needs the ball's velocity through lift-off, flight and impact, which the raw camera
measurement in the supervisor's :class:`Estimate` does not give).

The throw's and the revolve's plans hold for the 200 Hz loop only (the throw is planned on
the web side, which does not know the loop's rate, by simulating its tracking law at 5 ms
ticks; the revolve's shipped plans are tracked with gains per 5 ms tick):
:func:`check_rate` refuses them at another rate (the exercise runs; requesting them says
why). Rounded-end balancing is designed at
the loop's period, whatever it is.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

from server.control.behaviour import Action, Behaviour, Estimate
from server.control.model_predictor import ModelPredictor
from server.control.modes import Mode
from server.control.onto_end import OntoEndBehaviour
from server.control.revolve import RevolveBehaviour
from server.control.round_balance import TIP_CONTROLLER, RoundBalanceBehaviour
from server.control.throw import ThrowBehaviour, ThrowPlan, ThrowPlanner
from server.control.timing import LOOP_PERIOD
from server.control.tip_entry import TipEntry
from server.control.turn_tracker import TrackerFamily
from sim.params import Params
from sim.sensors import Frame
from sim.state import State

#: Release and landing points of a throw request that names neither, m (section 7.4's demo).
DEFAULT_RELEASE, DEFAULT_TARGET = -0.05, 0.05
#: The modes whose plans are made for the loop period LOOP_PERIOD only.
PLANNED_MODES = ("throw", "revolve")


def rate_refusal(modes: Iterable[str], period: float) -> str:
    """Why the planned manoeuvres among ``modes`` cannot run at the loop's ``period`` (s),
    naming ``rate_hz`` and its one allowed value; "" if they can (or there are none)."""
    planned = [m for m in PLANNED_MODES if m in modes]
    if not planned or abs(period - LOOP_PERIOD) <= 1e-9:
        return ""
    names = " and ".join(planned)
    return (
        f"rate_hz: {names} {'are' if len(planned) > 1 else 'is'} planned for the "
        f"{1 / LOOP_PERIOD:g} Hz loop only; this loop runs at {1 / period:g} Hz (run the lab "
        f"at rate_hz = {1 / LOOP_PERIOD:g} for {names})"
    )


def check_rate(mode: str, period: float) -> None:
    """Raise ValueError with :func:`rate_refusal`'s reason if ``mode`` cannot run."""
    refusal = rate_refusal([mode], period)
    if refusal:
        raise ValueError(refusal)


def throw_key(release: float | None, target: float | None) -> tuple[float, float]:
    """The (release, target) a throw request means, with the defaults filled in."""
    return (
        DEFAULT_RELEASE if release is None else release,
        DEFAULT_TARGET if target is None else target,
    )


class PredictedThrow:
    """A :class:`ThrowBehaviour` fed by a model predictor started from the measured ball."""

    def __init__(
        self, params: Params, release: float, target: float, plan: ThrowPlan | None = None
    ) -> None:
        self.plan = plan or ThrowPlanner(params).plan(release, target)
        self.throw = ThrowBehaviour(self.plan, params)
        self.predictor = ModelPredictor(params, LOOP_PERIOD)
        self.tau = 0.0
        self.limit = params.torque_limit

    def start(self, est: Estimate) -> None:
        d = est.d_measured if math.isfinite(est.d_measured) else 0.0
        x0 = State("flat", est.theta, est.theta_dot, d=d, d_dot=0.0)
        self.predictor.start(x0, est.t)
        self.throw.start(self._predict(est))

    def _predict(self, est: Estimate) -> Estimate:
        frame = None
        if est.frame_seq >= 0:
            frame = Frame(est.frame_seq, est.t_capture, est.t, est.ball_found, est.x, est.y)
        return self.predictor.update(
            est.t, est.theta, est.theta_dot, frame, self.tau, est.frame_period
        )

    def state_estimate(self) -> State | None:
        """The model predictor's state now, through lift-off, flight and the catch (the
        twin starts from it)."""
        return self.predictor.state()

    def update(self, est: Estimate, dt: float) -> Action:
        action = self.throw.update(self._predict(est), dt)
        tau = (action.torque or 0.0) + action.torque_ff
        self.tau = min(max(tau, -self.limit), self.limit)
        self.predictor.applied(self.tau)
        return action


def manoeuvre_factories(
    params: Params, period: float, revolve: TrackerFamily | Exception | None = None
) -> dict[Mode, Callable[..., Behaviour]]:
    """Factories for the manoeuvres (keyword arguments of a mode request pass through).

    ``period``: the loop's, s (requesting the throw or the revolve at any but
    :data:`~server.control.timing.LOOP_PERIOD` raises ``ValueError``: :func:`check_rate`).
    ``revolve``: the revolve's trackers, or why there are none (requesting the revolve
    then raises ``ValueError`` with that reason).

    ``balance_round`` balances at once with the beam upright and the ball on the tip of
    the right end (a preset whose initial mode is ``balance_round`` starts the simulated
    ball there); from a beam away from upright it presents the tip first and waits for
    the ball (:class:`~server.control.tip_entry.TipEntry`); requested from ``balance``
    (``entered_from="balance"``) it carries the ball from the face onto the tip
    (:class:`~server.control.onto_end.OntoEndBehaviour`); ``revolve`` ends
    balancing on the other face, where it stays until another mode is requested
    (``balance`` then balances that face: the supervisor's face frame).
    """

    def throw(
        release: float = DEFAULT_RELEASE,
        target: float = DEFAULT_TARGET,
        plan: ThrowPlan | None = None,
        **_: float,
    ) -> Behaviour:
        check_rate("throw", period)
        return PredictedThrow(params, release, target, plan)

    def revolve_(target: float = 0.05, **_: float) -> Behaviour:
        check_rate("revolve", period)
        if not isinstance(revolve, TrackerFamily):
            raise ValueError(f"{revolve or 'revolve: the preset has no plan for the turn'}")
        return RevolveBehaviour(params, final_d=target, family=revolve)

    def round_balance(controller: str = "", entered_from: str = "", **_: float) -> Behaviour:
        if entered_from == "balance":  # the ball on the face: carry it onto the tip first
            return OntoEndBehaviour(params, controller or "lqr", period=period)
        return TipEntry(RoundBalanceBehaviour(params, controller or TIP_CONTROLLER, period=period))

    return {Mode.THROW: throw, Mode.REVOLVE: revolve_, Mode.BALANCE_ROUND: round_balance}
