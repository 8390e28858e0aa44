#!/usr/bin/env python
"""Write and read speed of an MCAP flight log (100 Hz IMU, 1 Hz 3096x2080 mono16 frames, 5 Hz GNSS, 10 Hz truth).

    .venv/bin/python tools/bench_flightlog.py [--seconds 60] [--compression zstd|lz4|none] [--frame-format raw|png]

Baseline in the same run: the same log without frames. Frames are synthetic
star fields (noise + Gaussian stars) so compression sees realistic data.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from starfusion.flightlog import CameraInfo, FlightLogWriter, StaticTransform, read_flight_log
from starfusion.timeutil import parse_utc_ns

H, W = 2080, 3096


def star_frame(seed: int) -> np.ndarray:
    r = np.random.default_rng(seed)
    img = r.normal(800, 15, (H, W))
    ys, xs = r.integers(5, H - 5, 300), r.integers(5, W - 5, 300)
    yy, xx = np.mgrid[-4:5, -4:5]
    for y, x, f in zip(ys, xs, r.uniform(500, 40000, 300)):
        img[y - 4:y + 5, x - 4:x + 5] += f * np.exp(-(yy**2 + xx**2) / (2 * 1.3**2))
    return np.clip(img, 0, 65535).astype(np.uint16)


def run(path: Path, seconds: int, compression: str, frame_format: str, with_frames: bool) -> None:
    rng = np.random.default_rng(1)
    frames = [star_frame(k) for k in range(4)] if with_frames else []
    t0 = parse_utc_ns("2026-03-01T02:00:00Z")
    n_imu = seconds * 100
    acc = np.array([0, 0, 9.81]) + rng.normal(0, 0.01, (n_imu, 3))
    gyr = rng.normal(0, 1e-3, (n_imu, 3))
    n_msgs = 0
    start = time.perf_counter()
    with FlightLogWriter(path, compression=compression, frame_format=frame_format) as w:
        w.write_camera_info(t0, CameraInfo(W, H, [[6666.7, 0, 1547.5], [0, 6666.7, 1039.5], [0, 0, 1]]))
        w.write_static_transforms(t0, [StaticTransform.from_rotation("body", "star_camera", np.eye(3)),
                                       StaticTransform.from_rotation("body", "imu", np.eye(3))])
        for k in range(n_imu):
            t = t0 + k * 10_000_000
            w.write_imu(t, acc[k], gyr[k])
            n_msgs += 1
            if frames and k % 100 == 0:
                w.write_frame(t + 5_000_000, frames[(k // 100) % 4], exposure_s=0.5)
                n_msgs += 2
            if k % 20 == 0:
                w.write_gnss(t, 52.0, 4.3, 30.0, np.eye(3))
                n_msgs += 1
            if k % 10 == 0:
                w.write_truth(t, [3.9e6, 0.3e6, 5.0e6], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0], [0, 0, 0])
                n_msgs += 1
    t_write = time.perf_counter() - start
    size = os.path.getsize(path)
    start = time.perf_counter()
    log = read_flight_log(path)
    t_read = time.perf_counter() - start
    start = time.perf_counter()
    n_frames = sum(1 for _ in log.frames())
    t_frames = time.perf_counter() - start
    label = "with 1 Hz frames" if frames else "no frames (baseline)"
    print(f"{seconds} s log {label}, {compression}/{frame_format}: {n_msgs} messages, {size / 1e6:.0f} MB")
    print(f"  write {t_write:.1f} s = {seconds / t_write:.1f}x real time ({n_msgs / t_write:.0f} msg/s); "
          f"read_flight_log {t_read:.1f} s ({n_msgs / t_read:.0f} msg/s); issues: "
          f"{', '.join(sorted({str(i.kind) for i in log.issues})) or 'none'}")
    if frames:
        print(f"  frames() {t_frames:.1f} s ({n_frames / t_frames:.1f} frames/s); "
              f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=60)
    ap.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    ap.add_argument("--frame-format", default="raw", choices=("raw", "png"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        run(Path(d) / "base.mcap", args.seconds, args.compression, args.frame_format, with_frames=False)
        run(Path(d) / "log.mcap", args.seconds, args.compression, args.frame_format, with_frames=True)


if __name__ == "__main__":
    main()
