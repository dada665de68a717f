"""A simulated moteus controller on python-can's ``virtual`` bus, driven by ``sim.Plant``.

It answers the real CAN-FD frames the ``moteus`` library sends (host side:
``moteus.PythonCan(interface="virtual", channel=NAME)``), so the unchanged driver of
:mod:`server.rig.motor` runs with no hardware. Frames are decoded with the library's
``moteus.parse_registers`` and replies are encoded with its own ``WriteCombiner`` and
``Writer`` (reply subframes ``0x20``), sent from ``source = controller id`` to the
host with arbitration id ``dest | source << 8`` and padded with ``0x50`` to a CAN-FD
length, as the firmware does.

What it models (in moteus units: revolutions, rev/s, N m, at the motor shaft):

- stop mode (0): no torque; clears a fault or timeout;
- position mode (10): ``kp kp_scale (p_ref - p) + kd min(kd_scale, kp_scale) (v_ref - v)
  + feedforward``, limited to the command's ``maximum_torque`` and the controller's
  ``torque_limit``; ``p_ref`` advances at the commanded velocity; a NaN position holds
  no position error (torque mode). Registers a command omits take moteus's defaults
  (kp/kd scale 1, feedforward 0). No integrator (keep ``servo.pid_position.ki = 0``);
- the command watchdog (register 0x027; 0 = ``default_timeout``, NaN = none): on expiry
  the mode becomes TIMEOUT (11), latched until a stop, damping the beam like
  ``servo.timeout_mode = 12`` (``-kd v`` limited to ``timeout_max_torque``);
- faults: :meth:`inject_fault` puts it in FAULT (1) with that code until a stop;
- CAN trouble: :meth:`drop_replies` swallows the next ``n`` replies, :attr:`silent`
  stops answering altogether (commands are still applied, as a lost reply would be);
- a torque-constant error: the shaft gets ``torque_scale`` times the torque the
  controller computes and reports (1: exact), which ``flyingball identify-torque`` finds.

The physics runs in lockstep (``advance(dt)``, called by the test or the loop's
virtual clock: deterministic) or in real time in its own thread (``realtime=True``).
The motor shaft is the beam: ``direction`` and ``zero_offset`` map the plant's beam
angle to the shaft position the controller reports.
"""

from __future__ import annotations

import io
import math
import threading
import time
from collections import deque
from typing import Any

import can
import moteus
from moteus import multiplex as mp
from moteus.protocol import Writer

from server.rig.motor_config import MotorConfig
from sim import Params, Plant

TWO_PI = 2.0 * math.pi
#: the driver's reply timeout against this emulator, s: it answers from a Python thread
#: that a loaded machine can hold up (a real controller answers in < 1 ms); 0.5 s was
#: exceeded in 2 of 3 emulated 30 s runs at nice 10 on a 2-core machine at load 9, so the
#: longest timeout MotorConfig allows
REPLY_TIMEOUT = 1.0
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_HOST_MASK = 0x7F
R = moteus.Register

#: How each readable register is encoded (the inverse of ``moteus.scale_register``).
_ENCODERS = {
    R.MODE: Writer.write_int,
    R.POSITION: Writer.write_position,
    R.VELOCITY: Writer.write_velocity,
    R.TORQUE: Writer.write_torque,
    R.Q_CURRENT: Writer.write_current,
    R.D_CURRENT: Writer.write_current,
    R.POWER: Writer.write_power,
    R.MOTOR_TEMPERATURE: Writer.write_temperature,
    R.TRAJECTORY_COMPLETE: Writer.write_int,
    R.HOME_STATE: Writer.write_int,
    R.VOLTAGE: Writer.write_voltage,
    R.TEMPERATURE: Writer.write_temperature,
    R.FAULT: Writer.write_int,
}


def lost_beam_plant(params: Params | None = None) -> Plant:
    """A plant of the beam alone (ball contact "lost"), at rest and level."""
    return Plant(params, x0={"contact": "lost", "theta": 0.0, "theta_dot": 0.0})


