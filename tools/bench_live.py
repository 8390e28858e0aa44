"""Live navigation at real time: latency, and how fast a replay can go before the estimator falls behind.

    .venv/bin/python tools/bench_live.py            # a 60-s rendered flight (~6 min)
    .venv/bin/python tools/bench_live.py --quick    # 20 s (~2 min)

A small-drone flight with rendered 2x2-binned frames at 1 Hz (an unseen seed) is played through
`starfusion live --replay` (the session's threads and its solver process; outputs at 5 Hz), pinned to
one core with taskset where there is one (the issue's "on one core"). Printed:
- at 1x: latency from a frame's exposure end to the state that used it, and from an IMU sample to
  the output that carried it (median, 95th, max), frames used and dropped;
- the same at faster speeds, and the fastest that keeps up (no frame dropped: the estimator drops
  frames only when it falls behind), beside the baseline measured in the same run: `starfusion run`
  over the same log (offline, as fast as it goes; its solve and estimate times, without start-up),
  whose flight-seconds per second of that work is the ceiling for live.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def starfusion(args: list[str], one_core: bool) -> subprocess.CompletedProcess:
    cmd = [PY, "-m", "starfusion", *args]
    if one_core and shutil.which("taskset"):
        cmd = ["taskset", "-c", "0", *cmd]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 20-s flight")
    ap.add_argument("--speeds", default="1,1.5,2,3", help="replay speeds to try (x real time)")
    ap.add_argument("--all-cores", action="store_true", help="do not pin to one core")
    args = ap.parse_args()
    one_core = not args.all_cores
    duration = 20 if args.quick else 60
    with tempfile.TemporaryDirectory() as d:
        flight = Path(d) / "flight.mcap"
        r = starfusion(["simulate", "-o", str(flight), "--profile", "small_drone", "--duration-s", str(duration),
                        "--binning", "2", "--seed", "7201", "--workers", "1"], False)
        if r.returncode:
            print(r.stderr, file=sys.stderr)
            return 1
        r = starfusion(["run", str(flight), "-o", str(Path(d) / "run.mcap")], one_core)
        if r.returncode:
            print(r.stderr, file=sys.stderr)
            return 1
        m = re.search(r"solve ([\d.]+) s, estimate ([\d.]+) s", r.stdout)
        work_s = float(m.group(1)) + float(m.group(2))
        ceiling = duration / work_s
        print(f"flight: {duration} s small drone, 1 Hz frames (2x2 binned), seed 7201; "
              f"{'one core (taskset -c 0)' if one_core and shutil.which('taskset') else 'all cores'}")
        print(f"baseline: `starfusion run` offline, solve + estimate {work_s:.1f} s for {duration} s of flight: "
              f"{ceiling:.2f}x real time")
        print(f"{'speed':>6} {'used':>5} {'dropped':>7} {'frame->state median/95th/max s':>32} "
              f"{'IMU->output median/95th/max s':>31} {'valid outputs':>14}")
        fastest = None
        for speed in [float(s) for s in args.speeds.split(",")]:
            r = starfusion(["live", "--replay", str(flight), "--speed", str(speed), "--json"], one_core)
            if r.returncode:
                print(r.stderr, file=sys.stderr)
                return 1
            rep = json.loads(r.stdout.strip().splitlines()[-1])
            f, o = rep["latency"]["frame_to_state"], rep["latency"]["imu_to_output"]
            fr = rep["frames"]
            fmt = lambda x: f"{x['median_s']:.3f}/{x['p95_s']:.3f}/{x['max_s']:.3f}" if x["n"] else "-"  # noqa: E731
            print(f"{speed:>6g} {fr.get('used', 0):>5} {fr.get('dropped', 0):>7} {fmt(f):>32} {fmt(o):>31} "
                  f"{rep['valid_outputs']:>6}/{rep['outputs']:<7}")
            if fr.get("dropped", 0) == 0 and f["n"]:
                fastest = speed
        print("fastest replay that keeps up (no frame dropped): "
              + (f"{fastest:g}x" if fastest else "none of those tried") + f"; offline ceiling {ceiling:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
