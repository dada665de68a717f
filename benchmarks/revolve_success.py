"""Revolve through the lab over perturbed plants: completion rate and smallest normal force.

Each seed runs the ``revolve`` preset (the LQR pipeline balances the ball at 70 mm for
2 s, then the program requests the revolve with target 50 mm) in :class:`LabCore` on a
:class:`SimRig` with the full sensor model (30 ms frames, 30 ms latency, 0.25 mm noise,
0.1 px quantization, encoder counts, 0.5 ms command latency). Only the plant is
perturbed, each parameter by U(+-tolerance); the supervisor and the plans keep the
nominal set (the revolve fits the ball friction on its approach). The sets:

- ``measured`` (the default): the dynamics m2, I1, b1, b2 by 5 %, the geometry d1, r1,
  r2 by 1 % (1.7 mm of beam length, 0.17 mm of end radius, 0.1 mm of ball radius: a
  ruler and calipers do better; Table 2.1 gives them to 0.1 mm). The geometry is not
  observable before the turn (the ball's motion on a face does not depend on where the
  face ends), so the rig's config must hold the measured beam and ball;
- ``all``: all seven by 5 %, as ``benchmarks/throw_success.py`` (a beam length 8.5 mm
  off moves the end's corner by 4.3 mm, more than the turn tolerates);
- ``dynamics``: m2, I1, b1, b2 by 5 %, the geometry exact.

Complete: the supervisor logs "revolve finished" (the ball within 3 mm of 50 mm on the
other face for 0.5 s). ``--end left`` runs the mirror image (the ball balanced at -70 mm,
the revolve over the left end to -50 mm); ``--back`` then balances 1 s on the turned face
and revolves back over the end the ball came over (after a turn over the right end it
is on the viewer's left, and the other way round):
complete when both turns finish. Two nominal sets: the default parameters (the thesis's tuned
frictions, what the lab runs) and the same with the ball friction b2 as identified
(eq. 4.1). Target: at least 95 % complete on the default set.

    .venv/bin/python benchmarks/revolve_success.py [--seeds N] [--perturb measured|all|dynamics]
        [--end right|left] [--back]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import time

import numpy as np

from server.headless import find_preset
from server.lab import LabCore
from server.presets import Preset
from server.rig.simrig import SimRig
from server.rigs import initial_state
from sim import Params
from sim.params import IDENTIFIED_B2
from sim.sensors import SensorSettings

TARGET = 0.95
DYNAMICS = {"m2": 0.05, "I1": 0.05, "b1": 0.05, "b2": 0.05}
#: Relative tolerance per parameter of each perturbation set.
PERTURBED = {
    "measured": {**DYNAMICS, "r2": 0.01, "d1": 0.01, "r1": 0.01},
    "all": {k: 0.05 for k in ("m2", "r2", "I1", "b1", "b2", "d1", "r1")},
    "dynamics": DYNAMICS,
}
NOMINAL = {
    "default": Params.thesis(),
    "identified b2": Params.thesis().replace(b2=IDENTIFIED_B2),
}


def perturbed(base: Params, seed: int, tolerances: dict[str, float]) -> Params:
    """``base`` with each named parameter scaled by 1 + U(-tol, tol), drawn in order."""
    rng = np.random.default_rng(seed)
    return base.replace(
        **{k: getattr(base, k) * (1 + tol * rng.uniform(-1, 1)) for k, tol in tolerances.items()}
    )


def mirrored(preset: Preset) -> Preset:
    """``preset`` with the ball, its references and the revolve's target at -d (the
    revolve then goes over the left end: the benchmark requests it, see :func:`trial`)."""
    program = tuple(
        dataclasses.replace(
            ev,
            d=None if ev.d is None else -ev.d,
            target=None if ev.target is None else -ev.target,
        )
        for ev in preset.program
    )
    return dataclasses.replace(
        preset, d_initial=-preset.d_initial, ball_initial=-preset.ball_initial, program=program
    )


def _request_revolves(core: LabCore, end: str) -> list[tuple[float, dict]]:
    """Take the program's revolve out of ``core``'s program: ``(time, command)`` to send
    instead, over ``end``."""
    events = [ev for ev in core.program if ev.mode == "revolve"]
    core.program = [ev for ev in core.program if ev.mode != "revolve"]
    return [(ev.t, {"type": "mode", "mode": "revolve", "end": end, "target": ev.target,
                    "program": True}) for ev in events]  # fmt: skip


def trial(
    preset: Preset,
    nominal: Params,
    seed: int,
    tolerances: dict[str, float],
    end: str = "right",
    back: bool = False,
) -> tuple[bool, float, str, float]:
    """``(complete, min normal force in the turn (N), outcome, friction fit error)`` of one
    lab run; the fit's error is relative to the plant's b2 / (m2 r2^2) (NaN: no fit).
    ``end``: the end the program's revolve goes over; ``back``: revolve back after it."""
    settings = SensorSettings(torque_limit=nominal.torque_limit, **preset.sensor)
    plant = perturbed(nominal, seed, tolerances)
    rig = SimRig(plant, settings, seed, x0=initial_state(preset))
    core = LabCore(preset, rig=rig, params=nominal)
    truth = (plant.b2 / plant.m2 / plant.rr**2) / (nominal.b2 / nominal.m2 / nominal.rr**2)
    n_turn, outcome, fit_error = [], "timed out", float("nan")
    sends = _request_revolves(core, end) if end != "right" or back else []
    turns = 2 if back else 1
    length = preset.length + (8.0 if back else 0.0)
    try:
        for k in range(round(length / core.period)):
            t = k * core.period
            while sends and sends[0][0] <= t + 1e-9:
                core.apply(sends.pop(0)[1])
            sample = core.tick(t)
            if sample["phase"] == "turn":
                if not n_turn:  # the approach fitted the friction in the tick before
                    fitted = core.supervisor.behaviour.friction_scale
                    fit_error = fitted / truth - 1 if fitted is not None else fit_error
                n_turn.append(sample["normal_force"])
            events = [e for e in core.drain_events() if e["kind"] != "physics"]
            messages = [e["message"] for e in events]
            if any(e.get("finished") == "revolve" for e in events):
                turns -= 1
                if not turns:
                    outcome = "done"
                    break
                # balance on the turned face for 1 s, then back over the end it came over
                core.apply({"type": "mode", "mode": "balance", "program": True})
                other = "left" if end == "right" else "right"
                sends = [(t + 1.0, {"type": "mode", "mode": "revolve", "end": other,
                                    "program": True})]  # fmt: skip
            failed = [m.partition("revolve failed: ")[2] for m in messages if "revolve failed" in m]
            if failed or not core.safety["ok"]:
                outcome = failed[0] if failed else core.safety["reason"]
                break
    finally:
        core.close()
    return outcome == "done", min(n_turn) if n_turn else float("nan"), outcome, fit_error


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument(
        "--perturb", choices=sorted(PERTURBED), default="measured",
        help="measured: dynamics 5 %%, geometry 1 %%; all: the seven by 5 %%; dynamics: m2, "
        "I1, b1, b2 by 5 %%",
    )  # fmt: skip
    ap.add_argument("--end", choices=("right", "left"), default="right",
                    help="left: the mirror image, over the left end")  # fmt: skip
    ap.add_argument("--back", action="store_true",
                    help="then balance on the turned face and revolve back")  # fmt: skip
    args = ap.parse_args()
    tolerances = PERTURBED[args.perturb]
    print(f"perturbed by U(+-tol) ({args.perturb}): "
          + ", ".join(f"{k} {tol:.0%}" for k, tol in tolerances.items())
          + f"; over the {args.end} end" + (" and back" if args.back else ""))  # fmt: skip
    t0 = time.perf_counter()
    rates = {}
    preset = find_preset("revolve")
    if args.end == "left":
        preset = mirrored(preset)
    for name, nominal in NOMINAL.items():
        results = [
            trial(preset, nominal, seed, tolerances, args.end, args.back)
            for seed in range(args.seeds)
        ]
        rate = sum(r[0] for r in results) / args.seeds
        n_done = [r[1] for r in results if r[0]]
        n_all = [r[1] for r in results if r[1] == r[1]]
        outcomes = collections.Counter(r[2] for r in results)
        rates[name] = rate
        errors = np.abs([r[3] for r in results if r[3] == r[3]])
        print(f"{name}: complete {rate:.0%} of {args.seeds} seeds; outcomes {dict(outcomes)}")
        if n_all:
            print(
                f"  min normal force in the turn: {min(n_all):.3f} N over all runs"
                + (f", {min(n_done):.3f} N over completed runs" if n_done else "")
                + f" (m2 g = {nominal.m2 * nominal.g:.3f} N)"
            )
        if len(errors):
            print(
                f"  friction fit on the approach: {len(errors)} of {args.seeds} runs, error "
                f"against the plant's b2/(m2 r2^2) mean {errors.mean():.1%}, max {errors.max():.1%}"
            )
    ok = rates["default"] >= TARGET
    print(f"({time.perf_counter() - t0:.0f} s)")
    case = args.perturb + ("" if args.end == "right" else ", left")
    case += ", back" if args.back else ""
    print(
        f"revolve ({case}): default parameters {rates['default']:.0%}, identified b2 "
        f"{rates['identified b2']:.0%} complete (target >= {TARGET:.0%} on the default): "
        + ("PASS" if ok else "FAIL")
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
