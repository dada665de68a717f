"""The beam's motor: a moteus controller driven through mjbots' ``moteus`` library.

The library is the only protocol implementation here (frames are built by
``Controller.make_position`` / ``make_stop`` and decoded by the library's parser); this
module converts at the boundary between our SI beam coordinates (rad, rad/s, N m;
0 = beam level, counter-clockwise positive) and moteus units (revolutions of the motor,
rev/s, N m), and turns the controller's fault and timeout modes into a latched
:class:`MotorFault` that names the cause.

Every tick commands the controller once: one ``transport.cycle([...])`` that commands
and queries position, velocity, torque, mode, fault, voltage and temperature
(``query=True``). Reading the state without commanding is a query-only cycle
(:meth:`MoteusMotor.query`), which the rig uses for the encoder at the start of a tick.
Every position-mode command carries the watchdog timeout, so a loop that dies leaves
the controller in its timeout mode within ``watchdog_timeout`` seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import moteus
from moteus import multiplex as mp

from server.rig.base import RigFault
from server.rig.motor_config import TWO_PI, MotorConfig
from server.rig_io import MotorCommand

#: moteus fault codes (register 0x00f) and their names, from the moteus register
#: reference (docs/protocol/registers.md, "0x00f - Fault code") and fw/error.h.
FAULT_NAMES: dict[int, str] = {
    32: "calibration fault",
    33: "motor driver fault",
    34: "over voltage",
    35: "encoder fault",
    36: "motor not configured",
    37: "pwm cycle overrun",
    38: "over temperature",
    39: "outside limit",
    40: "under voltage",
    41: "config changed",
    42: "theta invalid",
    43: "position invalid",
    44: "driver enable fault",
    45: "stop position deprecated",
    46: "timing violation",
    47: "bemf feedforward no accel",
    48: "invalid limits",
    # Codes 96-103 are reported in normal modes: which limit is capping the output.
    96: "limited by servo.max_velocity",
    97: "limited by servo.max_power_W",
    98: "limited by the maximum system voltage",
    99: "limited by servo.max_current_A",
    100: "limited by servo.fault_temperature",
    101: "limited by servo.motor_fault_temperature",
    102: "limited by the commanded maximum torque",
    103: "limited by servopos.position_min/max",
}


def fault_name(code: int) -> str:
    """Name of a moteus fault code ("none" for 0)."""
    if code == 0:
        return "none"
    return FAULT_NAMES.get(code, "unknown fault")


def mode_name(mode: int) -> str:
    """Name of a moteus mode (register 0x000), lower case as moteus documents them."""
    try:
        return moteus.Mode(mode).name.lower()
    except ValueError:
        return "preparing" if mode in (2, 3, 4) else f"mode {mode}"


# -- zero and direction calibration ----------------------------------------------------------


def calibrate_zero(
    level: Sequence[float], turned: Sequence[float], min_turn: float = 0.2
) -> tuple[float, int]:
    """Zero offset (rad) and direction from raw motor angles (rad, ``MotorState.raw_position``).

    ``level``: readings with the beam held level; ``turned``: readings after turning the
    beam by hand in the positive (counter-clockwise, as seen by the camera) direction by
    at least ``min_turn`` rad.
    """
    if not level or not turned:
        raise ValueError("calibrate_zero: need at least one level and one turned reading")
    zero = math.fsum(level) / len(level)
    spread = max(level) - min(level)
    if spread > 0.05:
        raise ValueError(
            f"level readings: must agree within 0.05 rad (the beam moved), spread {spread:.3f}"
        )
    turn = math.fsum(turned) / len(turned) - zero
    if abs(turn) < min_turn:
        raise ValueError(
            f"turned readings: the beam must be turned by at least {min_turn:g} rad, "
            f"got {turn:+.3f} rad"
        )
    return zero, 1 if turn > 0 else -1


# -- state and faults ----------------------------------------------------------------------


@dataclass(frozen=True)
class MotorState:
    """One reading of the controller, in beam coordinates (SI)."""

    theta: float  # beam angle, rad (0 = level)
    theta_dot: float  # rad/s
    torque: float  # torque on the beam the controller reports, N m
    mode: int  # moteus mode (register 0x000)
    fault: int  # moteus fault code (register 0x00f), 0 = none
    temperature: float  # board temperature, deg C
    voltage: float  # bus voltage, V
    raw_position: float  # motor angle before direction and zero, rad

    @property
    def mode_name(self) -> str:
        return mode_name(self.mode)

    @property
    def fault_name(self) -> str:
        return fault_name(self.fault)

    @property
    def ok(self) -> bool:
        """False in the controller's fault or timeout mode."""
        return self.mode not in (moteus.Mode.FAULT, moteus.Mode.TIMEOUT)

    def describe_fault(self) -> str:
        """What users see: e.g. ``"fault 33: motor driver fault"`` ("" when ok)."""
        if self.mode == moteus.Mode.FAULT:
            return f"fault {self.fault}: {self.fault_name}"
        if self.mode == moteus.Mode.TIMEOUT:
            return "timeout (mode 11): the controller's command watchdog expired"
        return ""


