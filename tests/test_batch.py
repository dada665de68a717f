"""sim.batch: vectorized rollouts agree with the scalar Plant, events included."""

import math

import numpy as np
import pytest

from sim import Params, Plant
from sim.batch import BatchPlant, rollout

X0S = [
    {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.03, "d_dot": 0.0},  # tips, lifts
    {"contact": "flat", "theta": 0.01, "theta_dot": 0.0, "d": -0.02, "d_dot": 0.1},
    {"contact": "flat", "face": "bottom", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0},
    {"contact": "rounded", "theta": -math.pi / 2, "theta_dot": 0.0, "alpha": 0.4, "alpha_dot": 0.0},
    {"contact": "flight", "theta": 0.0, "theta_dot": 1.0, "x": 0.02, "y": 0.08, "x_dot": 0.0,
     "y_dot": 0.0},
    {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.07, "d_dot": 0.3},  # over the end
]  # fmt: skip
PARAMS = [
    Params.thesis(),
    Params.thesis().replace(m2=0.05, b2=2e-4),
    Params.thesis().replace(bilateral=True),
    Params.thesis().replace(bilateral=True, I1=2e-3),
    Params.thesis().replace(restitution=0.0),
    Params.thesis().replace(bilateral=True),
]


def _torque(t: float, i: int) -> float:
    return 0.02 * math.sin(7.0 * t + i)


def test_batch_matches_scalar_plants_through_events() -> None:
    batch = BatchPlant(X0S, PARAMS)
    plants = [Plant(p, x0=x0) for p, x0 in zip(PARAMS, X0S, strict=True)]
    for k in range(600):
        t = k * 1e-3
        batch.step(np.array([_torque(t, i) for i in range(len(X0S))]), 1e-3)
        for i, pl in enumerate(plants):
            pl.step(_torque(t, i), 1e-3)
    kinds = set()
    for i, pl in enumerate(plants):
        ours, ref = batch.plant(i).state, pl.state
        assert ours.contact == ref.contact
        for key in ("theta", "theta_dot", "x", "y", "x_dot", "y_dot"):
            a, b = getattr(ours, key), getattr(ref, key)
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-12)
        ours_events, ref_events = batch.plants[i].events, pl.events
        assert [e.kind for e in ours_events] == [e.kind for e in ref_events]
        assert [e.t for e in ours_events] == pytest.approx([e.t for e in ref_events], abs=1e-12)
        kinds |= {e.kind for e in pl.events}
    assert {"edge", "liftoff", "impact", "lost"} <= kinds  # the scenarios hit every event
    assert batch.t == pytest.approx(0.6)


def test_rollout_records_arrays_and_final_states() -> None:
    n = 50
    rng = np.random.default_rng(1)
    x0s = [{"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": float(d), "d_dot": 0.0}
           for d in rng.uniform(-0.01, 0.01, n)]  # fmt: skip
    traj = rollout(x0s, lambda t, b: -0.05 * (20 * b.th + 2 * b.thd), 0.2)
    assert traj.theta.shape == (201, n) and traj.tau.shape == (201, n)
    assert np.all(traj.segment[-1] == 0) and len(traj.final) == n
    ref = Plant(x0=x0s[7])
    for _ in range(200):
        ref.step(-0.05 * (20 * ref.th + 2 * ref.thd), 1e-3)
    assert traj.theta[-1, 7] == pytest.approx(ref.th, rel=1e-12)
    assert traj.final[7].d == pytest.approx(ref.state.d, rel=1e-12)


def test_rollout_rejects_bad_input() -> None:
    x0 = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
    with pytest.raises(ValueError, match="params"):
        BatchPlant([x0, x0], [Params.thesis()])
    with pytest.raises(ValueError, match="torque"):
        rollout([x0, x0], np.zeros((5, 3)), 0.01)
    with pytest.raises(ValueError, match="tau"):
        BatchPlant([x0]).step(np.array([math.nan]), 1e-3)
