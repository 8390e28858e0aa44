#!/usr/bin/env python
"""Rolling shutter: fix error with and without its model, the line time from calibrate, a flight in turns.

    .venv/bin/python tools/bench_shutter.py [--frames 12] [--frames-full 6] [--seed 23] [--workers 2]
        [--quick] [--flight] [--flight-only] [--flight-log LOG]

Frames: the simulator's ZWO ASI178MM + 16 mm camera with its rolling shutter
(rows read over 16 ms, first to last: a line time of 15.4 us binned 2x2,
7.7 us at full resolution), 0.5 s exposures at random sites, times and
attitudes (as tools/bench_smear.py), the camera turning about a random axis at
a rate drawn in each bin (deg/s): 0-0.5, 0.5-1, 1-2, 2-5, 5-10. Each frame is
fixed with the true vertical and the rate given, three ways: the rolling-shutter
frame with the model (the camera's line time, ``starfusion.shutter``), the same
frame without it (line time 0: what the code did before), and the same scene
rendered with a global shutter (the floor). Per bin: frames fixed, median
error, mean NEES (2 DOF, ideal 2), fixes beyond 3 and 5 sigma.

Calibration: sets of 2 still and 4 turning frames (0.2 s, 2-3 deg/s, binned),
each calibrated from a line time of 0 (``calibrate --fit focal,line_time``):
the fitted line time against the true one, and its pull (error / stated sigma).

``--flight``: a fixed-wing flight in gusts with turns (tactical IMU, 2x2
binned, rolling shutter, ``--flight-duration-s``), every frame fixed as
``fix-log --vertical truth`` does (the gyro's path), with the camera's line
time from the log and with it set to 0: per body-rate bin frames fixed, median
error, mean NEES, share within 2 sigma (ideal 86 %).

``--fusion``: that flight (``--flight-log``) or another (``--fusion-log``, e.g.
the demo's drone) fused as ``starfusion smooth`` does, three ways in one run:
trails and the rolling-shutter model (today), trails without the model, point
sources only (before trails were solved): frames used, online and smoothed
horizontal RMS and median against the truth, mean NEES. ``--fusion`` alone
skips the frames. Exit status 0 unless the script fails: the figures are the
output.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ[_var] = "1"  # one core per worker: set before numpy and the solver load

import argparse
import math
import multiprocessing
import statistics
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from bench_smear import (add_options, draw, inertial_rate, load_solver, outcome, print_flight_table, rate_cases,
                         simulated_flight_rows, summarise)
from bench_smear import flight_rows as smear_flight_rows
from starfusion.errors import EarthOrientationWarning, StarfusionError
from starfusion.fix import FixOptions, default_solver, measure_stars, zenith_fix
from starfusion.sim import SkyScene, enu_R_cam_from, render_frame
from starfusion.sim.simulate import camera_for
from starfusion.smear import CameraMotion

RATE_BINS_DEG_S = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 5.0), (5.0, 10.0))
# The plate model's rate bins (starfusion.fusion.plate_model.TURNS_BINNED_2X2)
PLATE_BINS_DEG_S = ((0.0, 0.5), (0.5, 2.0), (2.0, 3.0), (3.0, 5.0), (5.0, 10.0), (10.0, 90.0))
READOUT_S = 0.016
CAL_SETS = 6
CAL_RATES_DEG_S = (0.0, 0.0, 2.0, 2.5, 3.0, 3.0)
CAL_EXPOSURE_S = 0.2


def render_with(case, readout_s: float):
    camera, sensor = camera_for(case.binning, readout_s)
    scene = SkyScene(t_utc_ns=case.t_ns, latitude_deg=case.lat_deg, longitude_deg=case.lon_deg,
                     enu_R_cam=enu_R_cam_from(case.tilt_deg, case.tilt_az_deg, case.roll_deg),
                     exposure_s=case.exposure_s,
                     angular_velocity_cam_rad_s=np.asarray(case.axis_cam) * math.radians(case.rate_deg_s))
    return render_frame(scene, camera, sensor, np.random.default_rng(case.seed)), camera


def run_case(case) -> dict:
    warnings.simplefilter("ignore", EarthOrientationWarning)
    out = {"case": case}
    rolling, camera = render_with(case, READOUT_S)
    motion = CameraMotion(inertial_rate(case, rolling), case.exposure_s)
    variants = (("model", rolling, camera), ("no model", rolling, replace(camera, line_time_s=0.0)))
    glob, gcam = render_with(case, 0.0)
    for name, frame, cam in variants + (("global shutter", glob, gcam),):
        try:
            fix = zenith_fix(frame.image, case.t_ns, cam, up_cam=frame.up_cam, motion=motion)
            out[name] = outcome(fix, case)
        except StarfusionError as exc:
            out[name] = {"ok": False, "reason": f"error: {exc}"}
    return out


def run_calibration(seed: int) -> dict:
    """One set of frames calibrated from a line time of 0: the fitted line time and its sigma."""
    from starfusion.calibrate import CalibrationFrame, calibrate_camera
    from starfusion.imageio import as_image

    warnings.simplefilter("ignore", EarthOrientationWarning)
    rng = np.random.default_rng(seed)
    frames, true_lt = [], None
    for rate in CAL_RATES_DEG_S:
        case = draw(rng, "cal", 2, rate, CAL_EXPOSURE_S)
        frame, camera = render_with(case, READOUT_S)
        true_lt = camera.line_time_s
        start = replace(camera, line_time_s=0.0)
        motion = CameraMotion(inertial_rate(case, frame), case.exposure_s) if rate > 0 else None
        m = measure_stars(as_image(frame.image), start, motion, FixOptions(), at_stamp=False)
        frames.append(CalibrationFrame(m.stars, case.t_ns, tuple(frame.up_cam), m.motion))
    try:
        cal = calibrate_camera(frames, start, default_solver(), fit=("focal_scale", "line_time_s"))
    except StarfusionError as exc:
        return {"ok": False, "reason": str(exc)}
    return {"ok": True, "true_us": true_lt * 1e6, "fit_us": cal.camera.line_time_s * 1e6,
            "sigma_us": cal.sigma["line_time_s"] * 1e6, "frames": cal.frames_used}


def frames_section(args) -> None:
    n_bin, n_full = (2, 2) if args.quick else (args.frames, args.frames_full)
    cases = rate_cases(np.random.default_rng(args.seed), "shutter", RATE_BINS_DEG_S, n_bin, n_full)
    n_cal = 2 if args.quick else CAL_SETS
    t0 = time.perf_counter()
    load_solver()
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"), initializer=load_solver) as pool:
        results = list(pool.map(run_case, cases, chunksize=1))
        cals = list(pool.map(run_calibration, [args.seed * 100 + k for k in range(n_cal)], chunksize=1))
    wall = time.perf_counter() - t0
    print(f"== rolling shutter ({READOUT_S * 1e3:.0f} ms readout), 0.5 s, rate given, true vertical (seed {args.seed})")
    for binning, name in ((2, "2x2 binned, 1548x1040, line time 15.4 us"), (1, "full resolution, 3096x2080, 7.7 us")):
        print(f"-- {name}")
        for lo, hi in RATE_BINS_DEG_S:
            rows = [r for r in results if r["case"].binning == binning and lo <= r["case"].rate_deg_s < hi]
            for key in ("model", "no model", "global shutter"):
                label = f"{lo:4.1f}-{hi:4.1f} deg/s" if key == "model" else ""
                print(f"   {label:15s}  {key:14s} {summarise(rows, key)}")
    print(f"== line time from calibrate (sets of {len(CAL_RATES_DEG_S)} binned frames, {CAL_EXPOSURE_S} s, "
          f"{sum(r > 0 for r in CAL_RATES_DEG_S)} turning at 2-3 deg/s; started from 0)")
    for c in cals:
        if c["ok"]:
            pull = (c["fit_us"] - c["true_us"]) / c["sigma_us"]
            print(f"   true {c['true_us']:6.2f} us  fitted {c['fit_us']:6.2f} +- {c['sigma_us']:.2f} us  pull {pull:+.2f}")
        else:
            print(f"   refused: {c['reason']}")
    pulls = [(c["fit_us"] - c["true_us"]) / c["sigma_us"] for c in cals if c["ok"]]
    if pulls:
        print(f"   RMS pull {math.sqrt(statistics.mean(p * p for p in pulls)):.2f} (ideal 1) over {len(pulls)} sets")
    print(f"== {len(cases)} frames and {n_cal} calibrations in {wall:.0f} s wall ({args.workers} workers)")


def flight_section(args) -> None:
    rows, what, lt = simulated_flight_rows(args, flight_rows, readout_time_s=READOUT_S)
    print(f"== simulated flight with a rolling shutter (line time {lt * 1e6:.1f} us): {what}; true vertical, gyro path")
    print_flight_table(rows, (("model", "rolling-shutter model (the log's line time)"), ("no model", "line time 0")))
    print("== plate solutions by body-rate bin (what starfusion.fusion.plate_model stands in for): frames, "
          "solved, attitude error RMS per camera axis x / y / z against the truth")
    for key, name in (("model", "today's frame path"), ("previous", "point sources only (before)")):
        print(f"-- {name}")
        for (hi, n, solved, sig), (lo, _) in zip(plate_table(rows, key), PLATE_BINS_DEG_S):
            print(f"   {lo:4.1f}-{hi:4.1f} deg/s  {n:4d} frames  solved {100 * solved:5.1f} %  "
                  f"{sig[0]:6.2f} / {sig[1]:6.2f} / {sig[2]:6.2f}\"")


def flight_rows(log) -> list[dict]:
    """Each frame fixed by fix-log's own code, with the model, without it, and with point sources only."""
    return smear_flight_rows(log, (("model", None, True), ("no model", 0.0, True), ("previous", None, False)),
                             attitude=True)


