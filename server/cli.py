"""The ``flyingball`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any


def _cmd_linearize(args: argparse.Namespace) -> int:
    import numpy as np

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

    from server.commands import warm_revolve
    from server.control.turn_plan import PlanNotFound
    from server.headless import (
        apply_values,
        find_preset,
        load_solution,
        parse_overrides,
        run_preset,
    )
    from sim import Params

    preset = find_preset(args.preset)
    params = Params.from_toml(args.params) if args.params else Params.thesis()
    values = load_solution(preset.name) if args.solution else {}
    if args.config:
        if args.params:
            raise ValueError("--params: not with --config (the rig config holds the model)")
        params, measured = _rig_config_run(args.config)
        values.update(measured)  # the rig's delay wins over the solution's
    values.update(parse_overrides(args.set or []))  # --set wins over both
    preset, params = apply_values(preset, params, values)
    revolve = warm_revolve(preset, params)
    if isinstance(revolve, PlanNotFound):
        raise revolve  # one line and exit 2 (main)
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
        note = f" -- {c['note']}" if c.get("note") else ""
        print(f"  [{mark}] {c['name']}: {c['value']} (limit {c['limit']} {c['unit']}){note}")
    if out:
        print(f"wrote {out / 'run.csv'}, {out / 'summary.json'}, {out / 'plot.png'}")
    return 0 if summary["passed"] else 1


def _rig_config_run(path: str) -> tuple[Any, dict[str, float]]:
    """A rig config's model and its measured camera delay as ``--set`` values (printed)."""
    from server.rig.config import RigConfig
    from server.rig.loop_delay import measured_delay

    config = RigConfig.load(path)
    measured = measured_delay(config)
    if measured:
        record = config.loop_delay
        how = f"{record.get('source', 'check-rig')}, {record.get('date', 'undated')}"
        settings = ", ".join(f"{k}={v:g}" for k, v in measured.items())
        print(f"rig config {path}: its model and its measured delay ({how}): {settings}")
    else:
        print(
            f"rig config {path}: its model; no measured delay ([loop_delay]), the preset's "
            f"camera: run flyingball check-rig --rig {path} --write"
        )
    return config.params(), measured


def _cmd_serve(args: argparse.Namespace) -> int:
    from server.api.serve import serve

    return serve(args)


def _confirm(question: str, assume_yes: bool) -> bool:
    """Ask on a terminal (``--yes`` skips it); without a terminal, only ``--yes`` agrees."""
    if assume_yes:
        return True
    if not sys.stdin.isatty():
        return False
    return input(f"{question} [y/N] ").strip().lower() in ("y", "yes")


