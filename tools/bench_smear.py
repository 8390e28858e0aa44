#!/usr/bin/env python
"""Star fixes from smeared frames: solved fraction, error and NEES by body-rate bin, time, wrong hints, exposure.

    .venv/bin/python tools/bench_smear.py [--frames 20] [--frames-full 8] [--seed 22] [--workers 2] [--quick]

Frames: the simulator's ZWO ASI178MM + 16 mm camera, 2x2 binned (1548x1040,
62"/px) and full resolution (3096x2080, 31"/px), 0.5 s exposures of a dark sky
at random sites and times 2020-2027, tilted up to 20 deg, the camera turning
about a random axis at a rate drawn uniformly in each bin (deg/s):
0-0.5, 0.5-1, 1-2, 2-5, 5-10, 10-20. Each frame is fixed twice with the true
vertical: with the rate given (``zenith_fix(motion=CameraMotion(...))``, the
gyro's reading in a flight log), with no rate but the exposure time (the rate
measured from the trails, ``zenith_fix(exposure_s=...)``: also how far that
rate is off, and whether its sign was right), and as before this work (no
rate: the point-source detector). A fix is "false" when its north/east error is beyond
3 sigma of its covariance (an honest one puts 1.1 % there) and "gross" beyond
5 sigma (3.7e-6).

Also printed: the fix time per 6 MP frame at 5 deg/s on one core beside a
still frame's in the same run (target 150 ms); frames given a wrong rate (sign
flipped, 2x, half, axis 20 deg off; at 0.5 deg/s and faster, and slower); and
the exposure time against the rate (0.1, 0.25, 0.5 s at 1, 3, 10 deg/s, binned). Targets (binned): >= 95 % solved
up to 5 deg/s, >= 80 % in 5-10 deg/s. ``--quick``: 3 frames per bin.
``--flight``: also a simulated fixed-wing flight in gusts (turns at standard
rate and steeper, 2x2 binned, tactical IMU, ``--flight-duration-s``), every
frame fixed with the true vertical as ``fix-log --vertical truth`` does, with
the gyro's path (today's frame path) and without it (the point-source
detector): per body-rate bin the frames fixed, median error, mean NEES (2 DOF,
ideal 2) and the share within the 2-sigma ellipse (ideal 86 %).
Exit status 0 unless the script fails: the figures are the output.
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
from dataclasses import dataclass

import numpy as np

from starfusion.earth import north_east_error_m
from starfusion.errors import EarthOrientationWarning, StarfusionError
from starfusion.fix import default_solver, zenith_fix
from starfusion.sim import SkyScene, enu_R_cam_from, render_frame
from starfusion.sim.simulate import camera_for
from starfusion.timeutil import parse_utc_ns
from starfusion.smear import CameraMotion

T_LO = parse_utc_ns("2020-01-01T00:00:00Z")
T_HI = parse_utc_ns("2027-01-01T00:00:00Z")
RATE_BINS_DEG_S = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0))
TARGETS = {(0.0, 0.5): 0.95, (0.5, 1.0): 0.95, (1.0, 2.0): 0.95, (2.0, 5.0): 0.95, (5.0, 10.0): 0.80}
EXPOSURES_S = (0.1, 0.25, 0.5)
EXPOSURE_RATES_DEG_S = (1.0, 3.0, 10.0)
SOLVER_EPOCH_JYEAR = 2023.5
TIME_TARGET_MS = 150.0


@dataclass(frozen=True)
class Case:
    group: str
    binning: int
    seed: int
    rate_deg_s: float
    axis_cam: tuple[float, float, float]
    exposure_s: float
    lat_deg: float
    lon_deg: float
    t_ns: int
    tilt_deg: float
    tilt_az_deg: float
    roll_deg: float


def draw(rng: np.random.Generator, group: str, binning: int, rate: float, exposure_s: float = 0.5) -> Case:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    s = rng.uniform(math.sin(math.radians(-60.0)), math.sin(math.radians(70.0)))
    return Case(group, binning, int(rng.integers(2**31)), float(rate), tuple(float(a) for a in axis), exposure_s,
                float(np.degrees(np.arcsin(s))), float(rng.uniform(-180.0, 180.0)), int(rng.integers(T_LO, T_HI)),
                float(rng.uniform(0.0, 20.0)), float(rng.uniform(0.0, 360.0)), float(rng.uniform(0.0, 360.0)))


def omega_cam(case: Case) -> np.ndarray:
    return np.asarray(case.axis_cam) * math.radians(case.rate_deg_s)


def render(case: Case):
    camera, sensor = camera_for(case.binning)
    scene = SkyScene(t_utc_ns=case.t_ns, latitude_deg=case.lat_deg, longitude_deg=case.lon_deg,
                     enu_R_cam=enu_R_cam_from(case.tilt_deg, case.tilt_az_deg, case.roll_deg),
                     exposure_s=case.exposure_s, angular_velocity_cam_rad_s=omega_cam(case))
    frame = render_frame(scene, camera, sensor, np.random.default_rng(case.seed))
    return frame, camera


def inertial_rate(case: Case, frame) -> np.ndarray:
    """What a gyro reads: the camera's rate relative to the ground plus the Earth's (in the camera frame)."""
    from starfusion.earth import WGS84_OMEGA_RAD_S

    lat = math.radians(case.lat_deg)
    earth_enu = WGS84_OMEGA_RAD_S * np.array([0.0, math.cos(lat), math.sin(lat)])
    return omega_cam(case) + frame.scene.enu_R_cam.T @ earth_enu


def outcome(fix, case: Case) -> dict:
    return outcome_at(fix, case.lat_deg, case.lon_deg)


def outcome_at(fix, lat_deg: float, lon_deg: float) -> dict:
    """A fix against the true site: error, NEES (2 DOF), stars matched, time; or its refusal."""
    if not fix.ok:
        return {"ok": False, "reason": fix.reason}
    n, e = north_east_error_m(lat_deg, lon_deg, fix.latitude_deg, fix.longitude_deg)
    d = np.array([float(n), float(e)])
    nees = float(d @ np.linalg.solve(fix.covariance_ne_m2, d))
    return {"ok": True, "err_m": float(np.hypot(*d)), "nees": nees, "matched": fix.stars_matched,
            "ms": fix.solve_time_ms}


def run_case(case: Case) -> dict:
    warnings.simplefilter("ignore", EarthOrientationWarning)
    frame, camera = render(case)
    rate = inertial_rate(case, frame)
    out = {"case": case}
    hints = {"given": rate}
    if case.group == "rate":
        hints.update({"sign flipped": -rate, "2x": 2 * rate, "half": 0.5 * rate, "axis 20 deg off": _tilted(rate, 20.0)})
    for name, w in hints.items():
        try:
            fix = zenith_fix(frame.image, case.t_ns, camera, up_cam=frame.up_cam,
                             motion=CameraMotion(w, case.exposure_s, source="given"))
            out[name] = outcome(fix, case)
        except StarfusionError as exc:
            out[name] = {"ok": False, "reason": f"error: {exc}"}
    if case.group in ("rate", "time"):
        fix = zenith_fix(frame.image, case.t_ns, camera, up_cam=frame.up_cam)
        out["previous"] = outcome(fix, case)
    if case.group == "rate":  # no rate given: measured from the trails (starfusion.image_rate)
        t0 = time.perf_counter()
        fix = zenith_fix(frame.image, case.t_ns, camera, up_cam=frame.up_cam, exposure_s=case.exposure_s)
        out["image"] = outcome(fix, case)
        out["image_ms"] = (time.perf_counter() - t0) * 1e3
        if fix.ok and fix.rate_cam_rad_s is not None:
            w = fix.rate_cam_rad_s
            sign = 1.0 if w @ rate > 0 else -1.0
            out["image"]["rate_err"] = float(np.linalg.norm(sign * w - rate) / np.linalg.norm(rate))
            out["image"]["sign_ok"] = sign > 0
    if case.group == "time":  # the same frame fixed again, timed on a warm solver
        t0 = time.perf_counter()
        zenith_fix(frame.image, case.t_ns, camera, up_cam=frame.up_cam, motion=CameraMotion(rate, case.exposure_s))
        out["time_ms"] = (time.perf_counter() - t0) * 1e3
    return out


def _tilted(w: np.ndarray, deg: float) -> np.ndarray:
    from starfusion.strapdown import so3_exp

    perp = np.cross(w, [0.0, 0.0, 1.0] if abs(w[2]) < 0.9 * np.linalg.norm(w) else [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    return so3_exp(perp * math.radians(deg)) @ w


def still_time_ms(binning: int, seed: int, repeats: int = 5) -> float:
    """The point-source fix's time on a still 6 MP frame (the baseline, same run)."""
    rng = np.random.default_rng(seed)
    case = draw(rng, "still", binning, 0.0)
    frame, camera = render(case)
    zenith_fix(frame.image, case.t_ns, camera, up_cam=frame.up_cam)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        zenith_fix(frame.image, case.t_ns, camera, up_cam=frame.up_cam)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _image_rate_text(rows: list[dict]) -> str:
    """The rate measured from the trails against the true one, on the frames fixed with it."""
    ok = [r["image"] for r in rows if r.get("image", {}).get("ok") and "rate_err" in r["image"]]
    if not ok:
        return ""
    wrong = sum(not r["sign_ok"] for r in ok)
    return (f"  rate off {100 * statistics.median(r['rate_err'] for r in ok):.2f} % (median), sign wrong {wrong}, "
            f"{statistics.median(r['image_ms'] for r in rows if 'image_ms' in r) / 1e3:.1f} s")


