"""How well *any* controller can hold the ball on the rounded end's tip: an LQG floor.

The rig measures the ball's angle ``alpha`` round the end with the camera (one frame
every ``frame_period`` s, reaching the loop ``latency`` s after exposure, position
noise ``noise`` m, i.e. ``noise / R`` rad) and the beam with the encoder (every 5 ms
tick, 16384 counts per turn). On the linearized tip model
(``sim.linearize("revolving")``, discretized at the loop's 5 ms) that is a linear
Gaussian problem with a classical information pattern, so the separation principle
holds: the controller minimising the time-averaged ``E[alpha^2] + rho E[tau^2]`` is the
LQR gain on the Kalman estimate (periodic: frames every ``frame_period``, delayed by a
line of past ``alpha`` in the state), and as ``rho -> 0`` its ``rms alpha`` is the
smallest any causal controller can reach with those measurements, at any torque.
:func:`tip_floor` computes it exactly by propagating the covariances of the estimate
and of the estimation error over the frame period.

Why it matters: the tuned ball friction ``b2`` puts a zero next to the unstable pole
in every channel, and the floor grows by a factor of about 50 (``docs/manoeuvres.md``).
The encoder takes part: the rolling ball pushes the beam back, so a fine enough encoder
and an exactly known torque would reveal the ball between frames; on the default plant
the floor therefore falls with the encoder's counts and rises with ``torque_noise``.
:func:`min_peak_alpha` measures the same near-cancellation without noise: how far the
ball must roll before any torque program brings it back to the tip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from server.control.discrete import dlqr, zoh
from server.control.timing import CAMERA_PERIOD, LOOP_PERIOD
from sim import Params, linearize
from sim.sensors import SensorSettings

#: Encoder counts per revolution of the default sensor model.
ENCODER_COUNTS = SensorSettings().encoder_counts
#: Default unknown white torque (N m rms per tick): tiny, it keeps the filter regular.
TORQUE_NOISE = 1e-6
#: Periods over which the covariances are propagated to reach their periodic steady state.
_PERIODS = 400


#: The outputs a floor can be computed for: their row in ``(theta, theta_dot, alpha,
#: alpha_dot)`` (``psi = theta - pi/2 + alpha``, the ball's world angle round the end).
OUTPUTS = {"alpha": (0.0, 0.0, 1.0, 0.0), "psi": (1.0, 0.0, 1.0, 0.0)}


@dataclass(frozen=True)
class TipFloor:
    """Stationary rms values of the LQG-optimal tip controller for ``output``.

    ``rho`` is the torque weight; ``error`` the rms error of the estimate of ``output``.
    """

    output: str
    rho: float
    rms: float  # of the output, rad
    alpha: float  # rad
    psi: float  # rad
    theta_dot: float  # rad/s
    torque: float  # N m
    error: float  # rad


def tip_floor(
    params: Params,
    noise: float = 0.00025,
    frame_period: float = CAMERA_PERIOD,
    latency: float = 0.03,
    rho: float = 1e-6,
    dt: float = LOOP_PERIOD,
    output: str = "alpha",
    encoder_counts: int = ENCODER_COUNTS,
    torque_noise: float = TORQUE_NOISE,
) -> TipFloor:
    """The LQG floor on the rms of ``output`` (``"alpha"`` or ``"psi"``) for the camera
    ``(noise m, frame_period s, latency s)``, the encoder's ``encoder_counts`` per turn
    (quantization as white noise) and an unknown white torque of ``torque_noise`` N m rms
    per tick (the motor's torque is known only that well; it also drives the plant).

    ``latency`` is rounded up to whole ticks of ``dt`` (the loop reads a frame at the
    first tick after it arrives) and ``frame_period`` to the nearest whole tick.
    """
    if not noise > 0:
        raise ValueError(f"noise: must be > 0 m, got {noise!r}")
    if not 0 <= latency <= 0.5:
        raise ValueError(f"latency: must be within [0, 0.5] s, got {latency!r}")
    if not dt <= frame_period <= 1.0:
        raise ValueError(f"frame_period: must be within [{dt:g}, 1] s, got {frame_period!r}")
    if not rho > 0:
        raise ValueError(f"rho: must be > 0, got {rho!r}")
    if not 16 <= encoder_counts <= 1 << 40:
        raise ValueError(f"encoder_counts: must be within [16, 2^40], got {encoder_counts!r}")
    if not 0 < torque_noise <= 1:
        raise ValueError(f"torque_noise: must be within (0, 1] N m, got {torque_noise!r}")
    if output not in OUTPUTS:
        raise ValueError(f"output: must be one of {', '.join(OUTPUTS)}, got {output!r}")
    A, B = linearize("revolving", params)
    Phi, Gam = zoh(A, B, dt)
    period = max(1, round(frame_period / dt))
    delay = math.ceil(latency / dt - 1e-9)
    n = 4 + delay  # the state and a line of the past ``delay`` values of alpha
    Pa = np.zeros((n, n))
    Pa[:4, :4] = Phi
    if delay:
        Pa[4, 2] = 1.0  # alpha_k becomes the newest delayed value
        Pa[5:, 4:-1] = np.eye(delay - 1)
    Ga = np.zeros((n, 1))
    Ga[:4] = Gam
    W = torque_noise**2 * (Ga @ Ga.T)
    enc = np.zeros((1, n))
    enc[0, 0] = 1.0
    cam = np.zeros((1, n))
    cam[0, 3 + delay if delay else 2] = 1.0  # alpha at the capture time
    v_enc = (2 * math.pi / encoder_counts) ** 2 / 12
    v_cam = (noise / params.R) ** 2
    # LQR on the plant state only (the delay line does not affect the future)
    c = np.array(OUTPUTS[output])
    Q = np.outer(c, c) + 1e-9 * np.eye(4)
    K = np.zeros((1, n))
    K[0, :4] = dlqr(Phi, Gam, Q, np.array([[rho]]))[0][0]
    Acl = Pa - Ga @ K
    P = np.eye(n) * 1e-2  # estimation-error covariance (prior)
    X = np.zeros((n, n))  # covariance of the estimate (prior)
    rows = np.zeros((4, n))  # output, alpha, psi, theta_dot
    rows[0, :4], rows[1, :4], rows[2, :4], rows[3, 1] = c, OUTPUTS["alpha"], OUTPUTS["psi"], 1.0
    sums = np.zeros(6)
    for k in range(_PERIODS * period):
        meas = [(enc, v_enc)] + ([(cam, v_cam)] if k % period == 0 else [])
        for H, v in meas:  # sequential scalar updates
            s = (H @ P @ H.T).item() + v
            L = P @ H.T / s
            X = X + s * (L @ L.T)  # the innovation enters the estimate
            P = P - L @ H @ P
        if k >= (_PERIODS - 1) * period:  # average over the last period
            var = np.einsum("ij,jk,ik->i", rows, X + P, rows)
            sums += (*var, (K @ X @ K.T).item(), rows[0] @ P @ rows[0])
        X = Acl @ X @ Acl.T
        P = Pa @ P @ Pa.T + W
    rms = np.sqrt(sums / period)
    return TipFloor(output, rho, *(float(v) for v in rms))


def min_peak_alpha(
    params: Params,
    alpha0: float = 0.02,
    torque_limit: float = 1.0,
    horizon: float = 1.0,
    dt: float = LOOP_PERIOD,
) -> float:
    """Smallest peak ``|alpha|`` (rad, after the start) any torque program reaches on the
    way back from ``alpha0`` on the tip, with the full state known and
    ``|tau| <= torque_limit``.

    A linear program on the linearized model at the loop's 5 ms: minimize the peak over
    ``horizon`` s subject to the unstable modes being zero at its end (from there the
    state decays with no torque). It is the region of attraction's scale: the peak is
    proportional to ``alpha0``.
    """
    if not 0 < abs(alpha0) <= 0.5:
        raise ValueError(f"alpha0: must be within (0, 0.5] rad in size, got {alpha0!r}")
    if not 0 < torque_limit <= 10:
        raise ValueError(f"torque_limit: must be within (0, 10] N m, got {torque_limit!r}")
    if not 10 * dt <= horizon <= 2.0:
        raise ValueError(f"horizon: must be within [{10 * dt:g}, 2] s, got {horizon!r}")
    A, B = linearize("revolving", params)
    Phi, Gam = zoh(A, B, dt)
    steps = round(horizon / dt)
    x = np.array([0.0, 0.0, alpha0, 0.0])
    free = np.zeros((steps + 1, 4))  # the unforced response
    forced = np.zeros((steps + 1, 4, steps))  # response to a unit torque in step j
    free[0] = x
    for k in range(1, steps + 1):
        free[k] = Phi @ free[k - 1]
        forced[k] = Phi @ forced[k - 1]
        forced[k, :, k - 1] = Gam[:, 0]
    lam, left = np.linalg.eig(A.T)  # left eigenvectors of A
    unstable = [left[:, i].real for i in range(4) if lam[i].real > 0]
    # variables: the torques and the peak t; minimize t with -t <= alpha_k <= t
    rows = forced[1:, 2, :]
    ones = np.ones((steps, 1))
    res = linprog(
        np.r_[np.zeros(steps), 1.0],
        A_ub=np.block([[rows, -ones], [-rows, -ones]]),
        b_ub=np.r_[-free[1:, 2], free[1:, 2]],
        A_eq=np.array([np.r_[w @ forced[-1], 0.0] for w in unstable]),
        b_eq=np.array([-w @ free[-1] for w in unstable]),
        bounds=[(-torque_limit, torque_limit)] * steps + [(0.0, None)],
        method="highs",
    )
    if not res.success:
        raise ValueError(f"no torque program within {torque_limit:g} N m: {res.message}")
    return float(res.x[-1])
