"""Equations of motion of the ball and beam in contact, from a Lagrangian.

Both models are written in the generalized coordinates ``(theta, s)``: the beam angle
and the arc length of the ball centre along the stadium path of :mod:`sim.geometry`.
Their kinetic co-energy has the common form

    T = 1/2 I1 th'^2 + 1/2 m2 (P(s) th'^2 + 2 W(s) th' s' + s'^2) + 1/2 I2 (a th' + b s')^2

and the dissipation function ``D = 1/2 b1 th'^2 + 1/2 b2 (c th' + e s')^2``; the
potential energy is ``V = m2 g y_ball``. The Euler-Lagrange equations of that form,

    M = [[I1 + m2 P + I2 a^2, m2 W + I2 a b], [m2 W + I2 a b, m2 + I2 b^2]],
    f1 = tau - b1 th' - c b2 (c th' + e s') - m2 (P' s' th' + W' s'^2) - dV/dth,
    f2 = -e b2 (c th' + e s') + 1/2 m2 P' th'^2 - dV/ds,     M q'' = f,

are solved here by hand, specialised per segment for speed;
``tests/test_model_sympy.py`` derives them again with sympy from the energies and
compares.

``"exact"``: rolling without slip on the beam surface. ``P = |p|^2`` and
``W = p x t`` follow from the ball centre ``p(s)`` (beam frame, true offset ``R`` from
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
from collections.abc import Callable

from sim.geometry import Stadium
from sim.params import Params

MODELS = ("exact", "thesis")

#: ``(theta, theta_dot, s, s_dot, tau) -> (theta_ddot, s_ddot)`` on one segment.
AccelFn = Callable[[float, float, float, float, float], tuple[float, float]]


class Dynamics:
    """Accelerations, normal force and energy for one parameter set and model."""

    def __init__(self, params: Params, model: str = "exact") -> None:
        if model not in MODELS:
            raise ValueError(f"model: must be one of {', '.join(MODELS)}, got {model!r}")
        self.params = p = params
        self.model = model
        self.path = Stadium(p.d1, p.R)
        self.m2g = p.m2 * p.g
        self._inv_rr = 1.0 / p.rr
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
        #: the specialised ``accel`` of each segment (see :meth:`accel`)
        self.seg_accel: tuple[AccelFn, ...] = tuple(self._make_accel(seg) for seg in range(4))
        #: ``(theta, theta_dot, s, s_dot, tau) -> N`` per segment (see :meth:`normal_force`)
        self.seg_normal: tuple[AccelFn, ...] = tuple(self._make_normal(seg) for seg in range(4))

    def _make_accel(self, seg: int) -> AccelFn:
        """The Euler-Lagrange solution of one segment with its constants folded in."""
        p, path = self.params, self.path
        a, b, c, e = self.coef[seg]
        m2, I2, I1, b1, b2, m2g, R = p.m2, p.I2, p.I1, p.b1, p.b2, self.m2g, path.R
        m22 = m2 + I2 * b * b
        cos, sin = math.cos, math.sin
        if seg in (0, 2):
            # p = (x0 + tx s, -tx R), t = (tx, 0): P = px^2 (+ R^2 exact), W = R (exact)
            tx = -1.0 if seg == 0 else 1.0
            x0 = 0.5 * path.d1 if seg == 0 else -path.bounds[2] - 0.5 * path.d1
            py = -tx * R
            exact = self.model == "exact"
            m11c = I1 + I2 * a * a + (m2 * R * R if exact else 0.0)
            m12 = (m2 * R if exact else 0.0) + I2 * a * b
            m12sq = m12 * m12
            cb2, eb2 = c * b2, e * b2
            two_m2tx, m2tx, m2gtx = 2.0 * m2 * tx, m2 * tx, m2g * tx

            def accel_flat(th: float, thd: float, s: float, sd: float, tau: float):
                px = x0 + tx * s
                m11 = m11c + m2 * px * px
                cth, sth = cos(th), sin(th)
                rel = c * thd + e * sd
                f1 = tau - b1 * thd - cb2 * rel - two_m2tx * px * sd * thd
                f1 -= m2g * (cth * px - sth * py)
                f2 = -eb2 * rel + m2tx * px * thd * thd - m2gtx * sth
                det = m11 * m22 - m12sq
                return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det

            return accel_flat
        # rounded end: p = (cx + R cos beta, R sin beta), beta = beta0 + s/R, kappa = 1/R
        cx = -0.5 * path.d1 if seg == 1 else 0.5 * path.d1
        beta0 = (0.5 * math.pi if seg == 1 else -0.5 * math.pi) - path.bounds[seg] / R
        inv_R = 1.0 / R
        m11c = I1 + I2 * a * a + m2 * (cx * cx + R * R)
        two_m2cxR = 2.0 * m2 * cx * R
        m12c = m2 * R + I2 * a * b
        m2cx = m2 * cx
        cb2, eb2 = c * b2, e * b2

        def accel_end(th: float, thd: float, s: float, sd: float, tau: float):
            beta = beta0 + s * inv_R
            cb, sb = cos(beta), sin(beta)
            m11 = m11c + two_m2cxR * cb  # P = cx^2 + R^2 + 2 cx R cos(beta)
            m12 = m12c + m2cx * cb  # W = R + cx cos(beta)
            pt = -cx * sb  # p . t;  P' = 2 pt, W' = pt / R
            cth, sth = cos(th), sin(th)
            px, py = cx + R * cb, R * sb
            rel = c * thd + e * sd
            f1 = tau - b1 * thd - cb2 * rel - m2 * pt * sd * (2.0 * thd + inv_R * sd)
            f1 -= m2g * (cth * px - sth * py)
            f2 = -eb2 * rel + m2 * pt * thd * thd - m2g * (cth * cb - sth * sb)
            det = m11 * m22 - m12 * m12
            return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det

        return accel_end

    def _make_normal(self, seg: int) -> Callable[[float, float, float, float, float], float]:
        """The normal force under torque ``tau`` on one segment, specialised like accel."""
        accel, path = self.seg_accel[seg], self.path
        m2, g, R = self.params.m2, self.params.g, path.R
        cos, sin = math.cos, math.sin
        if seg in (0, 2):
            tx = -1.0 if seg == 0 else 1.0
            x0 = 0.5 * path.d1 if seg == 0 else -path.bounds[2] - 0.5 * path.d1

            def normal_flat(th: float, thd: float, s: float, sd: float, tau: float) -> float:
                thdd = accel(th, thd, s, sd, tau)[0]
                px = x0 + tx * s  # p.t = px tx, p x t = R, n_y = -cos(th) tx
                return m2 * (-tx * (thdd * px + g * cos(th)) - thd * (thd * R + 2.0 * sd))

            return normal_flat
        cx = -0.5 * path.d1 if seg == 1 else 0.5 * path.d1
        beta0 = (0.5 * math.pi if seg == 1 else -0.5 * math.pi) - path.bounds[seg] / R
        inv_R = 1.0 / R

        def normal_end(th: float, thd: float, s: float, sd: float, tau: float) -> float:
            thdd = accel(th, thd, s, sd, tau)[0]
            beta = beta0 + s * inv_R
            cb, sb = cos(beta), sin(beta)
            # p.t = -cx sin(beta), p x t = R + cx cos(beta), n_y = sin(th + beta)
            acc_n = thdd * cx * sb - thd * thd * (R + cx * cb) - sd * (2.0 * thd + inv_R * sd)
            return m2 * (acc_n + g * sin(th + beta))

        return normal_end

    # -- contact ------------------------------------------------------------------------
    def accel(
        self, seg: int, th: float, thd: float, s: float, sd: float, tau: float
    ) -> tuple[float, float]:
        """``(theta_ddot, s_ddot)`` with the ball in contact on segment ``seg``."""
        return self.seg_accel[seg](th, thd, s, sd, tau)

    def normal_force(
        self, seg: int, th: float, thd: float, s: float, sd: float, thdd: float
    ) -> float:
        """Force of the beam on the ball along the outward normal, N (negative pulls).

        From the ball centre's acceleration along the normal: with ``r = Rot(th) p(s)``,
        ``r'' . n = -th'' p.t - th'^2 p x t - 2 th' s' - kappa s'^2``, so
        ``N = m2 (r'' . n + g n_y)``; ``s''`` drops out because ``t . n = 0``.
        """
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
        if seg == 0 or seg == 2:  # the flat faces without the general frame
            tx = -1.0 if seg == 0 else 1.0
            px = (
                (0.5 * self.path.d1 - s)
                if seg == 0
                else (s - self.path.bounds[2] - 0.5 * self.path.d1)
            )
            py, ty = -tx * self.path.R, 0.0
        else:
            px, py, tx, ty, _ = self.path.frame(seg, s)
        c, sn = math.cos(th), math.sin(th)
        # beam-frame velocity: th' J p + s' t
        vbx = -thd * py + sd * tx
        vby = thd * px + sd * ty
        return (
            c * px - sn * py,
            sn * px + c * py,
            c * vbx - sn * vby,
            sn * vbx + c * vby,
            thd + sd * self._inv_rr,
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
