"""Real air: Dryden turbulence in the simulator, and today's estimator flown through it.

    .venv/bin/python tools/bench_turbulence.py            # 30-minute flights (~25 min)
    .venv/bin/python tools/bench_turbulence.py --quick    # 10-minute flights

Part 1, the air and the vehicles (starfusion.sim.turbulence): for the fixed wing (1-3 km, 50-70
m/s) and the small drone (60-150 m, 10-15 m/s) in light, moderate and severe turbulence, the air's
velocity (RMS per NED axis), the vehicle's acceleration departing from its calm flight (what the
zenith fix's "not accelerating" assumption meets; RMS per NED axis and the largest) and the body's
angular rate departing from it (RMS, deg/s). The gusts' spectra and intensities are checked against
MIL-HDBK-1797's Dryden forms in tests/test_turbulence.py.

Part 2, today's fusion in that air: the same fixed-wing flight plan (tactical IMU, 1 Hz frames
modelled from the truth with starfusion.fusion.plate_model's TURNS_TRAILS_BINNED model: refusals and
noise by body rate, measured on rendered frames) in calm, light and moderate turbulence, in one
run: frames the model solves, the single-frame fixes (vertical from the accelerometer alone, the
same plate solutions), smoothed and online horizontal RMS and mean NEES (2 DOF, ideal 2), the
vehicle acceleration the fusion estimated from the fixes' residuals, and IMU-only dead reckoning
from the true start (the floor gusts do not move: the IMU measures them). Calm air is the
baseline in the same run. Exit status 0: the figures are the output.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_fusion import (dead_reckoning, fuse, horizontal_errors, observations, report_fusion, rms,  # noqa: E402
                          simulate, single_frame_fixes)

from starfusion import earth  # noqa: E402
from starfusion.fusion import FusionConfig  # noqa: E402
from starfusion.fusion.plate_model import TURNS_TRAILS_BINNED  # noqa: E402
from starfusion.sim.flight import make_trajectory  # noqa: E402
from starfusion.timeutil import parse_utc_ns  # noqa: E402

T0_NS = parse_utc_ns("2026-01-20T22:00:00Z")
SEED = 9107  # the unseen flight of the "Real air" issue


def air_and_vehicles(minutes: float) -> None:
    print(f"== the air and the vehicles ({minutes:.0f} minutes each, seed {SEED}): departures from the calm flight ==")
    t = np.arange(0.0, minutes * 60.0, 0.02)
    for profile in ("fixed_wing", "small_drone"):
        calm = make_trajectory(profile, minutes * 60.0, 47.3, 8.5, 30.0, seed=SEED, t0_utc_ns=T0_NS).sample(t)
        for severity in ("light", "moderate", "severe"):
            tr = make_trajectory(profile, minutes * 60.0, 47.3, 8.5, 30.0, seed=SEED, t0_utc_ns=T0_NS, turbulence=severity)
            s = tr.sample(t)
            c_en = earth.ecef_R_ned(s.latitude_deg, s.longitude_deg)
            da = np.einsum("kji,kj->ki", c_en, s.acceleration_ecef_m_s2 - calm.acceleration_ecef_m_s2)
            dw = np.degrees(s.omega_ib_body_rad_s - calm.omega_ib_body_rad_s)
            wind = tr.wind_ned_m_s(t)
            fmt = lambda v: "/".join(f"{x:.2f}" for x in v)  # noqa: E731
            print(f"  {profile:11s} {severity:8s} air N/E/D RMS {fmt(np.sqrt(np.mean(wind**2, 0)))} m/s | acceleration "
                  f"N/E/D RMS {fmt(np.sqrt(np.mean(da**2, 0)))} m/s^2, max {np.max(np.linalg.norm(da, axis=1)):.1f} | "
                  f"body rate RMS {np.sqrt(np.mean(np.sum(dw**2, 1))):.2f} deg/s")


def fusion_in_turbulence(tmp: Path, minutes: float) -> None:
    print(f"\n== today's fusion in that air: {minutes:.0f}-minute fixed-wing flight, tactical IMU, plate model "
          f"{TURNS_TRAILS_BINNED.name} (seed {SEED}) ==")
    for severity in ("calm", "light", "moderate"):
        t0 = time.perf_counter()
        log = simulate(tmp, f"air_{severity}", duration_s=minutes * 60.0, imu_grade="tactical", seed=SEED,
                       turbulence=severity)
        stamps, obs = observations(log, np.random.default_rng(SEED), model=TURNS_TRAILS_BINNED)
        print(f"-- {severity}: frames solved (model) {sum(o is not None for o in obs)} of {len(obs)}")
        tf, pf = single_frame_fixes(log, stamps, obs)
        hz, _, _ = horizontal_errors(log, tf, pf)
        print(f"  {'single-frame fixes (accel vertical)':34s} {'baseline':9s} horizontal RMS {rms(hz):8.0f} m  "
              f"median {np.median(hz):7.0f}")
        res = fuse(log, stamps, obs, FusionConfig(imu_grade="tactical"))
        report_fusion("stars+IMU+baro (tight)", log, res)
        va = res.vehicle_accel_smoothed
        if va is not None:
            print(f"  {'':34s} vehicle acceleration from the fixes' residuals (smoothed) {va.sigma:.3f} m/s^2")
        td, p_d = dead_reckoning(log, int(log.imu.t_ns[0]), int(log.imu.t_ns[-1]))
        hz, _, _ = horizontal_errors(log, td[::100], p_d[::100])
        print(f"  {'IMU-only dead reckoning (true start)':34s} {'floor':9s} horizontal RMS {rms(hz):8.0f} m  "
              f"final {hz[-1]:7.0f} ({time.perf_counter() - t0:.0f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10-minute flights")
    args = ap.parse_args()
    minutes = 10.0 if args.quick else 30.0
    air_and_vehicles(minutes)
    with tempfile.TemporaryDirectory() as tmp:
        fusion_in_turbulence(Path(tmp), minutes)


if __name__ == "__main__":
    main()
