"""Into rounded-end balancing from hold: present the end, wait for the ball, then balance.

The thesis placed the ball on the tip by hand, between barriers, with the beam upright.
:class:`TipEntry` does the same on any rig. Entered with the beam away from upright (from
hold, the beam level and the ball taken off), it turns the beam to present the right
end's tip (``present``, at the calibration's ramp rate), holds it there with the ball off
(``wait_ball``: the supervisor's ball-not-seen rule waits too, as there is no ball to
see), and starts :class:`~server.control.round_balance.RoundBalanceBehaviour` on the
first frame that shows the ball on the tip (``balance_round``). Entered with the beam
already upright (the rounded-end exercise starts with the ball on the tip), it balances
at once, as before.

The tip is at theta = pi/2 plus whole turns: a beam left at 2 pi by two revolves in one
direction is turned to 5 pi/2, not unwound, and the balancing sees the angle less those
turns.
"""

from __future__ import annotations

import math
from dataclasses import replace

from server.control.behaviour import Action, Estimate
from server.control.calibration_move import CalibrationMove
from server.control.round_balance import RoundBalanceBehaviour
from sim.state import State

#: Within this of upright the beam presents the tip: balancing may start, rad.
TIP_WINDOW = 0.05
#: A frame shows the ball on the tip when its alpha is within this, rad (2.7 mm along the
#: end's 27.3 mm radius: a hand's placement; the balancing starts from the ball's frame).
PLACE_WINDOW = 0.1
#: The prompt the page and the event log show while the beam waits for the ball.
PROMPT = "put the ball on the tip of the right end: balancing starts when the camera sees it"
#: The event when the camera first sees the ball placed on the tip.
SEEN = "the camera sees the ball on the tip: balancing"


def tip_angle(theta: float) -> float:
    """The upright angle (pi/2 plus whole turns, rad) nearest to ``theta``."""
    return 0.5 * math.pi + 2.0 * math.pi * round((theta - 0.5 * math.pi) / (2.0 * math.pi))


def on_tip(est: Estimate, tip: float) -> bool:
    """The newest frame shows the ball on the tip of the beam presented at ``tip``."""
    upright = abs(est.theta - tip) < TIP_WINDOW
    return upright and est.ball_found and abs(est.alpha_measured) < PLACE_WINDOW


class TipEntry:
    """``balance_round``'s behaviour: the entry steps, then ``balancer``'s."""

    def __init__(self, balancer: RoundBalanceBehaviour) -> None:
        self.balancer = balancer
        self.move = CalibrationMove()
        self.tip = 0.5 * math.pi
        self.phase = "balance_round"

    def start(self, est: Estimate) -> None:
        self.tip = tip_angle(est.theta)
        if abs(est.theta - self.tip) < TIP_WINDOW and (est.frame_seq < 0 or on_tip(est, self.tip)):
            # upright with the ball there (or no frame yet: the exercise's start)
            self._balance(est)
            return
        self.move.start(est)
        self.move.level = est.theta  # the ramp starts where the beam is
        self.move.turn_to(self.tip)
        self.phase = "present"

    def _balance(self, est: Estimate) -> None:
        self.balancer.start(self._turned(est))
        self.phase = "balance_round"

    def _turned(self, est: Estimate) -> Estimate:
        """``est`` with the whole turns taken off (the balancing is written at pi/2)."""
        turns = self.tip - 0.5 * math.pi
        return est if turns == 0.0 else replace(est, theta=est.theta - turns)

    def update(self, est: Estimate, dt: float) -> Action:
        if self.phase == "balance_round":
            action = self.balancer.update(self._turned(est), dt)
            turns = self.tip - 0.5 * math.pi
            if action.theta_ref is not None and turns != 0.0:
                action = replace(action, theta_ref=action.theta_ref + turns)
            return action
        if self.phase == "present":
            theta_ref = self.move.update(est, dt).theta_ref
            if theta_ref == self.tip and abs(est.theta - self.tip) < TIP_WINDOW:
                self.phase = "wait_ball"
                return Action(theta_ref=self.tip, phase=self.phase, ball_off=True, note=PROMPT)
            return Action(theta_ref=theta_ref, phase=self.phase, ball_off=True)
        if on_tip(est, self.tip):
            self._balance(est)
            return replace(self.update(est, dt), note=SEEN)
        return Action(theta_ref=self.tip, phase=self.phase, ball_off=True)

    def state_estimate(self) -> State | None:
        """The balancer's state with the whole turns put back (the twin starts from it);
        None while the tip is presented or waits for the ball (no ball on it to follow)."""
        st = self.balancer.state_estimate() if self.phase == "balance_round" else None
        turns = self.tip - 0.5 * math.pi
        return st if st is None or turns == 0.0 else replace(st, theta=st.theta + turns)
