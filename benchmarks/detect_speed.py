"""Ball detection speed and accuracy on rendered 480x480 frames (issue 5 targets).

Targets: detection <= 2 ms per frame (checked on the mean; the p99 is printed too and
mostly shows the scheduler when other processes share the cores), <= 0.3 px RMS error
against the known ball positions, and rendering fast enough for a 30 Hz simulated camera
(<= 33 ms per noisy frame). Prints the figures, one summary line, exits 1 on a miss.

    .venv/bin/python benchmarks/detect_speed.py [--frames 300] [--noise 3]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from server.rig.detect import BallDetector
from sim.camera import CameraModel
from sim.params import Params
from sim.render import camera_frame

DETECT_TARGET_MS = 2.0
RMS_TARGET_PX = 0.3
RENDER_TARGET_MS = 1000 / 30


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="rendered frames (default 300)")
    parser.add_argument("--noise", type=float, default=3.0, help="pixel noise, grey levels")
    parser.add_argument("--repeat", type=int, default=5, help="timed passes over the frames")
    args = parser.parse_args(argv)

    params, cam, det = Params.thesis(), CameraModel.default(), BallDetector()
    rng = np.random.default_rng(0)
    frames, truth, render_ms = [], [], []
    for _ in range(args.frames):
        theta = rng.uniform(-math.pi, math.pi)
        d, off = (
            rng.uniform(-params.d1 / 2, params.d1 / 2),
            rng.uniform(params.r1 - 0.006, params.R),
        )
        ball = (
            d * math.cos(theta) - off * math.sin(theta),
            d * math.sin(theta) + off * math.cos(theta),
        )
        t0 = time.perf_counter()
        frames.append(camera_frame(theta, ball, cam, params, noise_std=args.noise, rng=rng))
        render_ms.append(1e3 * (time.perf_counter() - t0))
        truth.append(cam.world_to_pixel(*ball))
    empty = camera_frame(0.5, None, cam, params, noise_std=args.noise, rng=rng)

    times, errors, missed = [], [], 0
    for rep in range(args.repeat):
        for frame, (u, v) in zip(frames, truth, strict=True):
            t0 = time.perf_counter()
            r = det.detect(frame)
            times.append(1e3 * (time.perf_counter() - t0))
            if rep == 0:
                if r.found:
                    errors.append(math.hypot(r.u - u, r.v - v))
                else:
                    missed += 1
    empty_ms = []
    for _ in range(200):
        t0 = time.perf_counter()
        det.detect(empty)
        empty_ms.append(1e3 * (time.perf_counter() - t0))

    t = np.array(times)
    err = np.array(errors) if errors else np.array([math.inf])
    rms = float(np.sqrt(np.mean(err**2)))
    p99 = float(np.percentile(t, 99))
    render_mean = float(np.mean(render_ms))
    print(f"frames: {args.frames} at random beam angles and ball positions, noise {args.noise:g}")
    print(f"render: mean {render_mean:.2f} ms, p99 {np.percentile(render_ms, 99):.2f} ms per frame")
    mean = float(t.mean())
    print(f"detect: mean {mean:.3f} ms, p99 {p99:.3f} ms, max {t.max():.3f} ms per frame")
    print(f"detect, no ball: mean {np.mean(empty_ms):.3f} ms")
    print(f"error: RMS {rms:.3f} px, max {err.max():.3f} px, missed {missed}")
    ok = mean <= DETECT_TARGET_MS and rms <= RMS_TARGET_PX and missed == 0
    ok = ok and render_mean <= RENDER_TARGET_MS
    print(
        f"{'PASS' if ok else 'FAIL'}: detect mean {mean:.3f} ms (target <= {DETECT_TARGET_MS:g}), "
        f"RMS {rms:.3f} px (target <= {RMS_TARGET_PX:g}), missed {missed} (target 0), "
        f"render {render_mean:.1f} ms (target <= {RENDER_TARGET_MS:.1f})"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
