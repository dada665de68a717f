"""The emulated rig: the unchanged HardwareRig against the emulated moteus controller and a
rendered camera, in lockstep with the loop's virtual clock."""

from __future__ import annotations

import itertools
import math
import threading
import time
import uuid

import can
import moteus
import numpy as np
import pytest

from server.lab import LabCore
from server.loop import run_for_life, run_realtime
from server.presets import Preset
from server.rig.base import RigFault
from server.rig.camera import RenderedCameraSource
from server.rig.detect import BallDetector
from server.rig.emulated import EXACT, CameraEffects, build_emulated_rig
from server.rig.hardware import HardwareRig
from server.rig.moteus_emu import REPLY_TIMEOUT, EmulatedMoteus, lost_beam_plant
from server.rig.motor import MotorConfig, SyncMoteusMotor
from server.rig.simrig import SimRig
from server.rig_io import MotorCommand
from sim.camera import CameraModel
from sim.params import Params
from sim.plant import Plant
from sim.sensors import SensorSettings

P = 0.005  # loop period, s
R = moteus.Register
AT_REST = {"contact": "flat", "theta": 0.0, "theta_dot": 0.0, "d": 0.0, "d_dot": 0.0}
BALANCE = Preset.from_dict({"name": "x", "modes": ["hold", "balance"]})


@pytest.fixture
def rigs(closer):
    """Builds emulated rigs (closed by ``closer``)."""

    def build(**kw):
        rig = build_emulated_rig(**{"effects": EXACT, **kw})  # exact timing unless asked
        closer.append(rig.close)
        return rig

    return build


def tick(rig, k, cmd=None):
    r = rig.read(k * P)
    rig.command(cmd or MotorCommand(torque=0.0))
    rig.advance((k + 1) * P)
    return r


