#!/usr/bin/env python
"""Benchmark of the flight simulator (issue: simulator and flight logs).

    .venv/bin/python tools/bench_sim.py [--minutes 5] [--workers 2] [--compression zstd|lz4|none]

The issue's case is a 1-hour fixed-wing flight, 100 Hz IMU and 1 Hz
full-resolution frames (3096x2080 mono16), aim 5x real time or faster. This
runs the first ``--minutes`` of that flight (same profile, same rates) and
prints the measured speed as a multiple of real time, and the file size per
hour extrapolated from the measured bytes per simulated second. The whole hour
without frames (IMU, GNSS, truth) is run in full as the baseline.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from starfusion.sim.simulate import SimulationConfig, simulate_flight
from starfusion.timeutil import parse_utc_ns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    args = ap.parse_args()
    start = parse_utc_ns("2025-11-24T21:00:00Z")
    with tempfile.TemporaryDirectory() as d:
        base = SimulationConfig(profile="fixed_wing", duration_s=3600.0, start_utc_ns=start, frame_rate_hz=0.0, seed=5,
                                compression=args.compression)
        s0 = simulate_flight(base, Path(d) / "imu_only.mcap", progress=None)
        print(f"1 h fixed-wing, 100 Hz IMU + 10 Hz GNSS/truth, no frames: {s0.wall_time_s:.1f} s = "
              f"{s0.real_time_factor:.0f}x real time, {s0.file_size_bytes / 1e6:.0f} MB")
        cfg = SimulationConfig(profile="fixed_wing", duration_s=60.0 * args.minutes, start_utc_ns=start, seed=5,
                               workers=args.workers, compression=args.compression)
        s = simulate_flight(cfg, Path(d) / "with_frames.mcap", progress=None)
        per_hour_gb = s.file_size_bytes / s.duration_s * 3600.0 / 1e9
        print(f"first {args.minutes:g} min of it with 1 Hz 3096x2080 mono16 frames ({s.frames} frames, "
              f"{args.workers} rendering processes, {args.compression} chunks): {s.wall_time_s:.1f} s = "
              f"{s.real_time_factor:.2f}x real time   (aim >= 5x)")
        print(f"file size: {s.file_size_bytes / 1e9:.2f} GB for {s.duration_s / 60:.0f} min -> {per_hour_gb:.1f} GB per hour "
              f"({s.file_size_bytes / s.frames / 1e6:.1f} MB per frame)")


if __name__ == "__main__":
    main()
