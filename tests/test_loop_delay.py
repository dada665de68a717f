"""The loop's whole delay, camera to command, measured on the emulated rig (issue 16).

The emulated camera's true latency is known (its exposure start to arrival, the frames'
stamps); the measurement sees only the encoder and the ball's image, like on a rig.
"""

from __future__ import annotations

import pytest

from server.cli import main
from server.loop import run_virtual
from server.rig.check import MAX_STAMP_ERROR, RigProbe, check_loop_delay, emulated_probe
from server.rig.emulated import build_emulated_rig
from server.rig.loop_delay import DelayProbe
from sim import Params


def _measure(params: Params, latency: float, seed: int, stamp_error: float = 0.0):
    rig = build_emulated_rig(params=params, seed=seed, latency=latency)
    rig.stamp_error = stamp_error
    try:
        probe = DelayProbe(rig, params)
        run_virtual(probe, probe.duration)
        assert rig.plant.state.contact == "flat"  # the ball stayed on the beam
        return probe.result(), rig.exposure
    finally:
        rig.close()


@pytest.mark.parametrize(
    ("params", "latency", "seed"),
    [(Params.thesis(), 0.03, 0), (Params.thesis(), 0.06, 1), (Params.identified(), 0.09, 2)],
    ids=["tuned-b2-30ms", "tuned-b2-60ms", "identified-b2-90ms"],
)
def test_the_camera_latency_is_recovered_from_the_ball_s_image_and_the_encoder(
    params, latency, seed
):
    result, exposure = _measure(params, latency, seed)
    truth = result.stamped_latency - exposure / 2  # the blur's middle is what is seen
    assert result.stamped_latency == pytest.approx(latency + 0.002, abs=0.003)  # + jitter
    assert result.latency == pytest.approx(truth, abs=0.007)
    assert abs(result.stamp_error) < MAX_STAMP_ERROR
    # the whole delay: the latency, half a frame and the wait for the tick after arrival
    assert result.frame_period == pytest.approx(0.03, abs=1e-6)
    assert 0.0 <= result.wait <= 0.01
    assert result.whole == pytest.approx(result.latency + 0.015 + result.wait)
    assert result.rms < 0.0005  # the model explains the image to the camera's noise


def test_wrong_capture_stamps_fail_the_check_and_say_what_to_set():
    """A camera whose stamps claim exposures 30 ms too early (an opencv source with its
    latency set 30 ms too high): the estimators would compensate 30 ms too much."""
    probe = emulated_probe()
    rig_probe = probe.delay

    def skewed(make):
        def with_error(rig):
            rig.stamp_error = 0.03
            return make(rig)

        return rig_probe(with_error)

    try:
        result = check_loop_delay(RigProbe(**{**probe.__dict__, "delay": skewed}))
    finally:
        probe.close()
    assert not result.passed
    assert "capture stamps are +3" in result.figure and "set [camera_source] latency = 0.0" in (
        result.figure
    )


def test_check_rig_reports_the_loop_delay_and_exercise_7_s_setting(capsys):
    assert main(["check-rig", "--frames", "20"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "loop delay" in x)
    assert line.startswith("[PASS]") and "camera to command" in line
    assert "--preset ex07-delay-and-the-rounded-end --set sensor.latency=0.0" in line