class StepClock:
    """A fake ``perf_counter`` for ``run_realtime``: every call moves it on by 0.1 ms."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 1e-4
        return self.t


class LateClock(StepClock):
    """A :class:`StepClock` whose ``late(dt)`` makes the next tick start ``dt`` late (the
    jump lands on the call after the loop's re-base check)."""

    def __init__(self) -> None:
        super().__init__()
        self._jumps: list[float] = []

    def late(self, dt: float) -> None:
        self._jumps = [0.0, dt]

    def __call__(self) -> float:
        if self._jumps:
            self.t += self._jumps.pop(0)
        return super().__call__()


def run_lab_until_stopped(core: LabCore, inject, at_tick: int = 10, limit: int = 100):
    """``run_realtime`` on a fake clock; ``inject()`` after tick ``at_tick``."""
    stop = threading.Event()
    ticks = []

    def on_tick(sample, stats):
        ticks.append(sample["t"])
        if len(ticks) == at_tick:
            inject()
        if len(ticks) >= limit:
            stop.set()

    stats = run_realtime(core, stop, on_tick=on_tick, clock=StepClock())
    return stats, ticks


def test_a_torque_command_shows_in_the_encoder_at_the_next_tick(rigs):
    rig = rigs(x0=AT_REST)
    ref = Plant(Params.thesis(), x0=AT_REST)
    tau = 0.05
    for k in range(10):
        r = tick(rig, k)
        assert r.theta == 0.0 and r.theta_dot == 0.0  # ball centred, level beam: at rest
        ref.step(0.0, P)
    r = tick(rig, 10, MotorCommand(torque=tau))
    assert r.theta_dot == 0.0  # the command of this tick has not acted yet
    ref.step(float(np.float32(tau)), P)  # the frame carries the torque as float32
    r = rig.read(11 * P)
    assert r.theta_dot == pytest.approx(ref.thd, abs=1e-5)  # float32 on the wire
    assert r.theta == pytest.approx(ref.th, abs=1e-6)
    assert r.theta_dot > 0.05  # ~ tau * P / (I1 + ball): the beam really moved
    assert r.torque == pytest.approx(tau, rel=1e-6)
    assert r.motor_ok and r.fault == "" and r.temperature == pytest.approx(31.5, abs=0.1)


def test_under_feedback_it_follows_simrig_with_exact_sensors(rigs):
    """Same frame times, latency and encoder timing: a loop closed on the camera gives the
    same trajectory on both rigs (the emulated one renders and detects every frame)."""
    x0 = {**AT_REST, "d": 0.02}
    params = Params.thesis()
    exact = SensorSettings(
        torque_limit=params.torque_limit, noise=0.0, quantization=0.0, command_latency=0.0,
        encoder_counts=1 << 24,
    )  # fmt: skip

    def run(rig):
        rows, x = [], 0.0
        for k in range(160):
            r = rig.read(k * P)
            if r.camera is not None and r.camera.found:
                x = r.camera.x
            tau = 0.4 * (3.0 * x - r.theta) - 0.02 * r.theta_dot  # tilt the ball to the middle
            rig.command(MotorCommand(torque=tau))
            rig.advance((k + 1) * P)
            rows.append((rig.truth().d, rig.truth().theta))
        return np.array(rows)

    sim = run(SimRig(params, exact, x0=x0))
    emu = run(rigs(x0=x0))
    assert sim[-1, 0] < 0.011 and np.ptp(sim[:, 1]) > 0.05  # the ball and the beam moved
    assert np.max(np.abs(emu[:, 0] - sim[:, 0])) < 5e-5  # measured: 5 um
    assert np.max(np.abs(emu[:, 1] - sim[:, 1])) < 5e-4  # measured: 6e-5 rad


def test_the_ball_is_measured_within_1_mm_through_render_detect_and_homography(rigs):
    rig = rigs(x0={**AT_REST, "d": 0.03}, latency=0.02)
    truth = {}  # tick index -> (x, y) of the plant
    measured = {}  # frame seq -> camera measurement
    for k in range(90):  # the unheld beam tips and the ball rolls along it
        st = rig.truth()
        truth[k] = (st.x, st.y)
        r = tick(rig, k)
        if r.camera is not None:
            measured[r.camera.seq] = r.camera
            assert r.camera.t_available <= k * P + 1e-12
    assert len(measured) == 15  # exposed at 0, 30, ..., 420 ms, arrived by 445 ms
    errors = []
    xs = []
    for m in measured.values():
        assert m.found
        assert m.t_available - m.t_capture == pytest.approx(0.02, abs=1e-9)
        x, y = truth[round(m.t_capture / P)]
        errors.append(math.hypot(m.x - x, m.y - y))
        xs.append(m.x)
    assert max(errors) < 1e-3
    assert max(xs) - min(xs) > 0.005  # the ball moved across many pixels


def test_a_ball_off_the_beam_is_not_found(rigs):
    rig = rigs(x0={"contact": "lost", "theta": 0.0, "theta_dot": 0.0}, latency=0.0)
    for k in range(20):
        r = tick(rig, k)
    assert r.camera.seq == 3  # frames at 0, 30, 60, 90 ms
    assert not r.camera.found and math.isnan(r.camera.x) and math.isnan(r.camera.y)


def test_a_motor_fault_is_reported_and_stops_the_lab(rigs):
    rig = rigs(x0=AT_REST)
    for k in range(3):
        assert tick(rig, k).motor_ok
    rig.emulator.inject_fault(33)
    r = tick(rig, 3)
    assert not r.motor_ok and r.fault == "fault 33: motor driver fault"
    assert math.isfinite(r.theta)  # the encoder is still read (through stop commands)
    rig.clear_fault()  # the operator re-arms: torque commands act again
    tick(rig, 4, MotorCommand(torque=0.05))
    r = rig.read(5 * P)
    assert r.motor_ok and r.fault == "" and r.theta_dot > 0.05

    rig = rigs(x0=AT_REST)
    core = LabCore(BALANCE, rig=rig)
    stats, _ = run_lab_until_stopped(core, lambda: rig.emulator.inject_fault(33))
    # the lab stops at the first reading that shows the fault and keeps reading the encoder
    reason = "motor: fault 33: motor driver fault"
    assert core.safety == {"ok": False, "reason": reason} and stats.tripped == ""
    assert core.supervisor.mode.value == "stop"
    safety = [e for e in core.drain_events() if e["kind"] == "safety"]
    assert [e["message"] for e in safety] == [reason]
    assert rig.emulator.mode == 0  # stop mode


def test_after_a_watchdog_trip_the_loop_time_goes_on_and_a_camera_stall_levels_the_beam(rigs):
    """The loop's time is monotonic for the server's life: restarted at 0 after a trip,
    the supervisor's "ball not seen for 200 ms" rule could not fire for as long as the
    loop had run, and recordings went backwards."""
    rig = rigs(x0=AT_REST)
    balance = Preset.from_dict({"name": "x", "modes": ["hold", "balance"],
                                "initial_mode": "balance"})  # fmt: skip
    core = LabCore(balance, rig=rig)
    clock, stop = LateClock(), threading.Event()
    times, trips, stalled = [], [], []

    def on_tick(sample, stats):
        times.append(sample["t"])
        if 100 <= len(times) < 108:  # eight ticks two periods late: the watchdog trips
            clock.late(2 * P)
        again = trips and not stalled and core.supervisor.mode.value == "balance"
        if again and sample["t"] - trips[0] > 0.3:  # balancing again 0.3 s: stall the camera
            rig.camera_stalled = True
            stalled.append(sample["t"])
        if len(times) > 1000 or (stalled and core.supervisor.mode.value == "hold"):
            stop.set()

    def on_trip(why):
        trips.append(times[-1])
        core.apply({"type": "mode", "mode": "hold"})  # the student re-arms and balances
        core.apply({"type": "mode", "mode": "balance"})

    run_for_life(core, stop, on_tick, on_trip, pause=0.0, clock=clock)
    assert len(trips) == 1 and stalled
    assert all(b > a for a, b in itertools.pairwise(times))  # never back
    levelled = [e for e in core.drain_events() if e["message"] == "ball not found: beam level"]
    assert levelled and 0.0 < levelled[-1]["t"] - stalled[0] <= 0.2 + 0.03 + P


def test_a_can_timeout_is_reported_and_stops_the_lab(rigs):
    config = MotorConfig(reply_timeout=0.02)
    rig = rigs(x0=AT_REST, motor_config=config)
    assert tick(rig, 0).motor_ok
    rig.emulator.silent = True
    r = rig.read(P)
    assert not r.motor_ok
    assert r.fault == "CAN timeout: no reply from moteus id 1 within 20 ms"

    rig = rigs(x0=AT_REST, motor_config=config)
    core = LabCore(BALANCE, rig=rig)
    run_lab_until_stopped(core, lambda: setattr(rig.emulator, "silent", True))
    reason = "motor: CAN timeout: no reply from moteus id 1 within 20 ms"
    assert core.safety == {"ok": False, "reason": reason}
    assert [e["message"] for e in core.drain_events() if e["kind"] == "safety"] == [reason]


def test_a_camera_stall_levels_the_beam(rigs):
    rig = rigs(x0=AT_REST)
    core = LabCore(Preset.from_dict({"name": "x", "modes": ["hold", "balance"],
                                     "initial_mode": "balance"}), rig=rig)  # fmt: skip
    for k in range(60):  # 0.3 s of balancing: the last frame is exposed at 0.3 s
        core.tick(k * P)
    assert core.supervisor.mode.value == "balance"
    rig.camera_stalled = True
    for k in range(60, 160):
        core.tick(k * P)
    events = core.drain_events()
    safety = [e for e in events if e["kind"] == "safety"]
    assert [e["message"] for e in safety] == ["ball not found: beam level"]
    # the last frame, exposed at 0.3 s, arrived at 0.33 s: the first tick 0.2 s after it
    assert safety[0]["t"] == pytest.approx(0.535)
    assert core.supervisor.mode.value == "hold"
    r = rig.read(160 * P)
    assert r.camera.t_capture == pytest.approx(0.3) and r.t - r.camera.t_capture > 0.2
    assert abs(r.theta) < 0.02  # hold: the beam is level


def test_the_threaded_camera_maps_capture_times_onto_the_loop_clock(closer):
    emu = EmulatedMoteus(f"emu-{uuid.uuid4().hex}", lost_beam_plant())
    motor = SyncMoteusMotor(MotorConfig(reply_timeout=REPLY_TIMEOUT), emu.make_transport)
    shots = [(time.monotonic() - 0.01, 0.0, (0.02, 0.015))] * 3
    end_stream = threading.Event()

    def scene():
        if shots:
            return shots.pop()
        end_stream.wait(10.0)
        return None  # the stream ends when the test says so

    rig = HardwareRig(motor, RenderedCameraSource(scene), BallDetector(), CameraModel.default())
    try:
        r = rig.read(5.0)
        for _ in range(2000):  # wait for the camera thread (each read is one motor cycle)
            if r.camera is not None and r.camera.seq == 2:
                break
            r = rig.read(5.0)
        assert r.camera.seq == 2 and r.camera.found
        assert (r.camera.x, r.camera.y) == pytest.approx((0.02, 0.015), abs=2e-4)
        assert r.camera.t_capture < r.camera.t_available <= 5.0
        assert r.camera.t_available - r.camera.t_capture >= 0.01
        end_stream.set()
        rig._thread.join(5.0)
        with pytest.raises(RigFault, match="camera: the stream ended"):
            rig.read(5.0)
    finally:
        end_stream.set()
        closer.append(lambda: (rig.close(), motor.close(), emu.close()))


@pytest.mark.parametrize(
    ("build", "field"),
    [(lambda: build_emulated_rig(frame_period=0.0), "frame_period"),
     (lambda: build_emulated_rig(latency=-0.01), "latency"),
     (lambda: CameraEffects(pixel_noise=500.0), r"pixel_noise: must be within \[0, 100\] grey"),
     (lambda: CameraEffects(shake=-1e-3), r"shake: must be within \[0, 0.01\] m"),
     (lambda: CameraEffects(exposure=math.nan), "exposure"),
     (lambda: CameraEffects(jitter=True), "jitter")],
)  # fmt: skip
def test_bad_settings_name_the_field(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_each_tick_commands_the_controller_once(rigs):
    """CAN frames on the virtual bus per tick: a query-only request (nothing written)
    for the encoder at the tick, one command that also queries, and the two replies."""
    rig = rigs(x0=AT_REST)
    tap = can.Bus(interface="virtual", channel=rig.emulator.channel, fd=True)
    wanted = {R.MODE, R.POSITION, R.VELOCITY, R.TORQUE, R.FAULT, R.TEMPERATURE}
    try:
        for k in range(20):
            tick(rig, k, MotorCommand(torque=0.01))
            frames = []
            while (msg := tap.recv(timeout=0)) is not None:
                frames.append(msg)
            sources = [(m.arbitration_id >> 8) & 0x7F for m in frames]
            host = [
                moteus.parse_registers(bytes(m.data))
                for m, s in zip(frames, sources, strict=True)
                if s == 0
            ]
            assert sorted(sources) == [0, 0, 1, 1]  # two requests from the host, two replies
            assert [R.MODE in h.command for h in host] == [False, True]  # query, then command
            assert not host[0].command  # the query writes nothing
            for h in host:
                assert wanted <= {reg for reg, _ in h.query}
    finally:
        tap.shutdown()
    assert rig.emulator.commands == 20  # one commanding frame per tick
