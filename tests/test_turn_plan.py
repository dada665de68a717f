"""The revolve's planning on a new machine: deterministic solves, shipped plans that match
the code, a cache that is checked and never keeps a failure."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import numpy as np
import pytest

from server import plans
from server.control.turn_plan import (
    FALLBACK_N_MIN,
    TOLERANCE,
    PlanNotFound,
    TurnPlan,
    TurnProblem,
    solve_turn,
    violation,
)
from sim import Params
from sim.params import IDENTIFIED_B2

DEFAULT = Params.thesis()
#: Another OpenBLAS kernel than the machine's own (numpy's and CasADi's OpenBLAS both
#: read it): the oldest one of each architecture.
OTHER_KERNEL = {"x86_64": "Prescott", "aarch64": "ARMV8"}.get(platform.machine(), "")

_SOLVE_FAMILY = """
import json, sys
from server.plans import member_problems
from server.control.turn_plan import PlanNotFound, solve_turn
from sim import Params
out = {}
for scale, problem in member_problems(Params.thesis()).items():
    try:
        plan = solve_turn(problem)
    except PlanNotFound:
        continue
    out[problem.key] = {"n_min": plan.n_min, "z": plan.z.tolist()}
json.dump(out, sys.stdout)
"""


def _env(**changes: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENBLAS_")}
    return {**env, **changes}


@pytest.mark.parametrize(
    "blas",
    [{"OPENBLAS_NUM_THREADS": "1"}, {"OPENBLAS_NUM_THREADS": "2"},
     {"OPENBLAS_NUM_THREADS": "2", "OPENBLAS_CORETYPE": OTHER_KERNEL}],
    ids=["1-thread", "2-threads", "other-kernel"],
)  # fmt: skip
def test_every_member_solves_from_scratch_to_the_shipped_plan(blas, tmp_path):
    """Each family member of the default parameters, solved from the cosine guess in a
    fresh process with an empty cache, gives the shipped plan to 1e-6, whatever the
    BLAS threads or kernel: planning no longer depends on floating-point luck."""
    if "OPENBLAS_CORETYPE" in blas and not blas["OPENBLAS_CORETYPE"]:
        pytest.skip(f"no other OpenBLAS kernel known for {platform.machine()}")
    result = subprocess.run(
        [sys.executable, "-c", _SOLVE_FAMILY], capture_output=True, text=True, timeout=600,
        env=_env(XDG_CACHE_HOME=str(tmp_path), **blas), check=True,
    )  # fmt: skip
    solved = json.loads(result.stdout)
    shipped = json.loads(plans.SHIPPED.read_text())["plans"]
    assert set(solved) == set(shipped)
    for key, record in solved.items():
        assert record["n_min"] == shipped[key]["n_min"]
        assert np.abs(np.subtract(record["z"], shipped[key]["z"])).max() < 1e-6


def test_the_shipped_plans_are_the_default_family_as_the_code_states_it():
    """Fails when the model, the default parameters or the problem change without
    ``scripts/ship_plans.py`` being run: every member's key must be shipped, and its
    plan must meet every constraint of the problem as it is now."""
    shipped = json.loads(plans.SHIPPED.read_text())["plans"]
    problems = plans.member_problems(DEFAULT)
    nominal = problems[1.0]
    assert nominal.key in shipped, "the default plans are stale: run scripts/ship_plans.py"
    for scale, problem in problems.items():
        record = shipped.get(problem.key)
        if record is None:  # a member the solver cannot plan is not shipped: say which
            with pytest.raises(PlanNotFound):
                solve_turn(problem)
            continue
        assert record["scale"] == scale
        z = np.array(record["z"])
        assert violation(problem, z, record["n_min"]) <= TOLERANCE
        assert FALLBACK_N_MIN <= record["n_min"] <= problem.n_min


def test_a_fresh_machine_loads_the_default_family_without_solving(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(plans, "_families", {})

    def no_worker():
        raise AssertionError("the default family was solved instead of loaded")

    monkeypatch.setattr(plans, "_worker", no_worker)
    family = plans.family_for(DEFAULT)
    assert family.scales == [0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15]
    assert not list((tmp_path / "flyingball").glob("revolve_plan_*"))  # nothing to cache


def test_other_parameters_are_solved_in_the_worker_and_cached_checked(tmp_path, monkeypatch):
    """The identified ball friction (not shipped): solved once in the worker process,
    read back from the cache by the next start after checking its constraints; a
    damaged or tampered file is solved again."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    problem = TurnProblem(DEFAULT.replace(b2=IDENTIFIED_B2))
    first = plans.plan_for(problem)
    (cached,) = (tmp_path / "flyingball").glob("revolve_plan_*.json")
    assert first.iterations > 0 and first.seconds > 0

    def no_worker():
        raise AssertionError("solved although the cache held a valid plan")

    monkeypatch.setattr(plans, "_worker", no_worker)
    again = plans.plan_for(problem)
    assert np.array_equal(again.z, first.z) and again.n_min == first.n_min

    record = json.loads(cached.read_text())
    record["z"][3 + 5 * 10 + 2] += 0.01  # node 10's ball 10 mm off: the dynamics break
    cached.write_text(json.dumps(record))
    assert plans.stored_plan(problem) is None
    cached.write_text("not json")
    assert plans.stored_plan(problem) is None
    assert TurnPlan.from_stored(problem, first.z, 0.01) is None  # below the fallback floor


def test_a_failed_solve_leaves_nothing_on_disk(tmp_path, monkeypatch):
    """Twice the ball friction has no turn: the error names the parameters; nothing is
    written, so another environment or version tries again; this process remembers it
    and does not solve twice."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    problem = TurnProblem(DEFAULT.replace(b2=DEFAULT.b2 * 2))
    with pytest.raises(PlanNotFound, match=r"b2=0\.0001[0-9]+.*0\.06 N of normal force"):
        plans.plan_for(problem)
    assert not list((tmp_path / "flyingball").iterdir())

    def no_worker():
        raise AssertionError("solved again in the same process")

    monkeypatch.setattr(plans, "_worker", no_worker)
    with pytest.raises(PlanNotFound):
        plans.plan_for(problem)


def test_flyingball_run_without_a_plan_exits_2_with_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "server.cli", "run", "--preset", "revolve", "--quiet",
         "--set", "params.b2=2e-4"],
        capture_output=True, text=True, timeout=300, env=_env(XDG_CACHE_HOME=str(tmp_path)),
    )  # fmt: skip
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "revolve: no half turn for b2=0.0002" in lines[0]
