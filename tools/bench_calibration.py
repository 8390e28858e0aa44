"""Calibration carried between flights (issue 24, item 4): the next flight of an airframe started
from the calibration an earlier one saved, against the same flight from the datasheet's priors.

    .venv/bin/python tools/bench_calibration.py            # tactical, consumer MEMS, navigation, 5 flights each (~40 min)
    .venv/bin/python tools/bench_calibration.py --quick    # tactical only, 3 flights (~8 min)

Per IMU grade one simulated airframe (``SimulationConfig.airframe_seed``: the camera mount's
misalignment and the IMU's scale factors and axis misalignments are the airframe's): a 10-minute
calibration flight is smoothed and its calibration written and read back as JSON
(``smooth --save-calibration``); then 4-minute fixed-wing flights of the same airframe (their own
seeds, routes, start times and headings, and so new turn-on biases: a new power cycle) run twice in
the same process, from the datasheet's priors and with ``FusionConfig(calibration=...)``
(``--calibration``). Frames are modelled from the truth (``fusion.plate_model``, as
``tools/bench_fusion.py``), unknown start.

The online horizontal error before the first turn: over the online states before the first truth
sample whose course turns faster than 0.5 deg/s (the first turn's roll-in), their median and
largest error against the truth. From an unknown start nothing makes the body-fixed error
observable until then (docs/fusion.md, "The causal floor"): it is the single fixes' error, the
camera mount's tilt plus the accelerometer's axis misalignment times g plus its turn-on bias.
The calibration carries the first two (the mount and, of the accelerometer bias the flight estimated,
its repeatable part); the turn-on bias is new each flight. Printed per flight and
as medians over the flights, with ratios (with / without); the smoothed RMS both ways likewise.
Seeds are not used in tests or tuning (calibration flights 7401-7403, flights 7411-7415; airframes
74, 75, 76). Exit status 0: the figures are the output.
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

from bench_fusion import fuse, horizontal_errors, observations, rms, simulate, single_frame_fixes  # noqa: E402

from starfusion import earth  # noqa: E402
from starfusion.fusion import FusionConfig  # noqa: E402
from starfusion.fusion.calibration import read_calibration, write_calibration  # noqa: E402

NS = 1_000_000_000
DAY_NS = 86_400 * NS
START_NS = 1_764_000_000 * NS + 4 * 3600 * NS  # 2025-11-24T20:00:00Z, a night at 47 N 8 E
TURN_RATE_DEG_S = 0.5  # the first turn starts where the true course turns faster than this
GRADES = {"tactical": (74, 7401), "consumer_mems": (75, 7402), "navigation": (76, 7403)}  # airframe, calibration flight
FLIGHT_SEEDS = (7411, 7412, 7413, 7414, 7415)
G_MG = 9.80665e-3  # m/s^2 per mg


def first_turn_ns(log) -> int:
    """The first truth sample whose course turns faster than TURN_RATE_DEG_S."""
    tr = log.truth
    lat, lon, _ = earth.geodetic_from_ecef(tr.position_ecef_m)
    E = np.array([earth.ecef_R_enu(a, b) for a, b in zip(lat, lon)])
    ve = np.einsum("nji,nj->ni", E, tr.velocity_ecef_m_s)
    course = np.unwrap(np.arctan2(ve[:, 0], ve[:, 1]))
    rate = np.degrees(np.gradient(course, (tr.t_ns - tr.t_ns[0]) / NS))
    turning = np.abs(rate) > TURN_RATE_DEG_S
    return int(tr.t_ns[int(np.argmax(turning))]) if turning.any() else int(tr.t_ns[-1])


def flight(tmp: Path, grade: str, airframe: int, seed: int, n: int, minutes: float):
    log = simulate(tmp, f"{grade}_{seed}", duration_s=minutes * 60.0, imu_grade=grade, seed=seed, airframe_seed=airframe,
                   start_utc_ns=START_NS + n * DAY_NS, start_heading_deg=float((97 * seed) % 360))
    stamps, obs = observations(log, np.random.default_rng(seed))
    return log, stamps, obs


def before_turn(log, res, t_turn_ns: int) -> tuple[float, float, int]:
    on = res.online
    hz, _, _ = horizontal_errors(log, on.t_ns, on.position_ecef_m)
    keep = on.t_ns < t_turn_ns
    return float(np.median(hz[keep])), float(hz[keep].max()), int(keep.sum())


def arcsec(rad) -> str:
    return ", ".join(f"{x:+.0f}" for x in np.degrees(np.asarray(rad)) * 3600)


def run_grade(tmp: Path, grade: str, seeds, args) -> dict:
    airframe, cal_seed = GRADES[grade]
    print(f"\n== {grade} IMU, airframe {airframe}: calibration flight (seed {cal_seed}, 10 min), then "
          f"{len(seeds)} flights of {args.minutes:g} min ==", flush=True)
    t = time.perf_counter()
    log, stamps, obs = flight(tmp, grade, airframe, cal_seed, 0, 10.0)
    res = fuse(log, stamps, obs, FusionConfig(imu_grade=grade))
    path = write_calibration(tmp / f"{grade}_cal.json", res.calibration)
    cal = read_calibration(path)
    true_mount = np.asarray(log.truth.metadata["camera_misalignment_cam_rad"])
    a = cal.accel_bias
    mg = ", ".join(f"{x:+.2f}" for x in a.repeatable_m_s2 / G_MG)
    mg_sigma = ", ".join(f"{x:.2f}" for x in np.sqrt(np.diag(a.repeatable_cov_m2_s4)) / G_MG)
    est = ", ".join(f"{x:+.2f}" for x in a.estimate_m_s2 / G_MG)
    turn_on = ", ".join(f"{x:+.2f}" for x in np.asarray(log.truth.metadata["accel_turn_on_bias_m_s2"]) / G_MG)
    print(f"  saved: mount {arcsec(cal.mount_misalignment_rad)}\" +- {arcsec(cal.mount_sigma_rad)}\" (the simulator's "
          f"mount {arcsec(true_mount)}\"); accelerometer bias {est} mg estimated (this flight's turn-on {turn_on} mg), "
          f"repeatable part carried {mg} +- {mg_sigma} mg; gyro scale/axis {'carried' if cal.gyro is not None else 'none'}; "
          f"{time.perf_counter() - t:.0f} s", flush=True)
    if cal.gyro is not None:
        truth = np.asarray(log.truth.metadata["gyro_scale_factor"]) * 1e6
        print("  saved gyro scale factor x, y, z " + ", ".join(
            f"{p * 1e6:+.0f} +- {e * 1e6:.0f}" for p, e in zip(cal.gyro.params[:3], cal.gyro.sigma[:3]))
            + f" ppm vs the simulator's {', '.join(f'{x:+.0f}' for x in truth)} ppm", flush=True)
    rows = []
    for n, seed in enumerate(seeds, start=1):
        log, stamps, obs = flight(tmp, grade, airframe, seed, n, args.minutes)
        t_turn = first_turn_ns(log)
        t0 = int(log.imu.t_ns[0])
        tf, pf = single_frame_fixes(log, stamps, obs)
        hz_fix, _, _ = horizontal_errors(log, tf, pf)
        fix_before = float(np.median(hz_fix[tf < t_turn]))
        out = {}
        for name, cfg in (("without", FusionConfig(imu_grade=grade)),
                          ("with", FusionConfig(imu_grade=grade, calibration=cal))):
            r = fuse(log, stamps, obs, cfg)
            med, mx, k = before_turn(log, r, t_turn)
            hs, _, _ = horizontal_errors(log, r.smoothed.t_ns, r.smoothed.position_ecef_m)
            ho, _, _ = horizontal_errors(log, r.online.t_ns, r.online.position_ecef_m)
            out[name] = (med, mx, rms(hs), rms(ho))
        w, c = out["without"], out["with"]
        rows.append((fix_before, *w, *c))
        print(f"  seed {seed}: first turn at {(t_turn - t0) / NS:3.0f} s ({k} online states before it; single fixes "
              f"median {fix_before:6.0f} m) | before the turn, online median / max: without {w[0]:6.0f} / {w[1]:6.0f} m, "
              f"with {c[0]:6.0f} / {c[1]:6.0f} m | smoothed RMS {w[2]:5.0f} -> {c[2]:5.0f} m | online RMS "
              f"{w[3]:6.0f} -> {c[3]:6.0f} m", flush=True)
    r = np.array(rows)
    med = np.median(r, axis=0)
    print(f"  median over {len(rows)} flights: before the first turn, online median {med[1]:.0f} -> {med[5]:.0f} m "
          f"(ratio {med[5] / med[1]:.2f}; per flight {np.median(r[:, 5] / r[:, 1]):.2f} median), max {med[2]:.0f} -> "
          f"{med[6]:.0f} m (ratio {med[6] / med[2]:.2f}); smoothed RMS {med[3]:.0f} -> {med[7]:.0f} m "
          f"(ratio {med[7] / med[3]:.2f}); online RMS {med[4]:.0f} -> {med[8]:.0f} m (ratio {med[8] / med[4]:.2f}); "
          f"single fixes before the turn {med[0]:.0f} m", flush=True)
    return {"rows": r, "median": med}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tactical only, 3 flights")
    ap.add_argument("--grades", default=None, help="comma list of " + ", ".join(GRADES))
    ap.add_argument("--flights", type=int, default=len(FLIGHT_SEEDS), help=f"flights per grade (at most {len(FLIGHT_SEEDS)})")
    ap.add_argument("--minutes", type=float, default=4.0, help="length of each flight after the calibration one")
    args = ap.parse_args(argv)
    grades = ["tactical"] if args.quick and args.grades is None else (args.grades or ",".join(GRADES)).split(",")
    seeds = FLIGHT_SEEDS[:3 if args.quick else max(1, min(args.flights, len(FLIGHT_SEEDS)))]
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        for grade in grades:
            run_grade(Path(d), grade, seeds, args)
    print(f"\nwall {time.perf_counter() - t:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