class EmulatedMoteus:
    """One emulated moteus controller answering on a python-can virtual channel."""

    def __init__(
        self,
        channel: str,
        plant: Plant | None = None,
        *,
        controller_id: int = 1,
        kp: float = MotorConfig.moteus_kp,  # servo.pid_position.kp, N m/rev
        kd: float = MotorConfig.moteus_kd,  # servo.pid_position.kd, N m s/rev
        torque_limit: float = 1.0,  # largest torque the controller delivers, N m
        default_timeout: float = 0.1,  # servo.default_timeout_s, s
        timeout_max_torque: float = 0.2,  # servo.timeout_max_torque_Nm, N m
        direction: int = 1,
        zero_offset: float = 0.0,  # shaft angle with the beam level, rad
        torque_scale: float = 1.0,  # actual shaft torque / reported torque
        temperature: float = 31.5,  # board temperature, deg C
        voltage: float = 24.0,  # bus voltage, V
        control_period: float = 2.5e-4,  # torque update period under feedback, s
        realtime: bool = False,
        realtime_period: float = 1e-3,  # physics step of the real-time thread, s
    ) -> None:
        if not 1 <= controller_id <= 126:
            raise ValueError(f"controller_id: must be within [1, 126], got {controller_id!r}")
        if direction not in (-1, 1):
            raise ValueError(f"direction: must be +1 or -1, got {direction!r}")
        for name, value in (
            ("kp", kp), ("kd", kd), ("torque_limit", torque_limit),
            ("default_timeout", default_timeout), ("timeout_max_torque", timeout_max_torque),
            ("control_period", control_period), ("realtime_period", realtime_period),
        ):  # fmt: skip
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name}: must be a positive finite number, got {value!r}")
        number = isinstance(torque_scale, int | float) and not isinstance(torque_scale, bool)
        if not (number and 0.5 <= torque_scale <= 2.0):
            raise ValueError(f"torque_scale: must be within [0.5, 2], got {torque_scale!r}")
        self.plant = plant or lost_beam_plant()
        self.controller_id = controller_id
        self.kp, self.kd = kp, kd
        self.torque_limit = torque_limit
        self.default_timeout = default_timeout
        self.timeout_max_torque = timeout_max_torque
        self.direction, self.zero_offset = direction, zero_offset
        self.torque_scale = torque_scale
        self.temperature, self.voltage = temperature, voltage
        self.control_period = control_period
        self.t = 0.0  # emulator clock, s
        self.mode = int(moteus.Mode.STOPPED)
        self.fault = 0
        self.torque = 0.0  # last shaft torque the controller computed and reports, N m
        self.silent = False
        self.received: deque[can.Message] = deque(maxlen=64)  # newest frames addressed to us
        self.commands = 0  # frames applied
        self._drop = 0
        self._cmd: dict[int, float] = {}
        self._cmd_t = 0.0
        self._deadline = math.inf
        self._lock = threading.RLock()
        self.channel = channel
        self._bus = can.Bus(interface="virtual", channel=channel, fd=True)
        self._running = True
        self._reader = threading.Thread(
            target=self._serve, name=f"moteus-emu-{channel}", daemon=True
        )
        self._reader.start()
        self._ticker: threading.Thread | None = None
        if realtime:
            self._ticker = threading.Thread(
                target=self._run_realtime, args=(realtime_period,), daemon=True
            )
            self._ticker.start()

    # -- test and fault-injection API ----------------------------------------------------
    def inject_fault(self, code: int) -> None:
        """Enter FAULT (mode 1) with ``code`` (e.g. 33 motor driver fault) until a stop."""
        if not 1 <= code <= 255:
            raise ValueError(f"fault code: must be within [1, 255], got {code!r}")
        with self._lock:
            self.mode, self.fault = int(moteus.Mode.FAULT), code

    def drop_replies(self, n: int) -> None:
        """Swallow the next ``n`` replies (the commands still act)."""
        if n < 0:
            raise ValueError(f"n: must be >= 0, got {n!r}")
        with self._lock:
            self._drop = n

    def make_transport(self) -> moteus.Transport:
        """The host side of this channel: the transport the moteus library talks through."""
        return moteus.PythonCan(interface="virtual", channel=self.channel)

    @property
    def shaft_position(self) -> float:
        """Shaft angle, rad."""
        return self.zero_offset + self.direction * self.plant.th

    @property
    def shaft_velocity(self) -> float:
        return self.direction * self.plant.thd

    # -- physics --------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Run the physics ``dt`` seconds under the current command (lockstep mode)."""
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
        with self._lock:
            t_end = self.t + dt
            while self.t < t_end - 1e-12:
                h = t_end - self.t
                if self.mode == moteus.Mode.POSITION and self._deadline < t_end:
                    h = max(self._deadline - self.t, 0.0)
                    if h <= 1e-12:
                        self.mode = int(moteus.Mode.TIMEOUT)
                        continue
                if self._has_feedback():
                    h = min(h, self.control_period)
                tau = self._shaft_torque()
                self.torque = tau
                self.plant.step(self.direction * self.torque_scale * tau, h)
                self.t += h

    def _has_feedback(self) -> bool:
        if self.mode == moteus.Mode.TIMEOUT:
            return True
        if self.mode != moteus.Mode.POSITION:
            return False
        kp_s, kd_s = self._scales()
        return kp_s != 0.0 or kd_s != 0.0

    def _scales(self) -> tuple[float, float]:
        kp_s = self._cmd.get(R.COMMAND_KP_SCALE, 1.0)
        kd_s = min(self._cmd.get(R.COMMAND_KD_SCALE, 1.0), kp_s)
        return kp_s, kd_s

    def _shaft_torque(self) -> float:
        """The torque law of the current mode, N m at the shaft."""
        p, v = self.shaft_position / TWO_PI, self.shaft_velocity / TWO_PI
        if self.mode == moteus.Mode.TIMEOUT:
            lim = min(self.timeout_max_torque, self.torque_limit)
            return min(max(-self.kd * v, -lim), lim)
        if self.mode != moteus.Mode.POSITION:
            return 0.0
        c = self._cmd
        kp_s, kd_s = self._scales()
        v_ref = c.get(R.COMMAND_VELOCITY, 0.0)
        v_ref = 0.0 if math.isnan(v_ref) else v_ref
        p_cmd = c.get(R.COMMAND_POSITION, 0.0)
        tau = c.get(R.COMMAND_FEEDFORWARD_TORQUE, 0.0) + self.kd * kd_s * (v_ref - v)
        if not math.isnan(p_cmd):
            tau += self.kp * kp_s * (p_cmd + v_ref * (self.t - self._cmd_t) - p)
        lim = c.get(R.COMMAND_POSITION_MAX_TORQUE, math.nan)
        lim = self.torque_limit if math.isnan(lim) else min(lim, self.torque_limit)
        return min(max(tau, -lim), lim)

    def _run_realtime(self, period: float) -> None:
        last = time.monotonic()
        while self._running:
            time.sleep(period)
            now = time.monotonic()
            self.advance(now - last)
            last = now

    # -- CAN ------------------------------------------------------------------------------
    def _serve(self) -> None:
        while self._running:
            try:
                msg = self._bus.recv(timeout=0.05)
            except Exception:
                return
            if msg is None or msg.is_error_frame:
                continue
            dest = msg.arbitration_id & _HOST_MASK
            if dest != self.controller_id:
                continue
            reply = self.handle(msg)
            if reply is not None:
                self._bus.send(reply)

    def handle(self, msg: can.Message) -> can.Message | None:
        """Apply one frame addressed to us; the reply frame when one is due."""
        parsed = moteus.parse_registers(bytes(msg.data))
        with self._lock:
            self.received.append(msg)
            if R.MODE in parsed.command:
                self._apply(parsed.command)
            if not msg.arbitration_id & 0x8000 or not parsed.query:
                return None
            if self.silent:
                return None
            if self._drop:
                self._drop -= 1
                return None
            data = self._encode_reply(parsed.query)
        source = (msg.arbitration_id >> 8) & _HOST_MASK
        prefix = (msg.arbitration_id >> 16) & 0x1FFF
        arb = source | (self.controller_id << 8) | (prefix << 16)
        size = next(n for n in _FD_LENGTHS if n >= len(data))
        return can.Message(
            arbitration_id=arb,
            is_extended_id=arb > 0x7FF,
            data=data + b"\x50" * (size - len(data)),
            is_fd=True,
            bitrate_switch=True,
        )

    def _apply(self, writes: dict[int, Any]) -> None:
        self.commands += 1
        mode = int(writes[R.MODE])
        if mode == moteus.Mode.STOPPED:
            self.mode, self.fault, self._deadline = mode, 0, math.inf
            return
        if self.mode in (moteus.Mode.FAULT, moteus.Mode.TIMEOUT):
            return  # latched until a stop, as the firmware does
        if mode != moteus.Mode.POSITION:
            return  # other modes are not emulated: ignore as a non-moteus command
        self.mode = mode
        self._cmd = {k: v for k, v in writes.items() if k != R.MODE}
        self._cmd_t = self.t
        timeout = self._cmd.get(R.COMMAND_TIMEOUT, 0.0)
        if timeout == 0.0:
            timeout = self.default_timeout
        self._deadline = math.inf if math.isnan(timeout) else self.t + timeout

    def _values(self) -> dict[int, float]:
        return {
            R.MODE: self.mode,
            R.POSITION: self.shaft_position / TWO_PI,
            R.VELOCITY: self.shaft_velocity / TWO_PI,
            R.TORQUE: self.torque,
            R.Q_CURRENT: 0.0,
            R.D_CURRENT: 0.0,
            R.POWER: 0.0,
            R.MOTOR_TEMPERATURE: math.nan,
            R.TRAJECTORY_COMPLETE: 0,
            R.HOME_STATE: 0,
            R.VOLTAGE: self.voltage,
            R.TEMPERATURE: self.temperature,
            R.FAULT: self.fault,
        }

    def _encode_reply(self, query: list[tuple[int, int]]) -> bytes:
        """Reply subframes for the queried registers, with the library's encoder."""
        buf = io.BytesIO()
        writer = Writer(buf)
        values = self._values()
        wanted = dict(query)
        known = sorted(r for r in wanted if r in _ENCODERS)
        runs: list[list[int]] = []
        for reg in known:
            if runs and reg == runs[-1][-1] + 1:
                runs[-1].append(reg)
            else:
                runs.append([reg])
        for run in runs:
            combiner = mp.WriteCombiner(writer, mp.REPLY_BASE, run[0], [wanted[r] for r in run])
            for reg in run:
                if combiner.maybe_write():
                    _ENCODERS[reg](writer, values[reg], wanted[reg])
        for reg in sorted(set(wanted) - set(known)):  # registers we do not emulate
            writer.write_int8(mp.READ_ERROR)
            writer.write_varuint(reg)
            writer.write_varuint(1)
        return buf.getvalue()

    # -- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        self._running = False
        for thread in (self._ticker, self._reader):
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout=1.0)
        self._bus.shutdown()

    def __enter__(self) -> EmulatedMoteus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
