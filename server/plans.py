"""Where the revolve's plans come from: shipped with the package, cached, or solved.

A plan for the default parameters ships with the package (``server/data/revolve_plans.json``,
written by ``scripts/ship_plans.py``), so a Raspberry Pi never plans the default preset.
Any other parameter set (a teacher's measured beam, a rig config's ``[model]`` table) is
solved in a worker process, off the control loop and off the web side's threads (the
solver holds the GIL), and the result kept in :func:`sim.cache.cache_dir`. Every stored
plan is checked against every constraint of the problem as the code states it now before
it is used (:meth:`~server.control.turn_plan.TurnPlan.from_stored`).

A failed solve is remembered in this process only: nothing on disk keeps it from being
tried again under another environment or a new version.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import json
import multiprocessing
import os
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from server.control.turn_plan import PlanNotFound, TurnPlan, TurnProblem, solve_turn
from server.control.turn_tracker import FRICTION_SCALES, TrackerFamily
from sim import Params
from sim.cache import cache_dir

#: The plans shipped with the package (the default parameters' family).
SHIPPED = Path(__file__).parent / "data" / "revolve_plans.json"
#: The families this process keeps, newest last (a few parameter sets at most).
KEEP_FAMILIES = 4

#: ``progress(done, total, message)``: how far a family's planning has come.
Progress = Callable[[int, int, str], None]

_families: dict[Params, TrackerFamily] = {}
_failed: dict[str, str] = {}  # problem key -> why (this process only)
_planning = threading.Lock()


def member_problems(params: Params) -> dict[float, TurnProblem]:
    """The problem of each friction scale of ``params``'s family, nominal first."""
    order = sorted(FRICTION_SCALES, key=lambda f: (abs(f - 1.0), f))
    return {f: TurnProblem(params.replace(b2=params.b2 * f)) for f in order}


@functools.cache
def _shipped() -> dict[str, dict]:
    try:
        return json.loads(SHIPPED.read_text())["plans"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _cache_path(problem: TurnProblem) -> Path:
    return cache_dir() / f"revolve_plan_{problem.key}.json"


def _from_record(problem: TurnProblem, record: object) -> TurnPlan | None:
    try:
        return TurnPlan.from_stored(problem, np.array(record["z"], float), float(record["n_min"]))
    except (KeyError, TypeError, ValueError):
        return None


def stored_plan(problem: TurnProblem) -> TurnPlan | None:
    """The shipped or cached plan of ``problem`` if one meets its constraints, else None."""
    plan = _from_record(problem, _shipped().get(problem.key))
    if plan is not None:
        return plan
    try:
        return _from_record(problem, json.loads(_cache_path(problem).read_text()))
    except (OSError, ValueError):
        return None


def _record(plan: TurnPlan) -> dict:
    return {"n_min": plan.n_min, "z": plan.z.tolist(), "iterations": plan.iterations}


def _keep(problem: TurnProblem, plan: TurnPlan) -> None:
    """Write ``plan`` to the cache (atomically; a cache that cannot be written only costs
    the next start its solve)."""
    path = _cache_path(problem)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        tmp.write_text(json.dumps(_record(plan)))
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()


def _solve_record(problem: TurnProblem) -> dict:
    """The worker's job: solve and return the plan as plain data (it pickles cheaply)."""
    plan = solve_turn(problem)
    return {**_record(plan), "seconds": plan.seconds}


@functools.cache
def _worker() -> concurrent.futures.ProcessPoolExecutor:
    """One planning process for this process's life (spawned: no copy of the server's
    threads or sockets); plans are solved one at a time."""
    return concurrent.futures.ProcessPoolExecutor(
        1, mp_context=multiprocessing.get_context("spawn")
    )


def plan_for(problem: TurnProblem) -> TurnPlan:
    """The plan of ``problem``: shipped, cached, or solved in the worker and cached.

    Raises :class:`PlanNotFound` when the solver finds none (remembered for this
    process's life only).
    """
    plan = stored_plan(problem)
    if plan is not None:
        return plan
    if problem.key in _failed:
        raise PlanNotFound(_failed[problem.key])
    try:
        record = _worker().submit(_solve_record, problem).result()
    except PlanNotFound as exc:
        _failed[problem.key] = str(exc)
        raise
    except concurrent.futures.process.BrokenProcessPool:
        _worker.cache_clear()  # a worker that died is replaced on the next solve
        raise
    plan = TurnPlan(problem, np.array(record["z"]), record["n_min"], record["iterations"],
                    record["seconds"])  # fmt: skip
    _keep(problem, plan)
    return plan


def family_for(params: Params, progress: Progress | None = None) -> TrackerFamily:
    """The :class:`TrackerFamily` of ``params``, built once per process and kept (one
    build at a time: two preset activations at once do not plan twice).

    The nominal plan must exist (else :class:`PlanNotFound`); a side of the family ends
    at the first friction with no plan. ``progress`` hears of each member.
    """
    with _planning:
        family = _families.get(params)
        if family is not None:
            return family
        problems = member_problems(params)
        plans: dict[float, TurnPlan] = {}
        ended: set[bool] = set()  # the sides (above 1.0?) that hit a friction with no plan
        for done, (scale, problem) in enumerate(problems.items()):
            side = scale > 1.0
            if scale != 1.0 and side in ended:
                continue
            if progress is not None:
                progress(done, len(problems), f"revolve: planning the turn for {scale:g} b2")
            try:
                plans[scale] = plan_for(problem)
            except PlanNotFound:
                if scale == 1.0:
                    raise
                ended.add(side)
        if progress is not None:
            progress(len(problems), len(problems), "revolve: planned")
        family = _families[params] = TrackerFamily(params, plans)
        while len(_families) > KEEP_FAMILIES:
            del _families[next(iter(_families))]
        return family


def write_shipped(params: Params | None = None) -> dict[str, dict]:
    """Solve ``params``'s family here (default: the thesis's parameters) and write
    :data:`SHIPPED`; returns the records written (``scripts/ship_plans.py`` runs this)."""
    params = params or Params.thesis()
    records = {}
    for scale, problem in member_problems(params).items():
        try:
            plan = solve_turn(problem)
        except PlanNotFound:
            continue
        records[problem.key] = {"scale": scale, **_record(plan)}
    SHIPPED.parent.mkdir(exist_ok=True)
    text = json.dumps({"about": "revolve plans of the default parameters; written by "
                       "scripts/ship_plans.py", "plans": records}, indent=1)  # fmt: skip
    SHIPPED.write_text(text + "\n")
    _shipped.cache_clear()
    return records
