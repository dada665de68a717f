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

import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

from sim.geometry import Stadium
from sim.params import Params

MODELS = ("exact", "thesis")

#: ``(theta, theta_dot, s, s_dot, tau) -> (theta_ddot, s_ddot)`` on one segment.
AccelFn = Callable[[float, float, float, float, float], tuple[float, float]]


class SegmentConstants(NamedTuple):
    """Numbers of one segment's equations of motion: floats, or numpy arrays (sim.batch).

    Flat face: ``p = (x0 + tx s, -tx R)``, ``t = (tx, 0)``; ``m11 = m11c + m2 px^2``,
    ``m12 = m12c``. Rounded end: ``p = (cx + R cos(beta), R sin(beta))`` with
    ``beta = beta0 + s/R``; ``m11 = m11c + 2 m2 cx R cos(beta)``,
    ``m12 = m12c + m2 cx cos(beta)``. ``m22 = m2 + I2 b^2``; ``c, e`` of the dissipation.
    """

    x0: Any
    tx: Any
    cx: Any
    beta0: Any
    R: Any
    m11c: Any
    m12c: Any
    m22: Any
    c: Any
    e: Any
    b1: Any
    b2: Any
    m2: Any
    g: Any


def flat_accel(k: SegmentConstants, cos: Callable, sin: Callable) -> AccelFn:
    """``M q'' = f`` solved on a flat face: ``P = px^2 (+ R^2)``, ``P' = 2 px tx``, ``W' = 0``.

    The same code serves floats (``math``) and arrays (``numpy``).
    """
    x0, tx, m11c, m12, m22, c, e, b1, m2 = k.x0, k.tx, k.m11c, k.m12c, k.m22, k.c, k.e, k.b1, k.m2
    m2g = m2 * k.g
    py_m2g = -tx * k.R * m2g
    cb2, eb2 = c * k.b2, e * k.b2
    two_m2tx, m2tx, m2gtx, m12sq = 2.0 * m2 * tx, m2 * tx, m2g * tx, m12 * m12

    def accel(th, thd, s, sd, tau):
        px = x0 + tx * s
        m11 = m11c + m2 * px * px
        cth, sth = cos(th), sin(th)
        rel = c * thd + e * sd
        f1 = tau - b1 * thd - cb2 * rel - two_m2tx * px * sd * thd
        f1 = f1 - m2g * cth * px + py_m2g * sth
        f2 = -eb2 * rel + m2tx * px * thd * thd - m2gtx * sth
        det = m11 * m22 - m12sq
        return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det

    return accel


def end_accel(k: SegmentConstants, cos: Callable, sin: Callable) -> AccelFn:
    """``M q'' = f`` on a rounded end: ``p.t = -cx sin(beta)``, ``P' = 2 p.t``, ``W' = p.t/R``."""
    cx, beta0, R, m11c, m12c, m22, c, e, b1, m2 = (
        k.cx, k.beta0, k.R, k.m11c, k.m12c, k.m22, k.c, k.e, k.b1, k.m2,
    )  # fmt: skip
    inv_R, m2g = 1.0 / R, m2 * k.g
    two_m2cxR, m2cx = 2.0 * m2 * cx * R, m2 * cx
    cb2, eb2 = c * k.b2, e * k.b2

    def accel(th, thd, s, sd, tau):
        beta = beta0 + s * inv_R
        cb, sb = cos(beta), sin(beta)
        m11 = m11c + two_m2cxR * cb
        m12 = m12c + m2cx * cb
        pt = -cx * sb
        cth, sth = cos(th), sin(th)
        rel = c * thd + e * sd
        f1 = tau - b1 * thd - cb2 * rel - m2 * pt * sd * (2.0 * thd + inv_R * sd)
        f1 = f1 - m2g * (cth * (cx + R * cb) - sth * R * sb)
        f2 = -eb2 * rel + m2 * pt * thd * thd - m2g * (cth * cb - sth * sb)
        det = m11 * m22 - m12 * m12
        return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det

    return accel


def flat_normal(accel: AccelFn, k: SegmentConstants, cos: Callable, sin: Callable) -> AccelFn:
    """Normal force on a face: ``p.t = px tx``, ``p x t = R``, ``n_y = -cos(th) tx``."""
    x0, tx, R, m2, g = k.x0, k.tx, k.R, k.m2, k.g

    def normal(th, thd, s, sd, tau):
        thdd = accel(th, thd, s, sd, tau)[0]
        px = x0 + tx * s
        return m2 * (-tx * (thdd * px + g * cos(th)) - thd * (thd * R + 2.0 * sd))

    return normal


