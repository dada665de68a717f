"""Both models' equations of motion against an independent sympy Euler-Lagrange derivation.

The energies are written here from the kinematics, not taken from ``sim.model``:

- ``"exact"``: the ball centre ``p(s)`` on each segment of the stadium (the table in
  :mod:`sim.geometry`) turned into the world frame; the ball's spin follows from the
  no-slip condition at the contact point, ``rr`` from the centre along the inward normal;
  ``b2`` damps the spin relative to the beam.
- ``"thesis"``: (5.3)-(5.7) for the top face and (5.15)-(5.19) for the right end as
  printed; the bottom face and the left end are the same rig turned by pi (theta -> theta
  + pi, and d -> -d on the face).

``Dynamics.accel`` must agree at random states on every segment to 1e-9 relative.
"""

import random

import numpy as np
import pytest
import sympy as sp

from sim import Params
from sim.model import Dynamics

P = Params.thesis().replace(b1=2.0e-3, b2=5.0e-5)
th, s, thd, sd, tau = sp.symbols("theta s theta_dot s_dot tau", real=True)
m2, I1, I2, g, b1, b2, r1, r2, d1 = sp.symbols("m2 I1 I2 g b1 b2 r1 r2 d1", positive=True)
R = r1 + r2


def rot(a):
    return sp.Matrix([[sp.cos(a), -sp.sin(a)], [sp.sin(a), sp.cos(a)]])


def J(v):
    return sp.Matrix([-v[1], v[0]])


def d_dt(expr, coords, rates):
    (q1, q2), (r1_, r2_) = coords, rates
    return sp.diff(expr, q1) * r1_ + sp.diff(expr, q2) * r2_


def euler_lagrange(T, V, D, coords, rates):
    """``q''`` of ``d/dt dL/dq' - dL/dq + dD/dq' = (tau, 0)`` as a lambdified function."""
    L = T - V
    qd = sp.Matrix(rates)
    M = sp.hessian(T, rates)
    rhs = []
    for i, (q, r) in enumerate(zip(coords, rates, strict=True)):
        dLdr = sp.diff(L, r)
        mixed = sum(sp.diff(dLdr, qq) * qqd for qq, qqd in zip(coords, qd, strict=True))
        rhs.append((tau if i == 0 else 0) - sp.diff(D, r) + sp.diff(L, q) - mixed)
    args = (*coords, *rates, tau, m2, I1, I2, g, b1, b2, r1, r2, d1)
    fM = sp.lambdify(args, M, "numpy")
    fr = sp.lambdify(args, sp.Matrix(rhs), "numpy")

    def accel(*values):
        return np.linalg.solve(np.array(fM(*values), float), np.array(fr(*values), float)[:, 0])

    return accel


def exact_energies(seg: int, rr):
    """T, V, D of the exact model on one segment in (theta, s)."""
    bounds = [0, d1, d1 + sp.pi * R, 2 * d1 + sp.pi * R]
    u = s - bounds[seg]
    if seg == 0:
        p = sp.Matrix([d1 / 2 - u, R])
    elif seg == 2:
        p = sp.Matrix([-d1 / 2 + u, -R])
    else:
        beta = (sp.pi / 2 if seg == 1 else -sp.pi / 2) + u / R
        cx = -d1 / 2 if seg == 1 else d1 / 2
        p = sp.Matrix([cx + R * sp.cos(beta), R * sp.sin(beta)])
    t = sp.diff(p, s)
    n = sp.Matrix([t[1], -t[0]])  # outward normal of the counter-clockwise path
    r_w = rot(th) * p
    v = d_dt(r_w, (th, s), (thd, sd))
    contact = rot(th) * (p - rr * n)
    w = sp.Symbol("w")
    # no slip: the ball's material point at the contact moves with the beam's
    slip = v + w * J(contact - r_w) - thd * J(contact)
    spin = sp.solve(slip.dot(rot(th) * t), w)[0]
    T = I1 * thd**2 / 2 + m2 * v.dot(v) / 2 + I2 * spin**2 / 2
    V = m2 * g * r_w[1]
    D = b1 * thd**2 / 2 + b2 * (spin - thd) ** 2 / 2
    return T, V, D


def thesis_energies(seg: int):
    """T, V, D as printed, in the thesis's own coordinates (theta, d) or (theta, alpha)."""
    q, qd = sp.symbols("q q_dot", real=True)
    turned = seg in (1, 2)
    a = th + sp.pi if turned else th
    if seg in (0, 2):
        d, dd = (-q, -qd) if turned else (q, qd)
        phi_dot = dd / r2 + thd  # (5.4) differentiated
        T = I1 * thd**2 / 2 + m2 * (d**2 * thd**2 + dd**2) / 2 + I2 * (thd + phi_dot) ** 2 / 2
        V = m2 * g * (d * sp.sin(a) + R * sp.cos(a))  # (5.5), (5.6)
    else:
        x1, y1 = d1 / 2 * sp.cos(a), d1 / 2 * sp.sin(a)  # (5.15)
        x2, y2 = x1 + R * sp.cos(a + q), y1 + R * sp.sin(a + q)
        vx, vy = d_dt(x2, (th, q), (thd, qd)), d_dt(y2, (th, q), (thd, qd))
        phi_dot = thd + qd * r1 / r2  # (5.16) differentiated
        T = I1 * thd**2 / 2 + m2 * (vx**2 + vy**2) / 2 + I2 * (thd + phi_dot) ** 2 / 2
        V = m2 * g * y2  # (5.18)
    D = b1 * thd**2 / 2 + b2 * phi_dot**2 / 2  # (5.7), (5.19)
    return (T, V, D), (q, qd)


def _numbers(p: Params) -> tuple[float, ...]:
    return (p.m2, p.I1, p.I2, p.g, p.b1, p.b2, p.r1, p.r2, p.d1)