def _cmd_identify(args: argparse.Namespace) -> int:
    import contextlib
    import uuid
    from pathlib import Path

    from server.rig.base import RigFault
    from server.rig.config import RigConfig
    from server.rig.identify import (
        DEFAULT_LEVELS,
        VALIDATION_HOLD,
        VALIDATION_LEVELS,
        MoteusIO,
        PlantIO,
        run_identification,
    )
    from server.rig.moteus_emu import REPLY_TIMEOUT, EmulatedMoteus, lost_beam_plant
    from server.rig.motor import SyncMoteusMotor
    from server.rig.motor_config import MotorConfig
    from sim import Params

    dt = 0.005  # s, the thesis's sample period
    params = Params.from_toml(args.params) if args.params else Params.thesis()
    free_spin = dict(angle_min=-1e4, angle_max=1e4)  # the beam turns many revolutions
    seconds = (len(DEFAULT_LEVELS) + len(VALIDATION_LEVELS) * VALIDATION_HOLD) * args.hold
    with contextlib.ExitStack() as stack:
        if args.rig == "sim":
            motor_io = PlantIO(lost_beam_plant(params), dt)
        elif args.rig == "emulated":
            emu = stack.enter_context(
                EmulatedMoteus(f"flyingball-identify-{uuid.uuid4().hex}", lost_beam_plant(params))
            )
            config = MotorConfig(velocity_limit=500.0, reply_timeout=REPLY_TIMEOUT, **free_spin)
            motor = stack.enter_context(SyncMoteusMotor(config, emu.make_transport))
            motor_io = MoteusIO(motor, dt, emu.advance)
        else:
            rig = RigConfig.load(args.rig)
            question = (
                f"The beam will spin freely for {seconds:.0f} s (torques within +-0.05 N m). "
                "Is the ball off and the beam free?"
            )
            if not _confirm(question, args.yes):
                print("flyingball identify: not confirmed (pass --yes without a terminal)")
                return 1
            config = rig.motor.replace(**free_spin)
            try:
                motor = stack.enter_context(SyncMoteusMotor(config, rig.transport.factory()))
            except Exception as exc:  # no adapter, no permission: say which
                kind = rig.transport.kind
                print(f"flyingball identify: cannot open the {kind} transport: {exc!r}")
                return 1
            motor_io = MoteusIO(motor, dt)
        print(f"identify on the {args.rig} rig: {len(DEFAULT_LEVELS)} torque levels x "
              f"{args.hold:g} s to fit, then {len(VALIDATION_LEVELS)} others x "
              f"{VALIDATION_HOLD * args.hold:g} s to check the fit ({seconds:g} s in all) "
              f"at {1e3 * dt:g} ms")  # fmt: skip
        try:
            result = run_identification(motor_io, hold=args.hold, dt=dt)
        except RigFault as exc:
            print(f"flyingball identify: the motor stopped: {exc}", file=sys.stderr)
            return 1
    print(result.summary())
    if args.rig in ("sim", "emulated"):
        print(
            f"  the simulation's own: I1 = {params.I1:.4e} kg m^2 "
            f"({100 * (result.I1 / params.I1 - 1):+.2f} %), b1 = {params.b1:.4e} N m s/rad "
            f"({100 * (result.b1 / params.b1 - 1):+.2f} %)"
        )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        print(f"wrote {result.plot(out / 'identification.png')}")
    if not result.accepted:
        print(
            "flyingball identify: model (4.2) does not explain the second waveform; look for "
            "what brakes the beam unevenly (a rubbing cable, a loose coupling) and run it again"
        )
    if args.save and not result.accepted:
        print(f"not saved: the check failed ({args.save} keeps what it had)")
        return 1
    if args.save:
        if _confirm(f"Store I1 and b1 as [identification] in {args.save}?", args.yes):
            source = "hardware" if args.rig not in ("sim", "emulated") else args.rig
            result.save(args.save, source=source)
            print(f"saved [identification] to {args.save}")
        else:
            print(f"not saved (confirm on a terminal or pass --yes): {args.save}")
    return 0


def _measurement_rig(args: argparse.Namespace, what: str) -> tuple | None:
    """The rig of identify-ball / identify-torque: ``(rig, hands, params, realtime,
    source)``; None when the teacher does not confirm the hardware's motion."""
    from server.rig.config import RigConfig, build_hardware_rig
    from server.rig.emulated import build_emulated_rig, config_options
    from server.rig.measure import EmulatedHands
    from sim import Params

    if args.rig == "emulated":
        config = RigConfig.load(args.config) if args.config else None
        options = config_options(config) if config else {}
        if args.params:
            options["params"] = Params.from_toml(args.params)
        options.setdefault("params", Params.thesis())
        rig = build_emulated_rig(seed=args.seed, torque_scale=args.torque_scale, **options)
        fit_params = config.params() if config else options["params"]
        return rig, EmulatedHands(rig), fit_params, False, "emulated"
    if args.config or args.params or args.torque_scale != 1.0:
        raise ValueError("--config, --params, --torque-scale: only with --rig emulated")
    config = RigConfig.load(args.rig)
    question = f"The beam will move ({what}); the ball goes on and off by hand. Go on?"
    if not _confirm(question, args.yes):
        return None
    return build_hardware_rig(config), None, config.params(), True, "hardware"


def _run_measurement(
    args: argparse.Namespace, command: str, what: str, make: Callable[[Any, Any], Any]
) -> tuple | None:
    """Build the rig, run the procedure ``make(hands, params)`` on it and close it:
    ``(procedure, params, source, the emulated plant or None)``; None (the reason
    printed) when the teacher did not confirm or the procedure stopped."""
    from server.rig.measure import run_procedure

    built = _measurement_rig(args, what)
    if built is None:
        print(f"flyingball {command}: not confirmed (pass --yes without a terminal)")
        return None
    rig, hands, params, realtime, source = built
    procedure = make(hands, params)
    try:
        run_procedure(rig, procedure, realtime=realtime)
    except RuntimeError as exc:
        print(f"flyingball {command}: {exc}", file=sys.stderr)
        return None
    finally:
        truth = getattr(rig, "plant", None)
        rig.close()
    return procedure, params, source, truth


