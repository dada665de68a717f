"""The ``flyingball`` command line."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _cmd_linearize(args: argparse.Namespace) -> int:
    from sim import Params, linearize
    from sim.linearize import state_labels

    params = Params.from_toml(args.params) if args.params else Params.thesis()
    A, B = linearize(args.mode, params, model=args.model)
    labels = state_labels(args.mode)
    width = max(len(label) for label in labels) + 3
    print(f"Linearized {args.mode} model ({args.model}), x' = A x + B tau")
    print(" " * width + "".join(f"{label:>14}" for label in labels) + f"{'B (tau)':>14}")
    for i, label in enumerate(labels):
        row = "".join(f"{v:14.4f}" for v in A[i])
        print(f"{label + chr(39):<{width}}{row}{B[i, 0]:14.4f}")
    print("eigenvalues of A:")
    for ev in np.linalg.eigvals(A):
        kind = "unstable" if ev.real > 1e-9 else "stable"
        print(f"  {ev.real:+10.4f} {ev.imag:+10.4f}j  ({kind})")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from server.headless import apply_overrides, find_preset, run_preset
    from sim import Params

    preset = find_preset(args.preset)
    params = Params.from_toml(args.params) if args.params else Params.thesis()
    preset, params = apply_overrides(preset, params, args.set or [])
    out = Path(args.out) if args.out else None
    summary = run_preset(
        preset, args.duration, args.seed, out, params, progress=not args.quiet, rig=args.rig
    )
    print(
        f"preset {preset.name} on the {args.rig} rig: {summary['duration']:.1f} s, seed {args.seed}"
    )
    for key in ("settling_time", "overshoot", "steady_state_error", "rms_error", "peak_torque"):
        print(f"  {key:20s} {summary[key]:.4g}")
    print(f"  {'ball_lost':20s} {summary['ball_lost']}")
    for c in summary["criteria"]:
        mark = "PASS" if c["pass"] else "FAIL"
        print(f"  [{mark}] {c['name']}: {c['value']} (limit {c['limit']} {c['unit']})")
    if out:
        print(f"wrote {out / 'run.csv'}, {out / 'summary.json'}, {out / 'plot.png'}")
    return 0 if summary["passed"] else 1


def _cmd_serve(args: argparse.Namespace) -> int:
    from server.api.serve import serve

    return serve(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flyingball", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    lin = sub.add_parser("linearize", help="print the linearized model A, B and its eigenvalues")
    lin.add_argument("--mode", choices=("balancing", "revolving"), default="balancing")
    lin.add_argument("--params", help="TOML file of parameters (default: the thesis set)")
    lin.add_argument("--model", choices=("exact", "thesis"), default="exact")
    lin.set_defaults(func=_cmd_linearize)
    run = sub.add_parser("run", help="run a preset headless on the virtual clock")
    run.add_argument("--preset", required=True, help="preset name (lab_exercises/) or TOML path")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override a gain, sensor.<setting> or params.<field>")  # fmt: skip
    run.add_argument("--duration", type=float, help="seconds (default: the program's length)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--out", help="directory for run.csv, summary.json and plot.png")
    run.add_argument(
        "--rig", choices=("sim", "emulated"), default="sim",
        help="sim: the model; emulated: the real driver code over a virtual CAN bus",
    )  # fmt: skip
    run.add_argument("--params", help="TOML file of physical parameters")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_run)
    srv = sub.add_parser("serve", help="the lab server: web page, API and 3D view")
    rig = srv.add_mutually_exclusive_group()
    rig.add_argument("--sim", action="store_true", help="the simulated rig (the default)")
    rig.add_argument("--rig", metavar="CONFIG", help="rig config TOML of the real rig")
    srv.add_argument("--host", default="0.0.0.0")
    srv.add_argument("--port", type=int, default=8000)
    srv.add_argument("--viser-port", type=int, default=8080, help="port of the 3D view")
    srv.add_argument("--data-dir", default="data", help="recordings, teacher presets, password")
    srv.add_argument("--preset", help="exercise to start with (default: thesis-pid)")
    srv.set_defaults(func=_cmd_serve)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"flyingball {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