def load_solver() -> None:
    warnings.simplefilter("ignore", EarthOrientationWarning)
    default_solver().database(SOLVER_EPOCH_JYEAR)


def summarise(rows: list[dict], key: str) -> str:
    res = [r[key] for r in rows if key in r]
    ok = [r for r in res if r["ok"]]
    if not res:
        return "-"
    text = f"{len(ok):3d}/{len(res):<3d} ({100 * len(ok) / len(res):3.0f} %)"
    if ok:
        err = statistics.median(r["err_m"] for r in ok)
        nees = statistics.mean(r["nees"] for r in ok)
        false = sum(r["nees"] > 9.0 for r in ok)
        gross = sum(r["nees"] > 25.0 for r in ok)
        text += f" median {err:7.1f} m  mean NEES {nees:5.2f}  >3 sigma {false:2d}  >5 sigma {gross:2d}"
        text += f"  stars {statistics.median(r['matched'] for r in ok):3.0f}"
    return text


def rate_cases(rng: np.random.Generator, group: str, bins, n_binned: int, n_full: int) -> list[Case]:
    """Frames turning at a rate drawn uniformly in each bin: n_binned 2x2 binned, n_full full resolution."""
    cases = []
    for binning, n in ((2, n_binned), (1, n_full)):
        for lo, hi in bins:
            cases += [draw(rng, group, binning, rng.uniform(lo, hi)) for _ in range(n)]
    return cases