def plate_table(rows: list[dict], key: str) -> list[tuple[float, float, float, tuple[float, float, float]]]:
    """Per body-rate bin: (upper edge deg/s, frames, solved fraction, attitude error RMS per camera axis ")."""
    table = []
    for lo, hi in PLATE_BINS_DEG_S:
        sel = [r for r in rows if lo <= r["rate_deg_s"] < hi]
        ok = [r[key]["att_arcsec"] for r in sel if r[key]["ok"] and "att_arcsec" in r[key]]
        att = np.array(ok).reshape(-1, 3)
        sig = tuple(float(np.sqrt(np.mean(att[:, j] ** 2))) if len(att) else float("nan") for j in range(3))
        table.append((hi, len(sel), len(ok) / len(sel) if sel else float("nan"), sig))
    return table


FUSION_VARIANTS = (("trails + rolling-shutter model", True, True), ("trails, no rolling-shutter model", True, False),
                   ("point sources only (before)", False, False))


def fusion_section(args) -> None:
    """The flight fused (``starfusion smooth``'s frame path) with and without trail solving and the model."""
    from starfusion.flightlog import read_flight_log
    from starfusion.fusion import FusionConfig
    from starfusion.fusion.flightlog_fusion import fuse_flight_log

    path = args.fusion_log or args.flight_log
    if not path:
        raise StarfusionError("--fusion needs --fusion-log LOG or --flight-log LOG (a simulated flight with truth)")
    log = read_flight_log(path)
    grade = json_config(log).get("imu_grade", "tactical")
    print(f"== fusion of {path} ({grade} IMU, line time {log.camera_info.line_time_s * 1e6:.1f} us): frames used, "
          "horizontal RMS / median against the truth, mean NEES (2 DOF)")
    for name, gyro, rolling in FUSION_VARIANTS:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res, fixes = fuse_flight_log(log, FusionConfig(imu_grade=grade), gyro_motion=gyro, rolling_shutter=rolling)
        text = []
        for traj in (res.online, res.smoothed):
            err, nees = trajectory_errors(log, traj)
            text.append(f"{traj.estimator} {rms(err):7.0f} m / {np.median(err):6.0f} m NEES {np.mean(nees):5.2f}")
        print(f"   {name:34s} frames {res.frames_used:3d}/{len(fixes)}  " + "  |  ".join(text)
              + f"  ({time.perf_counter() - t0:.0f} s)")