def _save_measurement(args: argparse.Namespace, table: str, save: Callable[[], None]) -> None:
    if not args.save:
        return
    if _confirm(f"Store the result as [{table}] in {args.save}?", args.yes):
        save()
        print(f"saved [{table}] to {args.save}")
    else:
        print(f"not saved (confirm on a terminal or pass --yes): {args.save}")


def _cmd_identify_ball(args: argparse.Namespace) -> int:
    from server.rig.ball_friction import fit_ball_friction
    from server.rig.measure import DEFAULT_TILTS, BallReleases

    tilts = args.tilts or DEFAULT_TILTS
    what = f"held at tilts {', '.join(f'{t:+g}' for t in tilts)} rad"
    ran = _run_measurement(
        args, "identify-ball", what, lambda h, p: BallReleases(p.d1, tilts, h, p.torque_limit)
    )
    if ran is None:
        return 1
    procedure, params, _, truth = ran
    result = fit_ball_friction(procedure.runs, params)
    print(result.summary())
    if truth is not None:
        true = truth.params.b2
        print(f"  the emulated rig's own: b2 = {true:.4e} ({100 * (result.b2 / true - 1):+.2f} %)")
    _save_measurement(args, "model", lambda: result.save(args.save))
    return 0


def _cmd_identify_torque(args: argparse.Namespace) -> int:
    from server.rig.measure import DEFAULT_POSITIONS, StaticMoments
    from server.rig.torque_constant import DEFAULT_TOLERANCE, TorqueCheck, fit_torque_ratio

    tolerance = DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
    positions = args.positions or DEFAULT_POSITIONS
    ran = _run_measurement(
        args, "identify-torque", "held level",
        lambda h, p: StaticMoments(positions, h, p.torque_limit),
    )  # fmt: skip
    if ran is None:
        return 1
    procedure, params, source, _ = ran
    result = fit_torque_ratio(procedure.moments, params.m2, params.g)
    for m in result.moments:
        where = "no ball" if m.position is None else f"ball at x = {1e3 * m.x:+6.1f} mm"
        print(f"  {where:22s} reported torque {1e3 * m.torque:+8.3f} mN m")
    print(result.summary())
    if args.rig == "emulated":
        true = 1.0 / args.torque_scale
        off = 100 * (result.ratio / true - 1)
        print(f"  the emulated rig's own: ratio = {true:.4f} ({off:+.2f} %)")
    refusal = TorqueCheck(result.ratio, tolerance).refusal()
    print(refusal or f"within the tolerance of {100 * tolerance:g} %")
    _save_measurement(args, "torque", lambda: result.save(args.save, source, tolerance))
    return 1 if refusal else 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import dataclasses
    import math
    import re
    from pathlib import Path

    from server.rig.calibration import marker_steps, run_terminal_calibration, save_calibration
    from server.rig.camera import RenderedCameraSource
    from server.rig.config import CameraSourceConfig, RigConfig
    from server.rig.detect import BallDetector, DetectorConfig
    from sim import Params

    path = Path(args.config)
    rig = RigConfig.load(path) if path.exists() else None
    if rig is None:
        print(f"{path} does not exist yet: it will be created with the [camera] table")
    elif rig.calibration is not None:
        c = rig.calibration
        print(f"{path} holds a calibration of {c.date} (RMS {c.rms_mm:.3f} mm); it is replaced")
    # Smaller markers than the ball: a finer coarse pass and a lower area gate.
    detector = BallDetector(
        dataclasses.replace(rig.detector if rig else DetectorConfig(), downsample=4, min_area=10)
    )
    spec = args.camera or (rig.camera_source.describe() if rig else "picamera2")
    step = {"k": 0}

    def ask(prompt: str) -> str:
        match = re.search(r"Step (\d+)/", prompt)
        step["k"] = int(match.group(1)) - 1 if match else step["k"]
        return input(prompt)

    if args.camera == "sim":
        steps, t = marker_steps(), [0.0]

        def scene() -> tuple[float, float, tuple[float, float]]:
            """The simulated beam at the asked angle showing the asked marker (8 mm)."""
            t[0] += 0.03
            angle, d = steps[step["k"]]
            return t[0], angle, (d * math.cos(angle), d * math.sin(angle))

        marker = Params.thesis().replace(r2=0.004)
        source = RenderedCameraSource(scene, params=marker, noise_std=3.0, seed=1)
    else:
        chosen = CameraSourceConfig.from_spec(args.camera) if args.camera else None
        try:
            source = (chosen or (rig.camera_source if rig else CameraSourceConfig())).open()
        except Exception as exc:  # no camera, no picamera2 module, unreadable file
            print(f"flyingball calibrate: cannot open the camera {spec}: {exc}", file=sys.stderr)
            return 1
    print(f"camera: {spec}")
    try:
        result = run_terminal_calibration(source, detector, ask, print, samples=args.samples)
    except (RuntimeError, EOFError) as exc:
        print(f"flyingball calibrate: {exc or 'no input'}; nothing saved", file=sys.stderr)
        return 1
    finally:
        source.close()
    save_calibration(path, result)
    print(f"saved [camera] (homography of {result.date}) to {path}")
    return 0