class MotorFault(RigFault):
    """The motor was stopped: controller fault or timeout, CAN timeout, or a limit trip."""

    def __init__(self, message: str, state: MotorState | None = None) -> None:
        super().__init__(message)
        self.state = state


# -- the driver ----------------------------------------------------------------------------


def make_transport(kind: str = "fdcanusb", **kwargs: Any) -> moteus.Transport:
    """A moteus transport: ``"fdcanusb"`` (USB adapter; ``path=``) or ``"pythoncan"``.

    ``pythoncan`` passes ``kwargs`` to ``can.Bus`` (default socketcan ``can0``). Call it
    inside a running event loop: the fdcanusb transport binds to it.
    """
    if kind == "fdcanusb":
        return moteus.Fdcanusb(**kwargs)
    if kind == "pythoncan":
        kwargs.setdefault("interface", "socketcan")
        kwargs.setdefault("channel", "can0")
        return moteus.PythonCan(**kwargs)
    raise ValueError(f"transport kind: must be 'fdcanusb' or 'pythoncan', got {kind!r}")


def _query_resolution() -> moteus.QueryResolution:
    qr = moteus.QueryResolution()
    qr.temperature = mp.INT16  # 0.1 deg C instead of the default 1 deg C
    qr.voltage = mp.INT16
    return qr


