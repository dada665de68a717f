"""sim.batch: compiled and numpy rollouts agree with the scalar Plant, events included."""

import math
import subprocess
import sys

import numpy as np
import pytest

from sim import Params, Plant
from sim.batch import BatchPlant, rollout
from sim.model import rk4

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


def _random_states(rng: np.random.Generator, n: int, d1: float) -> list[dict]:
    """Random states on all four segments, fast enough that some lift off or cross edges."""
    states = []
    for i in range(n):
        base = {"theta": rng.uniform(-math.pi, math.pi), "theta_dot": rng.uniform(-8.0, 8.0)}
        if i % 2:
            base |= {
                "contact": "rounded",
                "end": ("left", "right")[i % 4 // 2],
                "alpha": rng.uniform(-1.5, 1.5),
                "alpha_dot": rng.uniform(-20.0, 20.0),
            }
        else:
            base |= {
                "contact": "flat",
                "face": ("top", "bottom")[i % 4 // 2],
                "d": rng.uniform(-0.5, 0.5) * d1,
                "d_dot": rng.uniform(-2.0, 2.0),
            }
        states.append(base)  # fmt: skip
    return states


@pytest.mark.parametrize("model", ["exact", "thesis"])
def test_compiled_step_matches_scalar_formulas_on_every_segment(model: str) -> None:
    rng = np.random.default_rng(3)
    n = 400
    base = Params.thesis()
    params = [
        base.replace(m2=rng.uniform(0.02, 0.2), I1=rng.uniform(5e-4, 2e-3), b1=rng.uniform(0, 1e-3),
                     b2=rng.uniform(0, 1e-3), bilateral=bool(rng.random() < 0.2))
        for _ in range(n)
    ]  # fmt: skip
    batch = BatchPlant(_random_states(rng, n, base.d1), params, model=model)
    torque = rng.uniform(-1.0, 1.0, n)  # beyond the limit for some: clipped
    y0 = [a.copy() for a in (batch.th, batch.thd, batch.s, batch.sd)]
    h = 1e-3
    tau, flagged = batch._contact_kernel().step(*y0, torque, h, batch.seg, batch.in_contact)
    for i, pl in enumerate(batch.plants):
        assert tau[i] == min(max(torque[i], -pl.params.torque_limit), pl.params.torque_limit)
        seg, u = pl.seg, float(tau[i])
        y1 = rk4(pl.dyn.seg_accel[seg], pl.th, pl.thd, pl.s, pl.sd, u, h)
        lo, hi = pl.path.bounds[seg], pl.path.bounds[seg + 1]
        event = not lo <= y1[2] <= hi or (
            not pl.params.bilateral and pl.dyn.seg_normal[seg](*y1, u) < 0.0
        )
        assert flagged[i] == event, i
        if not event:  # the kernel advanced element i in place
            got = [float(a[i]) for a in y0]
            assert got == pytest.approx(y1, rel=1e-12, abs=1e-15), (i, seg)
    segs_kept = set(batch.seg[~flagged])
    assert segs_kept == {0, 1, 2, 3} and 0.1 < flagged.mean() < 0.9  # both branches, all segments


@pytest.mark.parametrize("model", ["exact", "thesis"])
def test_compiled_and_numpy_batches_agree_through_events(model: str) -> None:
    rng = np.random.default_rng(4)
    x0s = X0S + _random_states(rng, 60, Params.thesis().d1)
    params = PARAMS + [Params.thesis()] * 60
    runs = {}
    for kernel in ("numba", "numpy"):
        batch = BatchPlant(x0s, params, model=model, kernel=kernel)
        for k in range(400):
            batch.step(np.array([_torque(k * 1e-3, i) for i in range(len(x0s))]), 1e-3)
        runs[kernel] = batch
    ours, ref = runs["numba"], runs["numpy"]
    for key in ("th", "thd", "s", "sd"):
        np.testing.assert_allclose(getattr(ours, key), getattr(ref, key), rtol=1e-12, atol=1e-14)
    assert ours.contact == ref.contact
    n_events = 0
    for a, b in zip(ours.plants, ref.plants, strict=True):
        assert [e.kind for e in a.events] == [e.kind for e in b.events]
        assert [e.t for e in a.events] == pytest.approx([e.t for e in b.events], abs=1e-12)
        n_events += len(a.events)
    assert n_events > 50
    assert sum(c == "flat" for c in ours.contact) > 3  # some stay on the beam all along


def test_import_sim_does_not_import_numba() -> None:
    code = (
        "import sys, sim\n"
        "b = sim.batch.BatchPlant([{'contact': 'flat', 'theta': 0.0, 'theta_dot': 0.0,"
        " 'd': 0.0, 'd_dot': 0.0}])\n"
        "assert 'numba' not in sys.modules, 'imported with sim'\n"
        "b.step(0.0, 1e-3)\n"
        "assert 'numba' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_unknown_kernel_is_refused() -> None:
    with pytest.raises(ValueError, match="kernel: must be one of numba, numpy"):
        BatchPlant(X0S[:1], kernel="cuda")


@pytest.mark.parametrize("model", ["exact", "thesis"])
def test_a_plant_with_the_compiled_kernel_matches_the_python_one_through_events(model) -> None:
    """Plant(kernel="numba") (the simulated rig's) steps the same formulas compiled: the
    same trajectories and events as the closures, edges, lift-off and impacts included."""
    pairs = [
        (Plant(p, model, x0), Plant(p, model, x0, kernel="numba"))
        for p, x0 in zip(PARAMS, X0S, strict=True)
    ]
    for k in range(600):
        for i, (ref, ours) in enumerate(pairs):
            ref.step(_torque(k * 1e-3, i), 1e-3)
            ours.advance(_torque(k * 1e-3, i), 1e-3)
    for ref, ours in pairs:
        a, b = ours.state, ref.state
        assert a.contact == b.contact
        for key in ("theta", "theta_dot", "x", "y", "x_dot", "y_dot"):
            u, v = getattr(a, key), getattr(b, key)
            assert (math.isnan(u) and math.isnan(v)) or u == pytest.approx(v, rel=1e-9, abs=1e-12)
        assert [e.kind for e in ours.events] == [e.kind for e in ref.events]
        assert [e.t for e in ours.events] == pytest.approx([e.t for e in ref.events], abs=1e-12)


def test_a_plant_refuses_an_unknown_kernel() -> None:
    with pytest.raises(ValueError, match="kernel: must be one of python, numba"):
        Plant(kernel="fortran")