def add_options(ap: argparse.ArgumentParser, frames: int, frames_full: int, seed: int, quick_help: str) -> None:
    """The options this script shares with tools/bench_shutter.py: frames per bin, seed, workers, the flight."""
    ap.add_argument("--frames", type=int, default=frames, help=f"binned frames per rate bin (default {frames})")
    ap.add_argument("--frames-full", type=int, default=frames_full,
                    help=f"full-resolution frames per rate bin (default {frames_full})")
    ap.add_argument("--seed", type=int, default=seed)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help=quick_help)
    ap.add_argument("--flight", action="store_true", help="also a simulated flight in gusts, fixed frame by frame")
    ap.add_argument("--flight-only", action="store_true", help="only the simulated flight")
    ap.add_argument("--flight-duration-s", type=float, default=200.0)
    ap.add_argument("--flight-seed", type=int, default=9107)
    ap.add_argument("--flight-log", help="a simulated flight log (starfusion simulate) instead of simulating one")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_options(ap, 20, 8, 22, "3 frames per bin")
    args = ap.parse_args()
    if args.flight_only:
        flight_section(args)
        return
    n_bin, n_full = (3, 3) if args.quick else (args.frames, args.frames_full)
    rng = np.random.default_rng(args.seed)
    cases = rate_cases(rng, "rate", RATE_BINS_DEG_S, n_bin, n_full)
    cases += [draw(rng, "time", 1, 5.0) for _ in range(max(3, n_full))]
    for exposure in EXPOSURES_S:
        for rate in EXPOSURE_RATES_DEG_S:
            cases += [draw(rng, "exposure", 2, rate, exposure) for _ in range(max(3, n_full))]
    t0 = time.perf_counter()
    load_solver()
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"), initializer=load_solver) as pool:
        results = list(pool.map(run_case, cases, chunksize=1))
    still_ms = still_time_ms(1, args.seed + 1)
    wall = time.perf_counter() - t0

    print(f"== smeared frames: fixes with the camera's rate given vs the point-source detector (seed {args.seed}, 0.5 s)")
    for binning, name in ((2, "2x2 binned, 1548x1040"), (1, "full resolution, 3096x2080")):
        print(f"-- {name}")
        for lo, hi in RATE_BINS_DEG_S:
            rows = [r for r in results if r["case"].group == "rate" and r["case"].binning == binning
                    and lo <= r["case"].rate_deg_s < hi]
            target = TARGETS.get((lo, hi)) if binning == 2 else None
            aim = f"  (target >= {100 * target:.0f} % solved)" if target else ""
            print(f"   {lo:4.1f}-{hi:4.1f} deg/s  rate given {summarise(rows, 'given')}{aim}")
            print(f"   {'':15s}  from image {summarise(rows, 'image')}{_image_rate_text(rows)}")
            print(f"   {'':15s}  previous   {summarise(rows, 'previous')}")
    times = [r["time_ms"] for r in results if "time_ms" in r]
    print(f"== fix time, 6 MP frame at 5 deg/s, one core: median {statistics.median(times):.0f} ms over {len(times)} frames "
          f"(target <= {TIME_TARGET_MS:.0f} ms); a still frame, point-source detector, same run: {still_ms:.0f} ms "
          f"(ratio {statistics.median(times) / still_ms:.2f})")
    print("== wrong rate given (binned and full resolution, every rate bin): refused or within the covariance, never confidently wrong")
    for slow in (False, True):
        rows = [r for r in results if r["case"].group == "rate" and (r["case"].rate_deg_s < 0.5) == slow]
        print(f"  -- {'under 0.5 deg/s (a flip shifts stars by a tenth of a pixel)' if slow else '0.5 deg/s and faster'}")
        for hint in ("given", "sign flipped", "2x", "half", "axis 20 deg off"):
            print(f"   {hint:16s} {summarise(rows, hint)}")
    print("== exposure time against the rate (2x2 binned, rate given)")
    for exposure in EXPOSURES_S:
        for rate in EXPOSURE_RATES_DEG_S:
            rows = [r for r in results if r["case"].group == "exposure" and r["case"].exposure_s == exposure
                    and r["case"].rate_deg_s == rate]
            print(f"   {exposure:4.2f} s at {rate:4.1f} deg/s  {summarise(rows, 'given')}")
    print(f"== {len(cases)} frames in {wall:.0f} s wall ({args.workers} workers)")
    if args.flight:
        flight_section(args)


