"""Equations of motion of the ball and beam in contact, from a Lagrangian.

Both models are written in the generalized coordinates ``(theta, s)``: the beam angle
and the arc length of the ball centre along the stadium path of :mod:`sim.geometry`.
Their kinetic co-energy has the common form

    T = 1/2 I1 th'^2 + 1/2 m2 (P(s) th'^2 + 2 W(s) th' s' + s'^2) + 1/2 I2 (a th' + b s')^2

and the dissipation function ``D = 1/2 b1 th'^2 + 1/2 b2 (c th' + e s')^2``; the
potential energy is ``V = m2 g y_ball``. The Euler-Lagrange equations of that form are
solved here by hand (``M q'' = f``); ``tests/test_model_sympy.py`` derives them again
with sympy from the energies and compares.

``"exact"``: rolling without slip on the beam surface. ``P = |p|^2`` and
``W = p . n`` follow from the ball centre ``p(s)`` (beam frame, true offset ``R`` from
the pivot), the ball's absolute spin is ``th' + s'/rr`` (so ``a = 1, b = 1/rr``), and
``b2`` acts on the spin relative to the beam (``c = 0, e = 1/rr``). Velocity and energy
are continuous across the flat <-> rounded switches.

``"thesis"``: the energies exactly as printed in (5.3)-(5.7) and (5.15)-(5.19). On a
face the ball centre's velocity leaves out its offset ``R`` (``P = d^2``, ``W = 0``)
and the spin ``th' + phi'`` with ``phi = d/r2 + th`` counts the beam's rotation twice
(``a = 2``); on an end the centre's kinematics are exact but the spin is
``2 th' + alpha' r1/r2``. The bottom face and the left end follow by symmetry.
"""

from __future__ import annotations

import math

from sim.geometry import Stadium
from sim.params import Params

MODELS = ("exact", "thesis")


class Dynamics:
    """Accelerations, normal force and energy for one parameter set and model."""

    def __init__(self, params: Params, model: str = "exact") -> None:
        if model not in MODELS:
            raise ValueError(f"model: must be one of {', '.join(MODELS)}, got {model!r}")
        self.params = p = params
        self.model = model
        self.path = Stadium(p.d1, p.R)
        self.m2g = p.m2 * p.g
        rr = p.rr
        if model == "exact":
            spin = (1.0, 1.0 / rr, 0.0, 1.0 / rr)
            #: (a, b, c, e) per segment
            self.coef = (spin, spin, spin, spin)
        else:
            flat = (2.0, -1.0 / p.r2, 1.0, -1.0 / p.r2)
            k = p.r1 / (p.r2 * p.R)
            end = (2.0, k, 1.0, k)
            self.coef = (flat, end, flat, end)

    # -- contact ------------------------------------------------------------------------
    def accel(
        self, seg: int, th: float, thd: float, s: float, sd: float, tau: float
    ) -> tuple[float, float]:
        """``(theta_ddot, s_ddot)`` with the ball in contact on segment ``seg``."""
        p = self.params
        px, py, tx, ty, kappa = self.path.frame(seg, s)
        a, b, c, e = self.coef[seg]
        pt = px * tx + py * ty
        if self.model == "exact" or kappa:
            P = px * px + py * py
            W = px * ty - py * tx
            dP = 2.0 * pt
            dW = kappa * pt
        else:  # thesis, flat face: the centre at distance d, no offset
            P = px * px
            W = 0.0
            dP = 2.0 * px * tx
            dW = 0.0
        m2, I2 = p.m2, p.I2
        m11 = p.I1 + m2 * P + I2 * a * a
        m12 = m2 * W + I2 * a * b
        m22 = m2 + I2 * b * b
        cth, sth = math.cos(th), math.sin(th)
        rel = p.b2 * (c * thd + e * sd)
        f1 = tau - p.b1 * thd - c * rel - m2 * (dP * sd * thd + dW * sd * sd)
        f1 -= self.m2g * (cth * px - sth * py)
        f2 = -e * rel + 0.5 * m2 * dP * thd * thd - self.m2g * (sth * tx + cth * ty)
        det = m11 * m22 - m12 * m12
        return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det

    def normal_force(
        self, seg: int, th: float, thd: float, s: float, sd: float, thdd: float
    ) -> float:
        """Force of the beam on the ball along the outward normal, N (negative pulls)."""
        px, py, tx, ty, kappa = self.path.frame(seg, s)
        pt = px * tx + py * ty
        pn = px * ty - py * tx
        ny_world = math.sin(th) * ty - math.cos(th) * tx
        acc_n = -thdd * pt - thd * thd * pn - 2.0 * thd * sd - kappa * sd * sd
        return self.params.m2 * (acc_n + self.params.g * ny_world)

    def contact_energy(self, seg: int, th: float, thd: float, s: float, sd: float) -> float:
        """Kinetic co-energy plus potential energy of the model, J."""
        p = self.params
        px, py, tx, ty, kappa = self.path.frame(seg, s)
        a, b, _, _ = self.coef[seg]
        if self.model == "exact" or kappa:
            P, W = px * px + py * py, px * ty - py * tx
        else:
            P, W = px * px, 0.0
        T = 0.5 * p.I1 * thd * thd + 0.5 * p.m2 * (P * thd * thd + 2 * W * thd * sd + sd * sd)
        T += 0.5 * p.I2 * (a * thd + b * sd) ** 2
        return T + self.m2g * (math.sin(th) * px + math.cos(th) * py)

    def ball_world(
        self, seg: int, th: float, thd: float, s: float, sd: float
    ) -> tuple[float, float, float, float, float]:
        """Ball centre position, velocity and spin in the world frame at the pivot."""
        px, py, tx, ty, _ = self.path.frame(seg, s)
        c, sn = math.cos(th), math.sin(th)
        # beam-frame velocity: th' J p + s' t
        vbx = -thd * py + sd * tx
        vby = thd * px + sd * ty
        spin = thd + sd / self.params.rr
        return (
            c * px - sn * py,
            sn * px + c * py,
            c * vbx - sn * vby,
            sn * vbx + c * vby,
            spin,
        )

    # -- free beam (ball in flight or lost) ----------------------------------------------
    def free_beam(self, th: float, thd: float, tau: float, h: float) -> tuple[float, float]:
        """Exact solution of ``I1 th'' = tau - b1 th'`` over ``h`` seconds."""
        p = self.params
        if p.b1 == 0.0:
            return th + thd * h + 0.5 * tau / p.I1 * h * h, thd + tau / p.I1 * h
        w_inf = tau / p.b1
        k = p.b1 / p.I1
        decay = -math.expm1(-k * h)  # 1 - exp(-k h)
        return th + w_inf * h + (thd - w_inf) * decay / k, thd + (w_inf - thd) * decay

    def flight_energy(
        self, th: float, thd: float, x: float, y: float, vx: float, vy: float, w: float
    ) -> float:
        p = self.params
        return (
            0.5 * p.I1 * thd * thd
            + 0.5 * p.m2 * (vx * vx + vy * vy)
            + 0.5 * p.I2 * w * w
            + self.m2g * y
        )