def _cmd_check_rig(args: argparse.Namespace) -> int:
    from server.rig.check import emulated_probe, hardware_probe, report, run_checks
    from server.rig.config import RigConfig
    from server.rig.loop_delay import TABLE, save_loop_delay

    config = RigConfig.load(args.config) if args.config else None
    if args.rig == "emulated":
        probe = emulated_probe(config)
    else:
        if args.config:
            raise ValueError("--config: only with --rig emulated (CONFIG is the rig itself)")
        config = RigConfig.load(args.rig)
        probe = hardware_probe(config)
    if args.write and config is None:
        raise ValueError(
            "--write: needs a rig config (--rig CONFIG, or --config with --rig emulated)"
        )
    try:
        results = run_checks(probe, args.frames)
    finally:
        probe.close()
    print(report(probe.label, results))
    passed = all(r.passed for r in results)
    if args.write:
        measured = next(r.measured for r in results if r.name == "loop delay")
        if measured is None:
            print(f"not saved: the loop delay was not measured ({config.path} keeps what it had)")
            return 1
        source = "emulated" if args.rig == "emulated" else "hardware"
        save_loop_delay(config.path, measured, source, config.camera_source)
        print(
            f"saved [{TABLE}] to {config.path}; exercise 7 at this delay: flyingball run "
            f"--preset ex07-delay-and-the-rounded-end --config {config.path}"
        )
    return 0 if passed else 1