FLIGHT_RATE_BINS_DEG_S = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 5.0), (5.0, 10.0), (10.0, 90.0))


def flight_section(args) -> None:
    """A gusty fixed-wing flight simulated and fixed frame by frame (truth vertical), with and without the gyro."""
    rows, what, _ = simulated_flight_rows(args, flight_rows)
    print(f"== simulated flight: {what}; true vertical (fix-log --vertical truth)")
    print_flight_table(rows, (("gyro", "gyro path (frame path)"), ("previous", "point sources only")),
                       "  (target mean NEES 1-3, ~86 % within 2 sigma)")


def simulated_flight_rows(args, rows_of, **config) -> tuple[list[dict], str, float]:
    """``rows_of(log)`` on ``--flight-log`` or on the fixed-wing flight in gusts simulated from the options
    (config: more SimulationConfig fields); also what the flight was and its rolling shutter's line time."""
    import tempfile
    from pathlib import Path

    from starfusion.flightlog import read_flight_log
    from starfusion.sim.simulate import SimulationConfig, simulate_flight

    warnings.simplefilter("ignore", EarthOrientationWarning)
    t0 = time.perf_counter()
    if args.flight_log:
        log = read_flight_log(args.flight_log)
        rows, what = rows_of(log), args.flight_log
    else:
        cfg = SimulationConfig(profile="fixed_wing", duration_s=args.flight_duration_s, imu_grade="tactical", binning=2,
                               seed=args.flight_seed, start_latitude_deg=47.3, start_longitude_deg=8.5,
                               start_utc_ns=parse_utc_ns("2026-01-20T22:00:00Z"), turbulence_m_s2=0.01,
                               workers=args.workers, **config)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "flight.mcap"
            simulate_flight(cfg, path, progress=None)
            log = read_flight_log(path)
            rows = rows_of(log)
        what = (f"fixed wing in gusts (turbulence 0.01 m/s^2), tactical IMU, 2x2 binned, 0.5 s, "
                f"{args.flight_duration_s:.0f} s, seed {args.flight_seed}")
    what += f" ({len(rows)} frames in {time.perf_counter() - t0:.0f} s wall)"
    return rows, what, log.camera_info.line_time_s