def _random_states(dyn: Dynamics, seg: int, n: int, seed: int):
    rng = random.Random(seed)
    lo, hi = dyn.path.bounds[seg], dyn.path.bounds[seg + 1]
    for _ in range(n):
        yield (
            rng.uniform(-np.pi, np.pi), rng.uniform(-10, 10),
            rng.uniform(lo, hi), rng.uniform(-1.0, 1.0), rng.uniform(-0.5, 0.5),
        )  # fmt: skip


def _close(ours: np.ndarray, ref: np.ndarray) -> None:
    assert np.all(np.abs(ours - ref) <= 1e-9 * np.abs(ref) + 1e-12), (ours, ref)


@pytest.mark.parametrize("seg", [0, 1, 2, 3])
@pytest.mark.parametrize("rolling_radius", [0.0, 0.008])
def test_exact_model_matches_sympy(seg: int, rolling_radius: float) -> None:
    params = P.replace(rolling_radius=rolling_radius)
    rr = sp.Float(params.rr) if rolling_radius else r2
    T, V, D = exact_energies(seg, rr)
    accel = euler_lagrange(T, V, D, (th, s), (thd, sd))
    dyn = Dynamics(params, "exact")
    for x in _random_states(dyn, seg, 25, seed=seg):
        ours = np.array(dyn.accel(seg, *x))
        _close(ours, accel(x[0], x[2], x[1], x[3], x[4], *_numbers(params)))


@pytest.mark.parametrize("seg", [0, 1, 2, 3])
def test_thesis_model_matches_sympy_of_the_printed_energies(seg: int) -> None:
    (T, V, D), (q, qd) = thesis_energies(seg)
    accel = euler_lagrange(T, V, D, (th, q), (thd, qd))
    dyn = Dynamics(P, "thesis")
    for x in _random_states(dyn, seg, 25, seed=10 + seg):
        q_val, qd_val = dyn.path.to_thesis(seg, x[2], x[3])
        slope = dyn.path.to_thesis(seg, 1.0, 1.0)[1]  # dq/ds on this segment
        thdd, sdd = dyn.accel(seg, *x)
        ref = accel(x[0], q_val, x[1], qd_val, x[4], *_numbers(P))
        _close(np.array([thdd, sdd * slope]), ref)


def test_energy_of_the_code_equals_the_derived_energy() -> None:
    """``contact_energy`` (used by the drift tests) is the derived T + V."""
    for model in ("exact", "thesis"):
        dyn = Dynamics(P, model)
        for seg in range(4):
            if model == "exact":
                T, V, _ = exact_energies(seg, r2)
                f = sp.lambdify((th, s, thd, sd, m2, I1, I2, g, b1, b2, r1, r2, d1), T + V)
                conv = lambda x: (x[0], x[2], x[1], x[3])  # noqa: E731
            else:
                (T, V, _), (q, qd) = thesis_energies(seg)
                f = sp.lambdify((th, q, thd, qd, m2, I1, I2, g, b1, b2, r1, r2, d1), T + V)

                def conv(x, seg=seg, dyn=dyn):
                    q_val, qd_val = dyn.path.to_thesis(seg, x[2], x[3])
                    return (x[0], q_val, x[1], qd_val)

            for x in _random_states(dyn, seg, 5, seed=20 + seg):
                ref = f(*conv(x), *_numbers(P))
                assert dyn.contact_energy(seg, *x[:4]) == pytest.approx(ref, rel=1e-12)


def _printed_minus_derived(seg: int):
    """(5.12) or (5.20): ``C q' + G`` as printed minus the same from the printed energies."""
    (T, V, D), (q, qd) = thesis_energies(seg)
    L, coords, rates = T - V, (th, q), (thd, qd)
    derived = []
    for c, r in zip(coords, rates, strict=True):
        dLdr = sp.diff(L, r)
        mixed = sum(sp.diff(dLdr, cc) * rr for cc, rr in zip(coords, rates, strict=True))
        derived.append(mixed - sp.diff(L, c) + sp.diff(D, r))
    if seg == 0:
        C = sp.Matrix([[b1 + b2 + 2 * m2 * qd, b2 / r2], [b2 / r2 - m2 * thd, b2 / r2**2]])
        G = sp.Matrix([m2 * g * q * sp.cos(th) - m2 * g * R * sp.sin(th), m2 * g * sp.sin(th)])
    else:
        k = m2 * R * d1 / 2 * sp.sin(q)
        C = sp.Matrix([[b1 + b2 - 2 * k * qd, b2 * r1 / r2 - k * qd],
                       [b2 * r1 / r2 + k * thd, b2 * r1**2 / r2**2]])  # fmt: skip
        G = sp.Matrix([m2 * g * d1 / 2 * sp.cos(th) + m2 * g * R * sp.cos(th + q),
                       m2 * g * R * sp.cos(th + q)])  # fmt: skip
    printed = C * sp.Matrix(rates) + G
    return [sp.simplify(sp.expand_trig(printed[i] - derived[i])) for i in range(2)], (q, qd)


def test_printed_C_of_5_12_does_not_follow_from_its_energies_but_5_20_does() -> None:
    (diff1, diff2), (d, dd) = _printed_minus_derived(0)
    # printed C11 = b1 + b2 + 2 m2 d', C21 = b2/r2 - m2 th': the energies give 2 m2 d d'
    # and -m2 d th' (both vanish at d = 0, so (5.14) is unaffected)
    assert sp.simplify(diff1 - 2 * m2 * dd * thd * (1 - d)) == 0
    assert sp.simplify(diff2 + m2 * thd**2 * (1 - d)) == 0
    assert _printed_minus_derived(3)[0] == [0, 0]