def json_config(log) -> dict:
    import json

    try:
        return json.loads(log.metadata["starfusion"]["simulation"])
    except (KeyError, ValueError):
        return {}


def trajectory_errors(log, traj):
    """Horizontal error (m) and NEES (2 DOF) of a trajectory against the log's truth."""
    from starfusion import earth

    tr = log.truth
    p = np.column_stack([np.interp(traj.t_ns, tr.t_ns, tr.position_ecef_m[:, k]) for k in range(3)])
    lat_t, lon_t, _ = earth.geodetic_from_ecef(p)
    lat, lon, _ = earth.geodetic_from_ecef(traj.position_ecef_m)
    n, e = earth.north_east_error_m(lat_t, lon_t, lat, lon)
    E = np.array([earth.ecef_R_enu(a, b) for a, b in zip(lat, lon)])
    ce = np.einsum("nji,njk,nkl->nil", E, traj.cov_position_ecef_m2, E)[:, :2, :2]
    d = np.stack((e, n), -1)
    nees = np.einsum("ni,ni->n", d, np.linalg.solve(ce, d[..., None])[..., 0])
    return np.hypot(n, e), nees


def rms(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_options(ap, 12, 6, 23, "2 frames per bin, 2 calibrations")
    ap.add_argument("--fusion", action="store_true",
                    help="fuse --fusion-log (or --flight-log) with and without trail solving and the rolling-shutter model")
    ap.add_argument("--fusion-log", help="the simulated flight log to fuse (e.g. the demo's out/drone.mcap)")
    args = ap.parse_args()
    if not (args.flight_only or args.fusion and not args.flight):
        frames_section(args)
    if args.flight or args.flight_only:
        flight_section(args)
    if args.fusion:
        fusion_section(args)


if __name__ == "__main__":
    try:
        main()
    except StarfusionError as exc:  # bad input (e.g. --flight-log): the message, not a traceback
        raise SystemExit(f"error: {exc}")