def end_normal(accel: AccelFn, k: SegmentConstants, cos: Callable, sin: Callable) -> AccelFn:
    """Normal force on an end: ``p x t = R + cx cos(beta)``, ``n_y = sin(th + beta)``."""
    cx, beta0, R, m2, g = k.cx, k.beta0, k.R, k.m2, k.g
    inv_R = 1.0 / R

    def normal(th, thd, s, sd, tau):
        thdd = accel(th, thd, s, sd, tau)[0]
        beta = beta0 + s * inv_R
        cb, sb = cos(beta), sin(beta)
        acc_n = thdd * cx * sb - thd * thd * (R + cx * cb) - sd * (2.0 * thd + inv_R * sd)
        return m2 * (acc_n + g * sin(th + beta))

    return normal


def rk4(acc: AccelFn, th, thd, s, sd, tau, h):
    """One classic Runge-Kutta 4 step of ``(th, s)'' = acc`` (floats or arrays)."""
    h2 = 0.5 * h
    a1, b1 = acc(th, thd, s, sd, tau)
    thd2, sd2 = thd + h2 * a1, sd + h2 * b1
    a2, b2 = acc(th + h2 * thd, thd2, s + h2 * sd, sd2, tau)
    thd3, sd3 = thd + h2 * a2, sd + h2 * b2
    a3, b3 = acc(th + h2 * thd2, thd3, s + h2 * sd2, sd3, tau)
    thd4, sd4 = thd + h * a3, sd + h * b3
    a4, b4 = acc(th + h * thd3, thd4, s + h * sd3, sd4, tau)
    h6 = h / 6.0
    return (
        th + h6 * (thd + 2.0 * (thd2 + thd3) + thd4),
        thd + h6 * (a1 + 2.0 * (a2 + a3) + a4),
        s + h6 * (sd + 2.0 * (sd2 + sd3) + sd4),
        sd + h6 * (b1 + 2.0 * (b2 + b3) + b4),
    )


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

    def constants(self, seg: int) -> SegmentConstants:
        """The numbers of one segment's equations of motion (see :class:`SegmentConstants`)."""
        p, path = self.params, self.path
        a, b, c, e = self.coef[seg]
        m2, I2, R = p.m2, p.I2, path.R
        m22 = m2 + I2 * b * b
        if seg in (0, 2):
            tx = -1.0 if seg == 0 else 1.0
            x0 = 0.5 * path.d1 if seg == 0 else -path.bounds[2] - 0.5 * path.d1
            offset = self.model == "exact"  # the thesis's face energy leaves out R
            m11c = p.I1 + I2 * a * a + (m2 * R * R if offset else 0.0)
            m12c = (m2 * R if offset else 0.0) + I2 * a * b
            return SegmentConstants(x0, tx, 0.0, 0.0, R, m11c, m12c, m22, c, e, p.b1, p.b2, m2, p.g)
        cx = -0.5 * path.d1 if seg == 1 else 0.5 * path.d1
        beta0 = (0.5 * math.pi if seg == 1 else -0.5 * math.pi) - path.bounds[seg] / R
        m11c = p.I1 + I2 * a * a + m2 * (cx * cx + R * R)
        m12c = m2 * R + I2 * a * b
        return SegmentConstants(0.0, 0.0, cx, beta0, R, m11c, m12c, m22, c, e, p.b1, p.b2, m2, p.g)

    def _make_accel(self, seg: int) -> AccelFn:
        make = flat_accel if seg in (0, 2) else end_accel
        return make(self.constants(seg), math.cos, math.sin)

    def _make_normal(self, seg: int) -> AccelFn:
        make = flat_normal if seg in (0, 2) else end_normal
        return make(self.seg_accel[seg], self.constants(seg), math.cos, math.sin)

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


@functools.lru_cache(maxsize=64)
def dynamics(params: Params, model: str = "exact") -> Dynamics:
    """The :class:`Dynamics` of ``params`` and ``model``, built once and shared (it is
    read-only): the loop builds plants, predictors and balancers on a mode request and a
    new b2, and each built its own closures again."""
    return Dynamics(params, model)