def _positive(text: str) -> float:
    """argparse type: a positive finite number of seconds."""
    value = float(text)
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _numbers(text: str) -> tuple[float, ...]:
    """argparse type: comma-separated numbers."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        message = f"expected numbers separated by commas, got {text!r}"
        raise argparse.ArgumentTypeError(message) from None


def _measurement_parser(sub: Any, name: str, helps: str) -> argparse.ArgumentParser:
    """The options identify-ball and identify-torque share (like identify's)."""
    meas = sub.add_parser(name, help=helps)
    meas.add_argument("--rig", default="emulated", metavar="emulated|CONFIG",
                      help="emulated, or the rig config TOML of the real rig")  # fmt: skip
    meas.add_argument("--config", help="with --rig emulated: emulate this rig config")
    meas.add_argument("--params", help="with --rig emulated: its physical parameters (TOML)")
    meas.add_argument("--torque-scale", type=_positive, default=1.0,
                      help="with --rig emulated: shaft torque / reported torque")  # fmt: skip
    meas.add_argument("--seed", type=int, default=0, help="with --rig emulated: camera noise")
    meas.add_argument("--save", metavar="CONFIG", help="store the result in this rig config")
    meas.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    return meas


def _cmd_set_password(args: argparse.Namespace) -> int:
    import getpass
    from pathlib import Path

    from server.api.auth import write_password_file

    if args.stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = getpass.getpass("teacher password: ")
        if password != getpass.getpass("again: "):
            print("flyingball set-password: error: the passwords differ", file=sys.stderr)
            return 1
    path = write_password_file(Path(args.data_dir), password)
    print(f"stored the hashed teacher password in {path}")
    return 0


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
    run.add_argument(
        "--solution",
        action="store_true",
        help="apply the preset's reference solution (lab_exercises/solutions.toml)",
    )
    run.add_argument("--duration", type=float, help="seconds (default: the program's length)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--out", help="directory for run.csv, summary.json and plot.png")
    run.add_argument(
        "--rig", choices=("sim", "emulated"), default="sim",
        help="sim: the model; emulated: the real driver code over a virtual CAN bus",
    )  # fmt: skip
    run.add_argument("--params", help="TOML file of physical parameters")
    run.add_argument(
        "--config", metavar="RIG_CONFIG",
        help="run as this rig: its model and the camera delay check-rig --write measured "
        "(sensor.latency, sensor.frame_period; --set wins)",
    )  # fmt: skip
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_run)
    srv = sub.add_parser("serve", help="the lab server: web page, API and 3D view")
    rig = srv.add_mutually_exclusive_group()
    rig.add_argument("--sim", action="store_true", help="the simulated rig (the default)")
    rig.add_argument(
        "--rig", metavar="sim|emulated|CONFIG",
        help="sim, emulated (the real driver and detector, no hardware) or the rig config "
        "TOML of the real rig",
    )  # fmt: skip
    srv.add_argument(
        "--config", metavar="FILE", help="with --rig emulated: try this rig config's motor, "
        "camera and [model] before the hardware exists",
    )  # fmt: skip
    srv.add_argument("--host", default="0.0.0.0")
    srv.add_argument("--port", type=int, default=8000)
    srv.add_argument("--viser-port", type=int, default=8080, help="port of the 3D view")
    srv.add_argument("--data-dir", default="data", help="recordings, teacher presets, password")
    srv.add_argument("--preset", help="exercise to start with (default: thesis-pid)")
    srv.set_defaults(func=_cmd_serve)
    ident = sub.add_parser("identify", help="fit the beam's I1 and b1 (thesis chapter 4)")
    ident.add_argument("--rig", default="sim", metavar="sim|emulated|CONFIG",
                       help="sim, emulated, or the rig config TOML of the real rig")  # fmt: skip
    ident.add_argument("--out", metavar="DIR", help="directory for identification.png (Fig. 4.2)")
    ident.add_argument("--save", metavar="CONFIG", help="store the result in this rig config")
    ident.add_argument("--params", help="TOML file of physical parameters (sim and emulated)")
    ident.add_argument("--hold", type=_positive, default=1.0, help="seconds per torque level")
    ident.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    ident.set_defaults(func=_cmd_identify)
    ball = _measurement_parser(sub, "identify-ball", "measure the ball's rolling friction b2")
    ball.add_argument("--tilts", type=_numbers, metavar="RAD,RAD,...",
                      help="beam tilts of the releases, rad (default: +-0.04, +-0.07)")  # fmt: skip
    ball.set_defaults(func=_cmd_identify_ball)
    torque = _measurement_parser(
        sub, "identify-torque", "check the torque constant against the ball's static moment"
    )
    torque.add_argument("--positions", type=_numbers, metavar="M,M,...",
                        help="ball positions on the level beam, m, measured after the beam "
                        "alone (default: -0.06,0,0.06)")  # fmt: skip
    torque.add_argument("--tolerance", type=_positive, metavar="FRACTION",
                        help="the lab's tolerance of the torque constant (0.1)")  # fmt: skip
    torque.set_defaults(func=_cmd_identify_torque)
    cal = sub.add_parser("calibrate", help="guided camera homography calibration (terminal)")
    cal.add_argument("--config", required=True, help="rig config TOML to store [camera] in")
    cal.add_argument("--camera", metavar="picamera2|opencv:INDEX|video:FILE|sim",
                     help="camera to use (default: the config's [camera_source])")  # fmt: skip
    cal.add_argument("--samples", type=int, default=15, help="detections per marker step")
    cal.set_defaults(func=_cmd_calibrate)
    chk = sub.add_parser("check-rig", help="self-test: motor, encoder, camera, detection, H")
    chk.add_argument("--rig", default="emulated", metavar="emulated|CONFIG",
                     help="emulated, or the rig config TOML of the real rig")  # fmt: skip
    chk.add_argument("--config", help="with --rig emulated: use this config's tables")
    chk.add_argument("--frames", type=int, default=60, help="camera frames to measure")
    chk.add_argument(
        "--write", action="store_true",
        help="store the measured loop delay as [loop_delay] in the rig config (CONFIG, or "
        "--config with --rig emulated), and an opencv camera's [camera_source] latency",
    )  # fmt: skip
    chk.set_defaults(func=_cmd_check_rig)
    pw = sub.add_parser("set-password", help="store the teacher password (hashed) in the data dir")
    pw.add_argument("--data-dir", default="data", help="the data dir `serve` uses")
    pw.add_argument("--stdin", action="store_true", help="read the password from standard input")
    pw.set_defaults(func=_cmd_set_password)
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