def print_flight_table(rows: list[dict], variants, all_suffix: str = "") -> None:
    """Per body-rate bin and over the flight, each variant (key, name): frames fixed, error, NEES."""
    for key, name in variants:
        print(f"-- {name}")
        for lo, hi in FLIGHT_RATE_BINS_DEG_S:
            print(f"   {lo:4.1f}-{hi:4.1f} deg/s  {flight_summary([r for r in rows if lo <= r['rate_deg_s'] < hi], key)}")
        print(f"   {'all':15s}  {flight_summary(rows, key)}{all_suffix}")


def flight_rows(log, variants=(("gyro", None, True), ("previous", None, False)), attitude: bool = False) -> list[dict]:
    """Each frame fixed by fix-log's own code (``logfix.fix_frame``), truth vertical, once per variant
    (key, line time replacing the log's or None, use the gyro); ``attitude``: also each solved fix's
    attitude error against the truth at the true mid-exposure (camera axes, arcsec; the plate model's)."""
    from dataclasses import replace

    from starfusion.fix import FixOptions
    from starfusion.fusion.plate_model import _slerp_R
    from starfusion.logfix import camera_motion, fix_frame
    from starfusion.strapdown import so3_log

    camera = log.camera_info.to_camera_model()
    body_R_cam = log.require_mounting().body_R_cam
    solver = default_solver()
    options = FixOptions(time_sigma_s=0.0)  # as fix-log --vertical truth
    if attitude:
        true_t = np.asarray(log.truth.metadata["frame_true_t_ns"], dtype=np.int64)
        true_R = (_slerp_R(true_t, log.truth.t_ns, log.truth.ecef_quat_wxyz_body)
                  @ np.asarray(log.truth.metadata["body_R_cam"]))
    rows = []
    for k, frame in enumerate(log.frames()):
        lat, lon = truth_latlon(log, frame.t_ns)
        motion = camera_motion(log, frame, body_R_cam)
        row = {"rate_deg_s": math.degrees(float(np.linalg.norm(motion.rate_cam_rad_s))) if motion else float("nan")}
        for key, line_time_s, use_gyro in variants:
            cam = camera if line_time_s is None else replace(camera, line_time_s=line_time_s)
            fix = fix_frame(log, frame, cam, body_R_cam, vertical="truth", sigma_up_arcsec=0.0, solver=solver,
                            options=options, use_gyro=use_gyro)
            row[key] = outcome_at(fix, lat, lon)
            if attitude and fix.ok and fix.ecef_R_cam is not None:
                row[key]["att_arcsec"] = so3_log(true_R[k].T @ fix.ecef_R_cam) * 206264.806
        rows.append(row)
    return rows


def truth_latlon(log, t_ns: int) -> tuple[float, float]:
    """Truth at ``t_ns``, linear between the 10 Hz samples (the nearest one is up to 3 m off at 60 m/s)."""
    from starfusion.earth import geodetic_from_ecef

    t = log.truth.t_ns
    p = np.array([np.interp(int(t_ns), t, log.truth.position_ecef_m[:, k]) for k in range(3)])
    lat, lon, _ = geodetic_from_ecef(p)
    return float(lat), float(lon)


def flight_summary(rows: list[dict], key: str) -> str:
    ok = [r[key] for r in rows if r[key]["ok"]]
    text = f"{len(ok):3d}/{len(rows):<3d} fixed"
    if ok:
        nees = [r["nees"] for r in ok]
        text += (f"  median {statistics.median(r['err_m'] for r in ok):6.1f} m  mean NEES {statistics.mean(nees):6.2f}"
                 f"  median NEES {statistics.median(nees):5.2f}  within 2 sigma {100 * np.mean(np.array(nees) <= 4.0):3.0f} %")
    return text


if __name__ == "__main__":
    try:
        main()
    except StarfusionError as exc:  # bad input (e.g. --flight-log): the message, not a traceback
        raise SystemExit(f"error: {exc}")