class MoteusMotor:
    """Async driver of one moteus controller; one ``transport.cycle`` per :meth:`cycle`.

    After a fault, a timeout or a limit trip the driver sends a stop and stays latched:
    every further command raises :class:`MotorFault` until :meth:`clear_fault`
    (an operator action). Stop commands always go through.
    """

    def __init__(self, transport: Any, config: MotorConfig | None = None) -> None:
        if transport is None:
            raise ValueError("transport: pass a moteus transport (it is never auto-detected)")
        self.transport = transport
        self.config = config or MotorConfig()
        self.limits = self.config.command_limits()
        self.controller = moteus.Controller(
            id=self.config.controller_id, transport=transport, query_resolution=_query_resolution()
        )
        self.fault = ""  # latched fault message, "" when clear
        self.last_state: MotorState | None = None

    # -- command translation (no I/O) -----------------------------------------------------
    def make_command(self, cmd: MotorCommand) -> moteus.Command:
        """The moteus command (with query) for one tick; :class:`CommandRefused` (a
        ``ValueError``) when the motor would not take it (its config's limits)."""
        if cmd.stop:
            return self.controller.make_stop(query=True)
        cfg = self.config
        self.limits.check(cmd)
        limit = min(cmd.max_torque, cfg.torque_limit)
        d = cfg.direction
        ff = d * min(max(cmd.torque, -limit), limit)
        common = dict(
            feedforward_torque=ff,
            maximum_torque=limit,
            watchdog_timeout=cfg.watchdog_timeout,
            query=True,
        )
        if cmd.position is None:  # torque mode: position mode with zero gains
            return self.controller.make_position(
                position=math.nan, kp_scale=0.0, kd_scale=0.0, **common
            )
        kp_scale = cmd.kp / cfg.kp_max
        kd_scale = cmd.kd / cfg.kd_max
        return self.controller.make_position(
            position=(cfg.zero_offset + d * cmd.position) / TWO_PI,
            velocity=d * cmd.velocity / TWO_PI,
            kp_scale=kp_scale,
            kd_scale=kd_scale,
            **common,
        )

    def parse_state(self, values: Mapping[int, Any]) -> MotorState:
        """Beam-side state from the library's decoded reply registers."""
        cfg = self.config
        d = cfg.direction
        raw = TWO_PI * values.get(moteus.Register.POSITION, math.nan)
        return MotorState(
            theta=d * (raw - cfg.zero_offset),
            theta_dot=d * TWO_PI * values.get(moteus.Register.VELOCITY, math.nan),
            torque=d * values.get(moteus.Register.TORQUE, math.nan),
            mode=int(values.get(moteus.Register.MODE, -1)),
            fault=int(values.get(moteus.Register.FAULT, 0)),
            temperature=values.get(moteus.Register.TEMPERATURE, math.nan),
            voltage=values.get(moteus.Register.VOLTAGE, math.nan),
            raw_position=raw,
        )

    # -- I/O ------------------------------------------------------------------------------
    async def cycle(self, cmd: MotorCommand) -> MotorState:
        """Command and read the controller in one round trip; MotorFault when it trips."""
        if self.fault and not cmd.stop:
            raise MotorFault(f"motor stopped: {self.fault}", self.last_state)
        state = await self._exchange(self.make_command(cmd))
        await self._check(state, limits=not cmd.stop)
        return state

    async def query(self) -> MotorState:
        """Read the controller without commanding it (a query-only cycle: nothing is
        written, so the active command and its watchdog run on). MotorFault like
        :meth:`cycle` when the controller reports a fault or timeout, or a beam it is
        driving (position mode) breaks the angle or velocity limit."""
        state = await self._exchange(self.controller.make_query())
        await self._check(state, limits=state.mode == moteus.Mode.POSITION)
        return state

    async def _check(self, state: MotorState, limits: bool) -> None:
        """Keep ``state`` as the last one; trip on a fault, a timeout or (``limits``) a
        limit break."""
        self.last_state = state
        problem = state.describe_fault() or (
            self.config.limit_error(state.theta, state.theta_dot) if limits else ""
        )
        if problem:
            await self._trip(problem)
            raise MotorFault(problem, state)

    async def stop(self) -> MotorState:
        """Stop mode (clears the controller's fault or timeout, not the driver's latch)."""
        state = await self._exchange(self.controller.make_stop(query=True))
        self.last_state = state
        return state

    def clear_fault(self) -> None:
        """Operator action: accept commands again after a trip."""
        self.fault = ""

    async def _exchange(self, command: moteus.Command) -> MotorState:
        cfg = self.config
        try:
            replies = await asyncio.wait_for(self.transport.cycle([command]), cfg.reply_timeout)
        except TimeoutError:
            problem = (
                f"CAN timeout: no reply from moteus id {cfg.controller_id} "
                f"within {cfg.reply_timeout * 1e3:g} ms"
            )
            await self._trip(problem, expect_reply=False)
            raise MotorFault(problem, self.last_state) from None
        for reply in replies:
            if getattr(reply, "id", None) == cfg.controller_id:
                return self.parse_state(reply.values)
        problem = f"CAN: no reply from moteus id {cfg.controller_id} in the cycle"
        await self._trip(problem, expect_reply=False)
        raise MotorFault(problem, self.last_state)

    async def _trip(self, problem: str, expect_reply: bool = True) -> None:
        """Latch the fault and send a stop; never raises (the motor may be unreachable)."""
        self.fault = problem
        stop = self.controller.make_stop(query=expect_reply)
        with contextlib.suppress(Exception):  # best effort: the fault is what we report
            await asyncio.wait_for(self.transport.cycle([stop]), self.config.reply_timeout)


class SyncMoteusMotor:
    """The async driver for a plain synchronous loop: a private event loop per instance.

    Each call runs ``loop.run_until_complete`` on a loop that lives as long as this
    object, so the library's notifier and futures stay bound to one loop; create and use
    the object from the loop's thread only.
    """

    def __init__(self, config: MotorConfig, make: Callable[[], Any] = make_transport) -> None:
        self._loop = asyncio.new_event_loop()

        async def open_motor() -> MoteusMotor:
            return MoteusMotor(make(), config)

        self.motor = self._loop.run_until_complete(open_motor())

    @property
    def config(self) -> MotorConfig:
        return self.motor.config

    @property
    def fault(self) -> str:
        return self.motor.fault

    def cycle(self, cmd: MotorCommand) -> MotorState:
        return self._loop.run_until_complete(self.motor.cycle(cmd))

    def query(self) -> MotorState:
        return self._loop.run_until_complete(self.motor.query())

    def stop(self) -> MotorState:
        return self._loop.run_until_complete(self.motor.stop())

    def clear_fault(self) -> None:
        self.motor.clear_fault()

    def close(self) -> None:
        """Send a best-effort stop, close the transport and the event loop."""
        if self._loop.is_closed():
            return
        try:
            self._loop.run_until_complete(self.motor._trip("closed", expect_reply=False))
        finally:
            self.motor.transport.close()
            self._loop.close()

    def __enter__(self) -> SyncMoteusMotor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
