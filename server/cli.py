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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flyingball", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    lin = sub.add_parser("linearize", help="print the linearized model A, B and its eigenvalues")
    lin.add_argument("--mode", choices=("balancing", "revolving"), default="balancing")
    lin.add_argument("--params", help="TOML file of parameters (default: the thesis set)")
    lin.add_argument("--model", choices=("exact", "thesis"), default="exact")
    lin.set_defaults(func=_cmd_linearize)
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
